"""Exact time-to-stop and distance-to-stop of a jerk-limited motion (paper section 4.2, eqs. 1-6,
Tables I and II).

The question: from speed v0 and acceleration a0, with |a| <= A and |j| <= J, what is the
minimum-time way to v = 0, a = 0, and how long and how far is it? This is what ruckig's velocity
interface computes with target velocity 0 and target acceleration 0.

Derivation
----------
With constant jerk j over t, a(t) = a0 + j t, v(t) = v0 + a0 t + j t^2/2, and the speed change
while the acceleration goes from a to b is (b^2 - a^2) / (2 j).

*Direction.* Releasing the acceleration at once (jerk -sign(a0) J until a = 0) ends at the
release speed

    V_r = v0 + a0 |a0| / (2J).

If V_r > 0 the stop must decelerate (net negative acceleration); if V_r < 0 it must accelerate;
if V_r = 0 the release alone is the stop. The case V_r < 0 is the mirror image of V_r > 0 under
(v, a, j) -> (-v, -a, -j), which leaves times unchanged and negates distances, so only V_r >= 0
needs solving (we call the sign used `direction`, +1 or -1).

*Shape.* With V_r >= 0 the time-optimal profile is bang-bang in jerk: -J from a0 down to a
peak deceleration -a_p (phase t1), optionally a plateau at -A (t2), then +J back to 0 (t3).
Without the plateau the speed balance is

    v0 + (a0^2 - a_p^2)/(2J) - a_p^2/(2J) = 0   =>   a_p^2 = J W,   W = v0 + a0^2 / (2J).

W is the speed the motion would have at a = 0 on the same jerk line: for a0 > 0 it is the peak
speed reached while the acceleration falls to zero (eq. 2 with its sign corrected); for a0 < 0 it
is the speed at which the convex fall began. The same W, with +a0^2, governs both signs.
If sqrt(J W) <= A (that is W <= A^2/J):

    t1 = (a0 + sqrt(J W)) / J,  t2 = 0,  t3 = sqrt(J W) / J,   T = a0/J + 2 sqrt(W/J).

Otherwise the deceleration saturates at -A:

    t1 = (a0 + A) / J,  t3 = A / J,  t2 = (W - A^2/J) / A,      T = a0/J + W/A + A/J.

Both branches meet with equal value and slope at W = A^2/J. a_p >= a0 (so t1 >= 0) is exactly
V_r >= 0. The distance is the sum of the three cubic pieces.

Entry phases (Fig. 3), read off the solution in the decelerating frame: RISING when a0 > 0 (the
speed still rises during t1), CONVEX_FALL when the deceleration still builds (t1 > 0, a0 <= 0),
LINEAR_FALL on the plateau (t1 = 0, t2 > 0), CONCAVE_FALL in the final release (only t3 left).

Where the paper is wrong
------------------------
- Eq. 2 and Table I: V_int = V0 - A0^2/(2J) has the wrong sign; the speed keeps rising while the
  acceleration falls to zero, V_int = V0 + A0^2/(2J) (850 mm/s at (800, 2000), not 750).
- Table I row 1: t_fall = |(V_int + A_f)/(A_f + J_m)| adds speed to acceleration and
  acceleration to jerk; the fall from (V_int, 0) with a plateau is V_int/A + A/J.
- Table I row 3: t_total = 2 sqrt((V_int + A0)/J) adds a speed and an acceleration; it is
  A0/J + 2 sqrt(V_int/J).
- Table II uses V2 = V0 + (A0^2 - A_f^2)/(2J) (eq. 4, correct, with signed A_f = -A) and eq. 6,
  which is correct with that sign convention; but row 3, 2 sqrt((V0 + A0^2/J + A0/J)/J), is not
  dimensionally consistent; it is A0/J + 2 sqrt(W/J) with W = V0 + A0^2/(2J) (A0 < 0, so A0/J
  subtracts the part of the fall already done). Taking W = V0 - A0^2/(2J) there would
  under-estimate the stop (0.275 s instead of 0.308 s at (800, -2000)), the unsafe direction.
- "Replace J_m with -J_m on S_FALL_CONCAVE" does not give the remaining release |A0|/J.
- The tables miss the case V_r < 0 (a0 < 0 and v0 < a0^2/(2J)): even an immediate release
  drives the speed below zero, and the time-optimal stop reverses; its distance is negative.

Everything here is plain float math: the limiter calls it every step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numba


class EntryPhase(Enum):
    """Where the entry state sits on the stop profile (the paper's S_FALL_* states)."""

    REST = "rest"  # already at v = 0, a = 0
    RISING = "rising"  # acceleration still pushes the speed away from zero
    CONVEX_FALL = "convex_fall"  # deceleration still building toward its peak
    LINEAR_FALL = "linear_fall"  # on the constant-deceleration plateau, a = -a_max
    CONCAVE_FALL = "concave_fall"  # final release of the deceleration back to zero


@dataclass(frozen=True, slots=True)
class StopProfile:
    """The minimum-time stop from (v0, a0).

    In the decelerating frame the jerk is -j_max for t1_t, 0 for t2_t (at -a_max) and +j_max for
    t3_t; in the original frame multiply every jerk by `direction` (+1.0 or -1.0).
    `reverses` is True when the speed passes through zero before coming to rest.
    """

    t1_t: float
    t2_t: float
    t3_t: float
    total_t: float
    distance_d: float
    direction: float
    reverses: bool
    entry: EntryPhase


def _check(v0: float, a0: float, a_max: float, j_max: float) -> None:
    if not (a_max > 0.0 and j_max > 0.0 and math.isfinite(a_max) and math.isfinite(j_max)):
        raise ValueError(f"time-to-stop needs finite a_max > 0 and j_max > 0, got {a_max}, {j_max}")
    if not (math.isfinite(v0) and math.isfinite(a0)):
        raise ValueError(f"time-to-stop needs a finite state, got v0={v0}, a0={a0}")
    if abs(a0) > a_max * (1.0 + 1e-9):
        raise ValueError(f"time-to-stop: |a0| = {abs(a0)} exceeds a_max = {a_max}")


@numba.njit("UniTuple(float64, 4)(float64, float64, float64, float64)", cache=True)
def stop_phases(v0: float, a0: float, a_max: float, j_max: float) -> tuple[float, float, float, float]:
    """(direction, t1, t2, t3) of the stop; see the module docstring. Unchecked: for per-step
    callers that validated their limits once (the profile generator)."""
    direction = 1.0 if v0 + a0 * abs(a0) / (2.0 * j_max) >= 0.0 else -1.0
    v = direction * v0
    a = direction * a0
    w = v + a * a / (2.0 * j_max)
    if w * j_max <= a_max * a_max:
        a_p = math.sqrt(max(w * j_max, 0.0))
        t2 = 0.0
    else:
        a_p = a_max
        t2 = (w - a_max * a_max / j_max) / a_max
    # a0 within rounding of -a_p (entry on the plateau or the release) must not give t1 < 0.
    t1 = max((a + a_p) / j_max, 0.0)
    return direction, t1, t2, a_p / j_max


def time_to_stop(v0: float, a0: float, a_max: float, j_max: float) -> float:
    """Minimum time (s) to reach v = 0, a = 0 from (v0 mm/s, a0 mm/s^2) under |a| <= a_max,
    |j| <= j_max."""
    _check(v0, a0, a_max, j_max)
    _, t1, t2, t3 = stop_phases(v0, a0, a_max, j_max)
    return t1 + t2 + t3


@numba.njit("float64(float64, float64, float64, float64, float64, float64, float64)", cache=True)
def phases_distance(direction: float, v0: float, a0: float, j_max: float, t1: float, t2: float, t3: float) -> float:
    """Signed distance of the stop described by `stop_phases`."""
    v = direction * v0
    a = direction * a0
    d = v * t1 + a * t1 * t1 / 2.0 - j_max * t1 * t1 * t1 / 6.0
    v += a * t1 - j_max * t1 * t1 / 2.0
    a -= j_max * t1
    d += v * t2 + a * t2 * t2 / 2.0
    v += a * t2
    d += v * t3 + a * t3 * t3 / 2.0 + j_max * t3 * t3 * t3 / 6.0
    return direction * d


def distance_to_stop(v0: float, a0: float, a_max: float, j_max: float) -> float:
    """Signed distance (mm) covered by the minimum-time stop of `time_to_stop`; negative when the
    stop reverses (a0 < 0 and v0 < a0^2 / (2 j_max))."""
    _check(v0, a0, a_max, j_max)
    direction, t1, t2, t3 = stop_phases(v0, a0, a_max, j_max)
    return phases_distance(direction, v0, a0, j_max, t1, t2, t3)


def stop_profile(v0: float, a0: float, a_max: float, j_max: float) -> StopProfile:
    """The whole minimum-time stop from (v0, a0): phase durations, total, distance, entry phase."""
    _check(v0, a0, a_max, j_max)
    direction, t1, t2, t3 = stop_phases(v0, a0, a_max, j_max)
    a = direction * a0
    if t1 + t2 + t3 == 0.0:
        entry = EntryPhase.REST
    elif a > 0.0:
        entry = EntryPhase.RISING
    elif t1 > 0.0:
        entry = EntryPhase.CONVEX_FALL
    elif t2 > 0.0:
        entry = EntryPhase.LINEAR_FALL
    else:
        entry = EntryPhase.CONCAVE_FALL
    reverses = (direction < 0.0) if v0 >= 0.0 else (direction > 0.0)
    return StopProfile(
        t1_t=t1,
        t2_t=t2,
        t3_t=t3,
        total_t=t1 + t2 + t3,
        distance_d=phases_distance(direction, v0, a0, j_max, t1, t2, t3),
        direction=direction,
        reverses=reverses,
        entry=entry,
    )
