"""The paper's predictive joint motion limiting rule, taken literally (sections 4.3-4.7 and 6).

Joint positions, speeds (finite differences) and accelerations (finite differences,
EWMA-filtered, eqs. 11-18) of the present and two previous steps are fitted with quadratics in
time (eqs. 7-10). Their minimum real positive time-to-limit is compared with the Cartesian
time-to-stop (section 4.2, eqs. 1-6; the speed and acceleration times scaled by Fielding's factors
of sections 4.5 and 4.7). When one is shorter the set speed is pulsed to zero; otherwise it is the
desired speed, reduced linearly near a position limit the joint is heading for (section 6).

`[limiter] mode = "paper"` runs it, for the side-by-side comparison with the predictive policy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from printserver.config import CartesianLimits
from printserver.motion.ewma_filter import EwmaFilter, filter_factor, filter_points
from printserver.motion.limiter_policy import Binding, JointLimits, LimiterSettings, LimitKind
from printserver.motion.quadratic_fit import first_crossing, fit_uniform
from printserver.motion.soft_limits import proximity_factor
from printserver.motion.time_to_stop import time_to_stop


class PaperRule:
    """Section 4.3's pulse rule, a `LimiterPolicy`."""

    __slots__ = (
        "position_hold",
        "_binding",
        "_step_t",
        "_A",
        "_J",
        "_lims",
        "_band",
        "_speed_scale",
        "_accel_scale",
        "_p",
        "_qd",
        "_qa",
        "_filt",
        "_last_q",
    )

    def __init__(
        self,
        joints: Sequence[JointLimits],
        cart: CartesianLimits,
        step_t: float,
        settings: LimiterSettings,
        binding: Binding,
    ):
        self.position_hold = False
        self._binding = binding
        self._step_t = step_t
        self._A = float(cart.accel)
        self._J = float(cart.jerk)
        self._lims = [(j.lower, j.upper, j.velocity, j.acceleration) for j in joints]
        # Section 6 proximity band: the distance the joint itself needs to stop from full speed.
        self._band = [j.velocity * j.velocity / (2.0 * j.acceleration) for j in joints]
        self._speed_scale = settings.paper_speed_scale
        self._accel_scale = settings.paper_accel_scale
        # Three time samples of position, speed and filtered acceleration, the present first.
        self._p: list[list[float]] = []
        self._qd: list[list[float]] = []
        self._qa: list[list[float]] = []
        self._filt = EwmaFilter(filter_factor(filter_points(cart.accel, cart.jerk, step_t)), len(joints))
        self._last_q: list[float] | None = None

    def forget(self) -> None:
        self._p.clear()
        self._qd.clear()
        self._qa.clear()
        self._filt.reset()
        self._last_q = None

    def decide(self, s: float, v: float, a: float, q: Sequence[float], v_desired: float) -> float:
        """Zero when a joint's time-to-limit (eqs. 7-10) is shorter than the time-to-stop, the
        speed and acceleration ones scaled (sections 4.5, 4.7); else the desired speed, times the
        proximity factor of section 6."""
        self._sample(q)
        p, qd, qa = self._p, self._qd, self._qa
        ts = self._step_t
        binding = self._binding
        binding.kind = None
        self.position_hold = False
        if len(p) < 3:
            return v_desired
        t_stop = time_to_stop(v, a, self._A, self._J)
        factor = 1.0
        pulse = False
        for i, (lo, hi, qd_max, qdd_max) in enumerate(self._lims):
            a2, b2, c2 = fit_uniform(p[0][i], p[1][i], p[2][i], ts)
            if lo != -math.inf:
                t_pos = min(first_crossing(a2, b2, c2, hi), first_crossing(a2, b2, c2, lo))
                if t_pos < t_stop:
                    pulse = True
                    binding.kind, binding.joint = LimitKind.POSITION, i
                    self.position_hold = v == 0.0
                f = proximity_factor(q[i], b2, lo, hi, self._band[i])
                if f < factor:
                    factor = f
            if pulse:
                continue
            if len(qd) == 3:
                a2, b2, c2 = fit_uniform(qd[0][i], qd[1][i], qd[2][i], ts)
                t_v = min(first_crossing(a2, b2, c2, qd_max), first_crossing(a2, b2, c2, -qd_max))
                if t_v * self._speed_scale < t_stop:
                    pulse = True
                    binding.kind, binding.joint = LimitKind.VELOCITY, i
            if len(qa) == 3 and not pulse:
                a2, b2, c2 = fit_uniform(qa[0][i], qa[1][i], qa[2][i], ts)
                t_a = min(first_crossing(a2, b2, c2, qdd_max), first_crossing(a2, b2, c2, -qdd_max))
                if t_a * self._accel_scale < t_stop:
                    pulse = True
                    binding.kind, binding.joint = LimitKind.ACCELERATION, i
        return 0.0 if pulse else v_desired * factor

    def _sample(self, q: Sequence[float]) -> None:
        """Store the present joint values, their speeds and filtered accelerations (finite
        differences, eqs. 11-13), three of each at most."""
        ts = self._step_t
        p, qd, qa = self._p, self._qd, self._qa
        if self._last_q is not None:
            qd.insert(0, [(qi - pi) / ts for qi, pi in zip(q, self._last_q)])
            if len(qd) > 1:
                raw = [(x - y) / ts for x, y in zip(qd[0], qd[1])]
                qa.insert(0, list(self._filt.update(raw)))
            del qd[3:], qa[3:]
        self._last_q = list(q)
        p.insert(0, list(q))
        del p[3:]
