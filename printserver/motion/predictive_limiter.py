"""The predictive joint motion limiter (paper sections 4.3-4.7 and 6).

The limiter is mechanism independent: every step it is handed the Cartesian motion state (path
length s, speed v, acceleration a) and the joint values the kinematics produced for it, nothing
else (no Jacobian, no model). From those samples it predicts where each joint is heading and
returns the Cartesian set speed the S-curve may aim for on the next step. `PredictiveLimiter` is
the facade the run steps; the rule behind it is a `LimiterPolicy` (limiter_policy.py), one of two:

`LimiterMode.PAPER`, the rule of section 4.3 taken literally: `PaperRule` (paper_limiter.py).

`LimiterMode.PREDICTIVE`, the default: the same prediction made to work, `PredictiveRule`.
- Joint values are fitted as quadratics in path length s, not time, through the present sample and
  two stored ones 1 mm apart (`PathFit`). q(s) is pure geometry, so dq/ds and d2q/ds2 carry no
  speed noise, whatever the S-curve does. Two successive fits give the curvature's trend d3q/ds3;
  predictions take the worse of the quadratic and the cubic.
- Rates follow from the path speed: qdot = q' v and qddot = q'' v^2 + q' a. So each joint allows
  v <= qdot_max / |q'| for speed and v <= sqrt(share * qddot_max / |q''|) for the curvature part of
  its acceleration; a joint need not stop to respect a rate limit, the path only has to be slow
  enough (the paper's time-to-stop compares with the wrong thing there).
- Prediction: q'(s + d) and q''(s + d) are extrapolated over the distance the S-curve needs to come
  to rest, and the set speed is the highest from which a jerk-limited deceleration (step delay
  included) still gets down to what each predicted point allows: the set speed comes down early
  enough for the S-curve to get there before the joint does, and no earlier.
- The tangential part q' a is kept in the headroom left beside q'' v^2: the set speed is kept
  within a small band around the present speed, so that the S-curve (which always moves at its
  full acceleration towards its set speed) settles at the acceleration the joints can take, up and
  down alike; pauses and cancels go through the same band.
- The path's own caps and stop points are braked for with full Cartesian acceleration by the
  S-curve. Where the joints, as predicted at the cap, cannot take that, the limiter starts braking
  earlier with half the headroom, and arrives at a stop point slowly enough for the S-curve's final
  stop to stay joint-safe.
- A preview of the path (`PathAhead`): the pipeline hands over the joint values of its
  reachability scan (`set_preview`), and the speed each joint allows on every scanned interval
  becomes a joint cap braked for like a rate limit ahead. A feature of q(s) narrower than the
  stopping distance (a NURBS curvature peak, a wrist passing near a singular pose) cannot be
  extrapolated from past samples in time; it is seen in the preview.
- Position limits (narrowed by the soft buffer) are predicted crossings of the fitted q(s). The
  speed stays under the one from which the S-curve can still stop before the crossing (section 6's
  proximity slowing, with the stopping distance as its yardstick); when the time-optimal stop
  would no longer fit if begun a step later (the next decision, after one more step of the
  S-curve at full jerk: accelerating, that step lengthens the stop far more than its own
  travel), the set speed is latched to zero. Coming to rest so is a position stop, which the
  pipeline ends with the joint's name. A closer look that moves the crossing well away releases
  the latch: that is the paper's pulse.
- A pulse is counted each time the limiter engages (set speed below the desired one by more than
  the hysteresis band) after having released it, so an allowed speed that wobbles around the
  desired one counts once.

`PredictiveRule.decide` runs its stages in order, each a method named after what it computes,
with plain floats in and out (a dataclass a step would cost more than some of the stages):
1. where the path is among the preview's joint caps, and the least acceleration planned with
   (`PathAhead.locate`);
2. the fit of q(s) and its derivatives (`PathFit.update`; eq. 7's quadratic, in s);
3. the tangential headroom at the present speed (`_tangential_headroom`);
4. the prediction distance (`_horizon`: the distance to rest, cf. section 4.2's time-to-stop);
5. per joint, the rate caps ahead (`_rates_ahead`) and the position-limit stop (`_crossing`,
   `_position_stop`; section 6's proximity slowing, made a predicted crossing);
6. the path's own caps and the preview's joint caps ahead (`_path_caps`);
7. the decision: the set speed within the band around the present speed (`_settle`); the
   facade counts the pulses (`_count`).

The code is per-step and pure (no I/O, no clock); all joint quantities are in the joints' units
(deg or mm) and the Cartesian ones in mm and s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from printserver.config import CartesianLimits
from printserver.motion.limiter_policy import (
    Binding,
    JointLimits,
    LimiterMode,
    LimiterPolicy,
    LimiterSettings,
    LimitKind,
)
from printserver.motion.paper_limiter import PaperRule
from printserver.motion.quadratic_fit import first_crossing, fit_points
from printserver.motion.time_to_stop import phases_distance, stop_phases

__all__ = [
    "Binding",
    "JointCap",
    "JointLimits",
    "LimitKind",
    "LimiterMode",
    "LimiterSettings",
    "PathAhead",
    "PathFit",
    "PredictiveLimiter",
    "PredictiveRule",
]

# Per joint, what the predictive rule plans against: its range, its planned speed, the planned
# curvature share of its acceleration and its whole planned acceleration.
PlannedLimits = tuple[float, float, float, float, float]
# The preview's path positions, and the joint values there (rows by s).
PathSamples = Sequence[float] | np.ndarray
JointRows = Sequence[Sequence[float]] | np.ndarray


def _planned_limits(joints: Sequence[JointLimits], cfg: LimiterSettings) -> list[PlannedLimits]:
    """Each joint's limits with the settings' margins and shares applied."""
    return [
        (
            j.lower,
            j.upper,
            j.velocity * cfg.speed_margin,
            j.acceleration * cfg.accel_margin * cfg.curvature_share,
            j.acceleration * cfg.accel_margin,
        )
        for j in joints
    ]


@dataclass(frozen=True, slots=True)
class JointCap:
    """v <= v_max (mm/s) for s in [s_begin, s_end], what joint `joint` allows there (preview)."""

    s_begin: float
    s_end: float
    v_max: float
    kind: LimitKind
    joint: int
    slope: tuple[float, ...]  # per joint, the largest |dq/ds| there
    curv: tuple[float, ...]  # per joint, the largest |d2q/ds2| there


def _headroom(cap: JointCap, acc: Sequence[float], v: float) -> float:
    """The tangential acceleration (mm/s^2) the joints leave beside q'' v^2 within a joint cap;
    acc: each joint's whole planned acceleration."""
    best = math.inf
    v2 = v * v
    for slope, curv, p4 in zip(cap.slope, cap.curv, acc):
        if slope > 0.0:
            a = (p4 - curv * v2) / slope
            if a < best:
                best = a
    return best


class PathFit:
    """q(s + u) ~ q + slope u + half_curv u^2 (+ trend u^3 / 6) per joint, at the present s.

    Section 4.3's quadratic (eq. 7) taken in path length instead of time, through the present
    sample and two stored `spacing_d` apart (eqs. 8-10 for samples unevenly spaced); two successive fits of the stored samples
    give the curvature's trend d3q/ds3. `centre_s` is where the fitted curvature belongs.
    """

    __slots__ = ("_n", "_spacing_d", "_first_d", "_hs", "_hq", "_anchors", "centre_s", "slope", "half_curv", "trend")

    def __init__(self, n: int, spacing_d: float, first_spacing_d: float):
        self._n = n
        self._spacing_d = spacing_d
        self._first_d = first_spacing_d
        self._hs: list[float] = []
        self._hq: list[list[float]] = []
        self._anchors: tuple[float, list[float]] | None = None
        self.centre_s = math.nan
        self.slope = [0.0] * n
        self.half_curv = [0.0] * n
        self.trend = [0.0] * n

    def forget(self) -> None:
        self._hs.clear()
        self._hq.clear()
        self.centre_s = math.nan
        self.trend = [0.0] * self._n
        self._anchors = None

    def update(self, s: float, q: Sequence[float]) -> bool:
        """Refresh the fit at s; False while nothing is known yet (a single sample)."""
        hs, hq = self._hs, self._hq
        spacing = self._spacing_d if len(hs) >= 2 else self._first_d
        if not hs or s - hs[-1] >= spacing:
            hs.append(s)
            hq.append(list(q))
            if len(hs) > 3:
                del hs[0], hq[0]
            if len(hs) == 3:
                self._anchor()
        # Samples closer than this make the fit a difference of rounding errors: keep the last fit.
        s2: float | None
        q0: Sequence[float]
        q2: Sequence[float] | None
        if len(hs) >= 2 and s - hs[-1] < 1e-6:
            if len(hs) == 3:
                s0, q0, s1, q1, s2, q2 = hs[2], hq[2], hs[1], hq[1], hs[0], hq[0]
            else:
                s0, q0, s1, q1, s2, q2 = hs[1], hq[1], hs[0], hq[0], None, None
        elif len(hs) >= 2:
            s0, q0, s1, q1, s2, q2 = s, q, hs[-1], hq[-1], hs[-2], hq[-2]
        elif hs and s - hs[-1] >= 1e-6:
            s0, q0, s1, q1, s2, q2 = s, q, hs[-1], hq[-1], None, None
        else:
            return False
        # The fitted curvature belongs to the middle of the samples, not to s.
        self.centre_s = (s0 + s1 + (s2 if s2 is not None else s1)) / 3.0
        if s2 is None or q2 is None or s1 - s2 < 1e-6:
            h = s1 - s0
            fa = [0.0] * self._n
            fb = [(y1 - y0) / h for y0, y1 in zip(q0, q1)]
        else:
            fa, fb = fit_points(s0, q0, s1, q1, s2, q2)
        # Re-centre on the present s (the fit may be anchored at the last stored sample).
        du = s - s0
        if du != 0.0:
            fb = [b + 2.0 * f * du for f, b in zip(fa, fb)]
        self.half_curv, self.slope = fa, fb
        return True

    def _anchor(self) -> None:
        """Curvature of the three stored samples; two successive ones give its trend d3q/ds3."""
        hs, hq = self._hs, self._hq
        c2 = [2.0 * f for f in fit_points(hs[1], hq[1], hs[0], hq[0], hs[2], hq[2])[0]]
        prev = self._anchors
        if prev is not None and hs[1] - prev[0] > 1e-6:
            ds = hs[1] - prev[0]
            fc = self.trend
            for i in range(self._n):
                fc[i] = (c2[i] - prev[1][i]) / ds
        self._anchors = (hs[1], c2)


class PathAhead:
    """What is known of the path ahead of s: its own speed caps and stop points (`set_caps`) and
    the joint caps of its preview (`set_preview`), walked with cursors as s advances."""

    __slots__ = (
        "_n",
        "_plan",
        "_acc",
        "_feed_max",
        "_step_t",
        "_merge",
        "_caps_s",
        "_caps_v",
        "_cap_k",
        "_lower",
        "_stops",
        "_stop_k",
        "caps",
        "_jc_b",
        "_jc_e",
        "_jc_v",
        "rest_t",
        "_jk",
        "_jlower",
        "_pv_s",
        "_pv_out",
    )

    def __init__(self, plan: Sequence[PlannedLimits], feed_max: float, step_t: float, preview_merge: float):
        self._n = len(plan)
        self._plan = list(plan)
        self._acc = [p[4] for p in plan]
        self._feed_max = feed_max
        self._step_t = step_t
        self._merge = preview_merge
        self._caps_s: list[float] = []  # the path's caps ahead: where each begins, its v_max
        self._caps_v: list[float] = []
        self._cap_k = 0
        self._lower: list[int] = []
        self._stops: list[float] = []
        self._stop_k = 0
        self.caps: list[JointCap] = []  # the preview's joint caps, in path order
        self._jc_b: list[float] = []  # their s_begin, s_end and v_max, for the per-step walk
        self._jc_e: list[float] = []
        self._jc_v: list[float] = []
        self.rest_t: list[float] = []  # the tangential headroom at rest within each joint cap
        self._jk = 0
        self._jlower: list[int] = []
        self._pv_s = np.zeros(0)  # the preview's samples, and per joint from each interval
        self._pv_out: list[np.ndarray | None] = [None] * self._n  # on, where it may leave its range

    # -- set once per run (and per override) -------------------------------------------------------

    def set_caps(self, caps: Sequence[tuple[float, float]]) -> None:
        """See `PredictiveLimiter.set_caps`."""
        ordered = sorted((float(sb), float(vm)) for sb, vm in caps)
        self._caps_s = [c[0] for c in ordered if c[1] > 0.0]
        self._caps_v = [c[1] for c in ordered if c[1] > 0.0]
        self._stops = [c[0] for c in ordered if c[1] == 0.0]
        self._cap_k = 0
        self._stop_k = 0
        # Only caps lower than every cap before them need braking for: from any cap, the next
        # lower one is precomputed (next smaller element), so a step walks only that chain.
        self._lower = _next_lower(self._caps_v)

    def set_preview(self, s: PathSamples, q: JointRows, junctions: Sequence[float] = ()) -> list[JointCap]:
        """See `PredictiveLimiter.set_preview`."""
        S = np.asarray(s, dtype=float)
        Q = np.asarray(q, dtype=float) if len(S) else np.zeros((0, self._n))
        if S.ndim != 1 or Q.shape != (len(S), self._n):
            raise ValueError(f"preview: expected {len(S)} rows of {self._n} joint values, got shape {Q.shape}")
        if len(S) > 1 and not np.all(np.diff(S) > 0.0):
            raise ValueError("preview: the path positions must increase")
        plan = self._plan
        v_lim = np.array([p[2] for p in plan])
        c_lim = np.array([p[3] for p in plan])
        a_lim = np.array([p[4] for p in plan])
        caps: list[JointCap] = []
        # Pieces between stop points; a stop point that is a sample belongs to both sides.
        pieces: list[tuple[int, int]] = []
        start = 0
        for x in self._stops:
            k = int(np.searchsorted(S, x - 1e-9))
            if k >= len(S):
                break
            on = abs(S[k] - x) <= 1e-9
            if k > start:
                pieces.append((start, k + 1 if on else k))
            start = k
        pieces.append((start, len(S)))
        at = np.zeros(len(S), dtype=bool)
        if len(junctions) and len(S):
            jn = np.asarray(junctions, dtype=float)
            kj = np.clip(np.searchsorted(S, jn), 0, len(S) - 1)
            kj = np.where(np.abs(S[kj - 1] - jn) < np.abs(S[kj] - jn), kj - 1, kj)
            at[kj[np.abs(S[kj] - jn) <= 1e-9]] = True
        for a0, a1 in pieces:
            if a1 - a0 >= 2:
                caps.extend(self._preview_piece(S[a0:a1], Q[a0:a1], at[a0:a1], v_lim, c_lim, a_lim))
        caps.sort(key=lambda c: (c.s_begin, c.s_end))
        self.caps = caps
        self._jc_b = [c.s_begin for c in caps]
        self._jc_e = [c.s_end for c in caps]
        self._jc_v = [c.v_max for c in caps]
        self.rest_t = [_headroom(c, self._acc, 0.0) for c in caps]
        self._jk = 0
        self._jlower = _next_lower([c.v_max for c in caps])
        self._preview_range(S, Q)
        return list(caps)

    def _preview_range(self, S: np.ndarray, Q: np.ndarray) -> None:
        """Per joint with a range, for each preview interval, where the first interval at or after
        it begins that may leave the range: between two samples q(s) strays from their chord by at
        most curvature * ds^2 / 8 (the curvature taken as at the neighbouring samples)."""
        self._pv_s = S
        self._pv_out = [None] * self._n
        if len(S) < 2:
            return
        ds, _, curv = _interval_curvature(S, Q, 0)
        stray = curv * (ds * ds / 8.0)[:, None]
        top = np.maximum(Q[:-1], Q[1:]) + stray
        bottom = np.minimum(Q[:-1], Q[1:]) - stray
        for i, (lo, hi, *_) in enumerate(self._plan):
            if lo == -math.inf:
                continue
            out = (top[:, i] > hi) | (bottom[:, i] < lo)
            # From each interval, the begin of the first one at or after it that may leave.
            first = np.where(out, S[:-1], np.inf)
            self._pv_out[i] = np.minimum.accumulate(first[::-1])[::-1]

    def crossing(self, i: int, s: float) -> float:
        """The least distance from s at which the preview lets joint i leave its range (inf when
        nothing is known or it stays inside to the end of the preview)."""
        out = self._pv_out[i]
        if out is None:
            return 0.0
        k = int(np.searchsorted(self._pv_s, s, side="right")) - 1
        if k < 0 or k >= len(out):
            return 0.0
        d = float(out[k]) - s
        return d if d > 0.0 else 0.0

    def _preview_piece(
        self, ps: np.ndarray, pq: np.ndarray, at: np.ndarray, v_lim: np.ndarray, c_lim: np.ndarray, a_lim: np.ndarray
    ) -> list[JointCap]:
        ds, slope, curv = _interval_curvature(ps, pq, 1)
        # The chord's slope is not the largest inside the interval: the curvature bounds the rest.
        top = np.abs(slope) + 0.5 * curv * ds[:, None]
        with np.errstate(divide="ignore"):
            vs = v_lim / top
            va = np.sqrt(c_lim / curv)
        by_acc = va < vs
        cap = np.where(by_acc, va, vs)
        worst = np.argmin(cap, axis=1)
        rows = np.arange(len(cap))
        cap_v = cap[rows, worst]
        acc = by_acc[rows, worst]
        feed = self._feed_max
        merge = self._merge
        out: list[JointCap] = []
        # Junctions inside the piece (its ends have a single side): the step of q' there is a cap
        # at that point only, where it is lower than on both sides.
        jk = np.flatnonzero(at[1:-1]) + 1
        if len(jk):
            with np.errstate(divide="ignore"):
                vk = a_lim * self._step_t / np.abs(slope[jk] - slope[jk - 1])
            wk = np.argmin(vk, axis=1)
            vk = vk[np.arange(len(jk)), wk]
            for k, v_k, w_k in zip(jk.tolist(), vk.tolist(), wk.tolist()):
                if v_k < feed and v_k < cap_v[k - 1] and v_k < cap_v[k]:
                    x = float(ps[k])
                    out.append(
                        JointCap(
                            x,
                            x,
                            v_k,
                            LimitKind.ACCELERATION,
                            w_k,
                            tuple(np.maximum(top[k - 1], top[k]).tolist()),
                            tuple(np.maximum(curv[k - 1], curv[k]).tolist()),
                        )
                    )
        slope = top
        run: JointCap | None = None
        for k in np.flatnonzero(cap_v < feed).tolist():
            vm = float(cap_v[k])
            b, e = float(ps[k]), float(ps[k + 1])
            kind = LimitKind.ACCELERATION if acc[k] else LimitKind.VELOCITY
            sl, cu = tuple(slope[k].tolist()), tuple(curv[k].tolist())
            if run is not None and run.s_end == b and max(run.v_max, vm) <= min(run.v_max, vm) * merge:
                sl = tuple(map(max, sl, run.slope))
                cu = tuple(map(max, cu, run.curv))
                run = (
                    JointCap(run.s_begin, e, vm, kind, int(worst[k]), sl, cu)
                    if vm < run.v_max
                    else JointCap(run.s_begin, e, run.v_max, run.kind, run.joint, sl, cu)
                )
                continue
            if run is not None:
                out.append(run)
            run = JointCap(b, e, vm, kind, int(worst[k]), sl, cu)
        if run is not None:
            out.append(run)
        out.sort(key=lambda c: (c.s_begin, c.s_end))
        return out

    # -- per step --------------------------------------------------------------------------------

    def locate(self, s: float) -> tuple[int, int, float]:
        """Where s is among the joint caps: the first not ending before s (len(caps) when none
        is left), the one s is within (-1 when none), and the least tangential headroom at rest
        of every one touching s (at a stop point also the one the path leaves on; inf if none)."""
        jc_b, jc_e, jc_t = self._jc_b, self._jc_e, self.rest_t
        n_jc = len(jc_e)
        jk = self._jk
        while jk < n_jc and jc_e[jk] < s:
            jk += 1
        self._jk = jk
        least = math.inf
        k = jk
        while k < n_jc and jc_b[k] <= s:
            if jc_t[k] < least:
                least = jc_t[k]
            k += 1
        return jk, (jk if k > jk else -1), least

    def covering(self, sb: float, jk: int) -> int:
        """The joint cap (from jk on) within which the path position sb lies, or -1."""
        jc_b, jc_e = self._jc_b, self._jc_e
        n_jc = len(jc_b)
        at = jk
        while at < n_jc and jc_e[at] < sb:
            at += 1
        return -1 if at >= n_jc or jc_b[at] > sb else at

    def caps_below(self, s: float, jk: int, allowed: float, horizon_max: float) -> list[tuple[float, float, int]]:
        """The caps within horizon_max ahead of s that are lower than `allowed` and than every
        cap before them: (where it begins, its v_max, the joint cap's index or -1 for the path's
        own caps and its next stop point)."""
        caps_s, caps_v, stops, jc_b = self._caps_s, self._caps_v, self._stops, self._jc_b
        ahead: list[tuple[float, float, int]] = []
        n_jc = len(jc_b)
        if not (caps_s or stops or n_jc):
            return ahead
        n_c = len(caps_s)
        k = self._cap_k
        while k < n_c and caps_s[k] < s - 1e-9:
            k += 1
        self._cap_k = k
        m = self._stop_k
        while m < len(stops) and stops[m] < s - 1e-9:
            m += 1
        self._stop_k = m
        # Caps no lower than the allowed speed cannot bind, now or after others lowered it:
        # they are walked past, not listed (most of the chain, most steps).
        lower = self._lower
        j = k
        while j < n_c and caps_s[j] - s <= horizon_max:
            if caps_v[j] < allowed:
                ahead.append((caps_s[j], caps_v[j], -1))
            j = lower[j]
        if m < len(stops) and allowed > 0.0:
            ahead.append((stops[m], 0.0, -1))
        jc_v, jlower = self._jc_v, self._jlower
        j = jk
        while j < n_jc and jc_b[j] - s <= horizon_max:
            if jc_v[j] < allowed:
                ahead.append((max(jc_b[j], s), jc_v[j], j))
            j = jlower[j]
        return ahead


class PredictiveRule:
    """The predictive policy (see the module docstring), a `LimiterPolicy`: `decide` runs the
    stages below in order, each named after what it computes."""

    __slots__ = (
        "position_hold",
        "_binding",
        "_cfg",
        "_step_t",
        "_A",
        "_J",
        "_plan",
        "_acc",
        "_t_react",
        "_fit",
        "_ahead",
        "_latch",
    )

    def __init__(
        self,
        plan: Sequence[PlannedLimits],
        cart: CartesianLimits,
        step_t: float,
        settings: LimiterSettings,
        ahead: PathAhead,
        binding: Binding,
    ):
        self.position_hold = False
        self._binding = binding
        self._cfg = settings
        self._step_t = step_t
        # Plain floats for the per-step code (the limits are pydantic fields).
        self._A = float(cart.accel)
        self._J = float(cart.jerk)
        self._plan = list(plan)
        self._acc = [p[4] for p in plan]
        # The braking distances include the jerk phases; what is left is the step delay.
        self._t_react = settings.react_steps * step_t
        self._fit = PathFit(len(plan), settings.spacing_d, settings.first_spacing_d)
        self._ahead = ahead
        self._latch = -1  # the joint whose position stop is under way

    def forget(self) -> None:
        self._fit.forget()
        self._latch = -1

    def decide(self, s: float, v: float, a: float, q: Sequence[float], v_desired: float) -> float:
        """The set speed for the next step: the stages, in order (module docstring)."""
        self._binding.kind = None
        cfg = self._cfg
        A, J = self._A, self._J
        ahead = self._ahead
        # Where the path is. The preview knows the joints here better than the fit does (a narrow
        # curvature peak, a move shorter than the fit's spacing).
        jk, here, least = ahead.locate(s)
        # The least acceleration planned with: where a joint moves ~100 deg per mm of path (a
        # short move turning the tool a lot), even that must leave q' a within its limit.
        a_min = cfg.accel_floor * A
        t_here = cfg.tangential_floor * least
        if t_here < a_min:
            a_min = t_here
        if not self._fit.update(s, q):
            # Nothing known yet: creep, with the smallest acceleration the limiter ever allows.
            self.position_hold = False
            creep = v + _lead(a_min, J, self._step_t)
            return creep if creep < v_desired else v_desired
        a_cap, a_tan = self._tangential_headroom(v, here, a_min)
        # A set speed kept `rise` above v has the S-curve accelerate at just under a_cap.
        rise = _lead(a_cap, J, self._step_t)
        a_brake = min(cfg.brake_share * A, a_cap)
        horizon = self._horizon(v, a, v_desired, rise, a_brake)
        allowed, hold = self._joints_ahead(s, v, a, q, v_desired, horizon, a_cap, a_brake)
        allowed = self._path_caps(s, v, jk, allowed, a_cap, a_min)
        self.position_hold = hold
        return self._settle(allowed, v, v_desired, rise, a_cap, a_tan)

    # -- the stages ------------------------------------------------------------------------------

    def _tangential_headroom(self, v: float, here: int, a_min: float) -> tuple[float, float]:
        """The tangential acceleration (mm/s^2) the joints leave room for at the present speed,
        beside q'' v^2 (at least a_min), and the same without the q'' v^2 part: qddot = q'' v^2 +
        q' a within each joint's planned acceleration, by the fit and the preview cap s is in."""
        a_cap = self._A
        a_tan = self._A
        v2 = v * v
        acc = self._acc
        for b, f, p4 in zip(self._fit.slope, self._fit.half_curv, acc):
            slope = b if b > 0.0 else -b
            if slope > 0.0:
                cap = (p4 - 2.0 * abs(f) * v2) / slope
                if cap < a_cap:
                    a_cap = cap
                cap = p4 / slope
                if cap < a_tan:
                    a_tan = cap
        if here >= 0:
            a_here = _headroom(self._ahead.caps[here], acc, v)
            if a_here < a_cap:
                a_cap = a_here
            a_here = self._ahead.rest_t[here]
            if a_here < a_tan:
                a_tan = a_here
        if a_cap < a_min:
            a_cap = a_min
        return a_cap, a_tan

    def _horizon(self, v: float, a: float, v_desired: float, rise: float, a_brake: float) -> float:
        """The distance (mm) the predictions cover: what the S-curve needs to come to rest from the
        fastest speed it may be allowed, braking at a_brake after the step delay."""
        J = self._J
        v_plan = max(v, min(v_desired, v + rise))
        a_pos = a if a > 0.0 else 0.0
        horizon = (
            v_plan * (self._t_react + a_brake / J)
            + v_plan * v_plan / (2.0 * a_brake)
            + a_pos * a_pos / J * v_plan / a_brake
        )
        return min(horizon + self._cfg.spacing_d, self._cfg.horizon_max_d)

    def _joints_ahead(
        self,
        s: float,
        v: float,
        a: float,
        q: Sequence[float],
        allowed: float,
        horizon: float,
        a_cap: float,
        a_brake: float,
    ) -> tuple[float, bool]:
        """The set speed (at most `allowed`) each joint's rates and range allow over the horizon,
        and whether a position stop holds it at zero."""
        fit = self._fit
        lag = s - fit.centre_s
        # Still accelerating, the S-curve gains a^2 / 2J more and travels v a / J before it can
        # even begin to brake: plans for the rates start from there.
        a_pos = a if a > 0.0 else 0.0
        v_a = a_pos * a_pos / (2.0 * self._J)
        d_a = v * a_pos / self._J
        margin_d = self._cfg.stop_margin_d
        step_d = horizon / self._cfg.horizon_points
        hold = False
        no_lower = -math.inf
        for i, ((lo, hi, qd_lim, qdd_lim, _), b, f, c3, qi) in enumerate(
            zip(self._plan, fit.slope, fit.half_curv, fit.trend, q)
        ):
            # Bounds over the whole horizon first: most joints, most steps, are nowhere near.
            # (Conditionals, not abs() and max(): this runs for every joint on every step.)
            c2 = 2.0 * f
            h3 = 0.5 * c3
            ab = b if b > 0.0 else -b
            end = b + c2 * horizon
            if end < 0.0:
                end = -end
            top_slope = (ab if ab >= end else end) + (h3 if h3 > 0.0 else -h3) * horizon * horizon
            ac2 = c2 if c2 > 0.0 else -c2
            top_curv = ac2 + (c3 if c3 > 0.0 else -c3) * (horizon + lag)
            if top_slope * allowed > qd_lim or top_curv * allowed * allowed > qdd_lim:
                allowed = self._rates_ahead(i, qd_lim, qdd_lim, b, c2, c3, lag, step_d, allowed, v_a, d_a, a_brake)
            if lo != no_lower:
                reach = top_slope * (horizon + margin_d)
                if hi - qi > reach and qi - lo > reach and self._latch != i:
                    continue
                d_cross = self._crossing(i, s, b, f, c3, qi, lag)
                if d_cross <= horizon + margin_d or self._latch == i:
                    allowed = self._position_stop(i, d_cross, v, a, a_cap, allowed)
                    if self._latch == i:
                        hold = True
        return allowed, hold

    def _rates_ahead(
        self,
        i: int,
        qd_lim: float,
        qdd_lim: float,
        b: float,
        c2: float,
        c3: float,
        lag: float,
        step_d: float,
        allowed: float,
        v_a: float,
        d_a: float,
        a_brake: float,
    ) -> float:
        """The set speed (at most `allowed`) from which the S-curve still gets down to what joint i
        allows at each predicted point: v <= qdot_max / |q'(s + d)| and v <= sqrt(share qddot_max /
        |q''(s + d)|), q' from the worse of the quadratic and the cubic (fit slope b, curvature
        c2, trend c3)."""
        binding = self._binding
        J, t_react = self._J, self._t_react
        brake = _brake_speed
        h3 = 0.5 * c3
        ac2 = c2 if c2 > 0.0 else -c2
        for k in range(self._cfg.horizon_points + 1):
            d = step_d * k
            # The quadratic and the cubic prediction, whichever is worse.
            lin = b + c2 * d
            cub = lin + h3 * d * d
            slope = lin if lin > 0.0 else -lin
            if cub < 0.0:
                cub = -cub
            if cub > slope:
                slope = cub
            curv = c2 + c3 * (d + lag)
            if curv < 0.0:
                curv = -curv
            if curv < ac2:
                curv = ac2
            if slope * allowed > qd_lim:
                v_now = brake(max(qd_lim / slope - v_a, 0.0), d - d_a, a_brake, J, t_react)
                if v_now < allowed:
                    allowed = v_now
                    binding.kind, binding.joint = LimitKind.VELOCITY, i
            if curv * allowed * allowed > qdd_lim:
                v_now = brake(max(math.sqrt(qdd_lim / curv) - v_a, 0.0), d - d_a, a_brake, J, t_react)
                if v_now < allowed:
                    allowed = v_now
                    binding.kind, binding.joint = LimitKind.ACCELERATION, i
        return allowed

    def _crossing(self, i: int, s: float, b: float, f: float, c3: float, qi: float, lag: float) -> float:
        """The distance (mm) ahead at which joint i's fitted q(s) leaves its range (section 6's
        proximity, as a predicted crossing; inf when it does not): the quadratic's, pulled in by
        the curvature trend, pushed out to where the preview lets it leave at the earliest."""
        lo, hi = self._plan[i][0], self._plan[i][1]
        # A joint already on a limit only counts when it is heading further out.
        d_hi = (0.0 if b > 0.0 else math.inf) if qi >= hi else first_crossing(f, b, qi, hi)
        d_lo = (0.0 if b < 0.0 else math.inf) if qi <= lo else first_crossing(f, b, qi, lo)
        d_cross = d_hi if d_hi < d_lo else d_lo
        if 0.0 < d_cross < math.inf and c3 != 0.0:
            # The curvature trend may bring the crossing closer: take the curvature the
            # cubic gives half-way there; far out it means little, so it may pull the
            # crossing in by cfg.trend_pull at most.
            fa2 = f + 0.5 * c3 * (0.5 * d_cross + lag)
            d2 = min(first_crossing(fa2, b, qi, hi), first_crossing(fa2, b, qi, lo))
            if d2 < d_cross:
                d_cross = max(d2, (1.0 - self._cfg.trend_pull) * d_cross)
        if d_cross < math.inf:
            # An extrapolation of a steep joint (the table turning half a turn within
            # micrometres of path) may cross where the path's own joint values, previewed,
            # stay well inside: those bound how soon it can.
            d_pv = self._ahead.crossing(i, s)
            if d_pv > d_cross:
                d_cross = d_pv
        return d_cross

    def _position_stop(self, i: int, d_cross: float, v: float, a: float, a_cap: float, allowed: float) -> float:
        """The set speed (at most `allowed`) that keeps joint i's stop before its crossing d_cross
        ahead, once within the horizon; zero while the stop is latched (`_latch` is i).

        Keep going until the S-curve's own stop (at the deceleration the joints allow) just fits
        before the crossing, then stop: time-optimal, and latched so that the stop is not undone
        by a slightly later prediction."""
        if not d_cross < math.inf:
            self._latch = -1  # the latched joint no longer heads for its limit
            return allowed
        cfg = self._cfg
        margin_d = cfg.stop_margin_d
        A, J = self._A, self._J
        a_eff = min(A, max(cfg.stop_accel_share * a_cap, abs(a)))
        # The latch is decided once a step: the stop must still fit when it begins a step later.
        # Accelerating, that one step adds far more than its own travel (~1 mm at 2500 mm/s^2,
        # 100 mm/s). The extrapolated crossing is less sure the farther and faster it comes.
        need = _stop_after_step(v, a, a_eff, A, J, self._step_t) + v * cfg.stop_margin_t
        room = (d_cross - margin_d) * cfg.stop_trust
        # (The speed bound below approaches the crossing only asymptotically: the last stop
        # margin ends it.)
        if need >= room or room <= margin_d:
            self._latch = i
        elif self._latch == i and need < cfg.release_share * room:
            # A closer look moved the crossing well away: go on (a new pulse).
            self._latch = -1
        binding = self._binding
        if self._latch == i:
            binding.kind, binding.joint = LimitKind.POSITION, i
            return 0.0
        # Meanwhile stay under the speed from which that stop still fits, so that a crossing seen
        # closer later is a smaller change, not a new pulse.
        v_pos = _brake_speed(0.0, room, a_eff, J, self._t_react + cfg.stop_margin_t)
        if v_pos < allowed:
            binding.kind, binding.joint = LimitKind.POSITION, i
            return v_pos
        return allowed

    def _path_caps(self, s: float, v: float, jk: int, allowed: float, a_cap: float, a_min: float) -> float:
        """The set speed (at most `allowed`) from which the path's own caps and stop points ahead
        and the preview's joint caps are reached with what the joints can take.

        The S-curve brakes for the path's caps with the full Cartesian acceleration. Where the
        joints, as predicted at the cap, cannot take that, brake earlier with what they can take,
        and arrive slow enough for the S-curve's own final stop to be joint-safe. Only ever-lower
        caps can bind."""
        cfg = self._cfg
        ahead = self._ahead
        horizon_max = cfg.horizon_max_d
        below = ahead.caps_below(s, jk, allowed, horizon_max)
        if not below:
            return allowed
        binding = self._binding
        acc = self._acc
        fit = self._fit
        A, J, t_react = self._A, self._J, self._t_react
        v2 = v * v
        lag = s - fit.centre_s
        a_full = A * cfg.accel_margin
        n_jc = len(ahead.caps)
        for sb, vm, ci in below:
            d = sb - s
            if d > horizon_max or vm >= allowed:
                continue
            # The headroom the fit predicts beside q'' v^2 on the way, at the present (highest)
            # speed of the braking.
            a_c = a_cap
            for b, f, c3, p4 in zip(fit.slope, fit.half_curv, fit.trend, acc):
                c2 = 2.0 * f
                end = b + c2 * d
                if b < 0.0:
                    b = -b
                if end < 0.0:
                    end = -end
                top = (b if b >= end else end) + 0.5 * (c3 if c3 > 0.0 else -c3) * d * d
                if top > 0.0:
                    curv = c2 + c3 * (d + lag)
                    if curv < 0.0:
                        curv = -curv
                    if c2 < 0.0:
                        c2 = -c2
                    if c2 > curv:
                        curv = c2
                    cap_i = (p4 - curv * v2) / top
                    if cap_i < a_c:
                        a_c = cap_i
            # What the preview knows of the joints at a stop point or cap of the path (the
            # stretch that ends there) beats the fit, extrapolated.
            at = ci if ci >= 0 or not n_jc else ahead.covering(sb, jk)
            a_lo = a_min
            if at >= 0:
                a_here = _headroom(ahead.caps[at], acc, vm)
                if a_here < a_c:
                    a_c = a_here
                a_here = cfg.tangential_floor * ahead.rest_t[at]
                if a_here < a_lo:
                    a_lo = a_here
            if ci >= 0:
                # Nobody else brakes for a joint cap: plan it like a rate limit ahead, with the
                # headroom both on the way and at the cap.
                a_j = min(a_c, cfg.brake_share * A)
                v_now = _brake_speed(vm, d, max(a_j, a_lo), J, t_react)
                if v_now < allowed:
                    allowed = v_now
                    jcap = ahead.caps[ci]
                    binding.kind, binding.joint = jcap.kind, jcap.joint
                continue
            if a_c >= a_full:
                continue
            a_c = max(a_c, a_lo)
            # The S-curve's own final slowdown from v_t peaks at sqrt(v_t J): keep it to a share
            # of the headroom, and be at v_t (steady) where that slowdown begins.
            a_last = cfg.final_share * a_c
            v_t = a_last * a_last / J
            if vm >= v_t:
                v_now = _brake_speed(vm, d, a_last, J, t_react)
            else:
                d_last = 1.5 * v_t * math.sqrt(v_t / J) + v_t * t_react
                v_now = _brake_speed(v_t, d - d_last, a_last, J, t_react)
            if v_now < allowed:
                allowed = v_now
                binding.kind = None
        return allowed

    def _settle(self, allowed: float, v: float, v_desired: float, rise: float, a_cap: float, a_tan: float) -> float:
        """The set speed: `allowed`, within the band around v that keeps the S-curve's
        acceleration inside the joints' tangential headroom, up and down, and at most v_desired."""
        # Coming up: no faster than the S-curve gains speed with the tangential headroom.
        if allowed > v + rise:
            allowed = v + rise
        if allowed > v_desired:
            allowed = v_desired
        # Coming down, likewise: a set speed kept that close below v keeps the S-curve's
        # deceleration within the joints' headroom (holds included); where q'' v^2 has used it
        # up, a share of the tangential headroom, since slowing down is what relieves q'' v^2.
        a_fall = self._cfg.fall_share * a_tan
        if a_cap > a_fall:
            a_fall = a_cap
        fall = _lead(a_fall, self._J, self._step_t)
        if allowed < v - fall:
            allowed = v - fall
        return allowed


class PredictiveLimiter:
    """The per-step limiter; `update` returns the set speed for the next step, decided by the
    mode's policy, and counts the pulses."""

    __slots__ = (
        "joints",
        "cart",
        "step_t",
        "mode",
        "cfg",
        "n",
        "pulses",
        "engaged",
        "binding",
        "override",
        "_ahead",
        "_rule",
    )

    def __init__(
        self,
        joints: Sequence[JointLimits],
        cart: CartesianLimits,
        step_t: float,
        mode: LimiterMode = LimiterMode.PREDICTIVE,
        settings: LimiterSettings | None = None,
    ):
        if not joints:
            raise ValueError("the limiter needs at least one joint")
        if step_t <= 0.0:
            raise ValueError(f"step must be positive, got {step_t}")
        self.joints = tuple(joints)
        self.cart = cart
        self.step_t = step_t
        self.mode = LimiterMode(mode)
        self.cfg = settings or LimiterSettings()
        self.n = len(self.joints)
        self.pulses = 0
        self.engaged = False
        self.binding = Binding()
        self.override = 1.0
        plan = _planned_limits(self.joints, self.cfg)
        self._ahead = PathAhead(plan, cart.feed_max, step_t, self.cfg.preview_merge)
        self._rule: LimiterPolicy
        if self.mode is LimiterMode.PAPER:
            self._rule = PaperRule(self.joints, cart, step_t, self.cfg, self.binding)
        else:
            self._rule = PredictiveRule(plan, cart, step_t, self.cfg, self._ahead, self.binding)

    @property
    def position_hold(self) -> bool:
        """The speed is held at zero before a position limit (the last step's decision)."""
        return self._rule.position_hold

    @property
    def reason(self) -> str | None:
        """What the limiter is holding back for, e.g. "position limit j1" (None when released)."""
        b = self.binding
        if b.kind is None or not self.engaged:
            return None
        return f"{b.kind.value} limit {self.joints[b.joint].name}"

    def set_caps(self, caps: Sequence[tuple[float, float]]) -> None:
        """The path's own speed caps ahead, (s where it begins, v_max), the end of the path included.

        The S-curve brakes for them with the full Cartesian acceleration; where the joints cannot
        take that, the limiter starts braking for them earlier, with what the joints can take.
        Stop points (v_max = 0) are kept apart: they bind from farthest away.
        """
        self._ahead.set_caps(caps)

    def set_preview(self, s: PathSamples, q: JointRows, junctions: Sequence[float] = ()) -> list[JointCap]:
        """Joint values sampled along the path ahead (the pipeline's reachability scan), rows by s.

        The past samples cannot see a feature of q(s) narrower than the stopping distance (a
        NURBS curvature peak, the wrist passing close to a singular pose) coming in time; the
        path is known ahead, though, and so are its joint values. Per sampled interval the
        speed each joint allows there, v <= qdot_max / |q'| and v <= sqrt(share qddot_max / |q''|)
        (finite differences; the curvature taken as the largest of the neighbouring samples, since
        sampling flattens a narrow peak), becomes a joint cap that `update` brakes for with what
        the joints can take. Differences are never taken across a stop point (set with
        `set_caps` before): the path comes to rest there and may leave in a new direction.
        At `junctions` (path positions that are samples, the moves' ends) q'(s) may step although
        the path goes on: the tool axis's turning rate changes there. The joint's speed then steps
        by |delta q'| v within one step, so the junction is a cap of its own, a point (s_begin =
        s_end): v <= qddot_max Ts / |delta q'|.
        Returns the caps in path order (neighbours within `preview_merge` of each other merged), so
        the caller can refuse the stretches that no speed gets through.
        """
        return self._ahead.set_preview(s, q, junctions)

    def forget(self) -> None:
        """Drop the history: after a standstill the path may leave in a new direction (a corner)."""
        self._rule.forget()

    def update(self, s: float, v: float, a: float, q: Sequence[float], v_desired: float) -> float:
        """Observe the state reached this step and return the set speed for the next one."""
        out = self._rule.decide(s, v, a, q, v_desired)
        self._count(out, v_desired)
        return out

    def _count(self, out: float, v_desired: float) -> None:
        self.override = out / v_desired if v_desired > 0.0 else 1.0
        if v_desired <= 0.0:
            return
        if not self.engaged and out < v_desired * (1.0 - self.cfg.hysteresis):
            self.engaged = True
            self.pulses += 1
        elif self.engaged and out >= v_desired * (1.0 - self.cfg.release_band):
            self.engaged = False


def _interval_curvature(ps: np.ndarray, pq: np.ndarray, reach: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per interval between samples (rows by s): its length, its chord's slope dq/ds, and the
    largest curvature |delta slope| / mean ds at its two end samples and `reach` samples more on
    each side (sampling flattens a narrow peak)."""
    ds = np.diff(ps)
    slope = np.diff(pq, axis=0) / ds[:, None]
    curv = np.zeros_like(slope)
    if len(ps) > 2:
        c = np.abs(np.diff(slope, axis=0)) / (0.5 * (ds[1:] + ds[:-1]))[:, None]
        # Interval k ends at samples k and k+1: rows k-1 and k of c, ends repeated.
        w = reach + 1
        pad = np.vstack([c[:1]] * w + [c] + [c[-1:]] * w)
        m = len(slope)
        curv = np.maximum.reduce([pad[i : i + m] for i in range(2 * w)])
    return ds, slope, curv


def _next_lower(values: Sequence[float]) -> list[int]:
    """For each index, the next one with a strictly lower value (len(values) if none)."""
    n = len(values)
    nxt = [n] * n
    stack: list[int] = []
    for i in range(n - 1, -1, -1):
        while stack and values[stack[-1]] >= values[i]:
            stack.pop()
        nxt[i] = stack[-1] if stack else n
        stack.append(i)
    return nxt


def _lead(accel: float, jerk: float, step_t: float) -> float:
    """How far (mm/s) to keep the set speed ahead of the speed for the S-curve to accelerate at
    just under `accel`, taken over each step (as the joints' finite differences see it).

    A lead of under J Ts^2 / 4 the S-curve makes up within each step (a triangle of jerk), so it
    gains r per step: r = a Ts. A larger one it chases, re-planned every step: it holds the
    acceleration a at which it can still level off (a^2 / 2J) within the lead that is left after
    the step (r less about 0.77 a Ts, measured), so r = 0.75 a Ts + a^2 / 2J is under it. 5 % off
    the larger of the two: the S-curve never exceeds a (tests/test_limiter.py sweeps it).
    """
    within = accel * step_t
    quick = 0.25 * jerk * step_t * step_t
    if within > quick:
        within = quick
    chase = 0.75 * accel * step_t + 0.5 * accel * accel / jerk
    return 0.95 * (within if within > chase else chase)


def _stop_after_step(v: float, a: float, a_stop: float, a_max: float, jerk: float, step_t: float) -> float:
    """Distance (mm) to rest when the time-optimal stop at `a_stop` begins one step from now.

    Meanwhile the S-curve may still follow its plan at full jerk: the speed and acceleration it
    can reach by then bound the stop, which grows with both. That acceleration may exceed
    a_stop (>= |a|) only upwards, and the stop still decelerates at a_stop at most.
    """
    a1 = min(a_max, a + jerk * step_t)
    v1 = v + step_t * (a + 0.5 * jerk * step_t)
    d1 = step_t * (v + step_t * (0.5 * a + jerk * step_t / 6.0))
    direction, t1, t2, t3 = stop_phases(v1, a1, a_stop, jerk)
    return d1 + phases_distance(direction, v1, a1, jerk, t1, t2, t3)


def _brake_speed(v_target: float, dist: float, a_brake: float, jerk: float, t_react: float) -> float:
    """The highest speed from which a jerk-limited deceleration reaches v_target within dist.

    Uses the symmetric S-curve deceleration (v0^2 - vt^2) / (2 A) + (v0 + vt) A / (2 J), which
    over-estimates the distance of the triangular profiles of small speed changes, plus the
    reaction time travelled at v0: so the answer never exceeds the true one.
    """
    if dist <= 0.0:
        return v_target
    k = a_brake / (2.0 * jerk)
    b = a_brake * (k + t_react)
    disc = b * b + v_target * v_target + 2.0 * a_brake * (dist - v_target * k)
    # Staying at v_target is always possible, whatever the conservative formula says.
    if disc <= b * b:
        return v_target
    return max(v_target, math.sqrt(disc) - b)
