"""Position limits in the paper's section 6: soft limits, the abort-speed bound and proximity slowing.

- Soft limits: a buffer kept free inside every position limit (`[limiter] soft_buffer`); the
  limiter plans against the narrowed range.
- Eq. 19: when a soft limit is violated the machine aborts with a trapezoidal deceleration A_f, so
  the buffer L allows at most V_max = sqrt(2 A_f L): the feed a buffer-only machine can be sold with.
- Proximity: the pulsed feed is reduced linearly with the remaining distance to the limit the joint
  is heading for, from full at `band` away down to zero at the limit.
"""

from __future__ import annotations

import math


def abort_speed(accel: float, buffer_d: float) -> float:
    """Eq. 19: V_max = sqrt(2 A_f L)."""
    if accel <= 0.0 or buffer_d < 0.0:
        raise ValueError(f"abort_speed needs accel > 0 and buffer >= 0, got {accel}, {buffer_d}")
    return math.sqrt(2.0 * accel * buffer_d)


def soft_range(lower: float | None, upper: float | None, buffer_d: float, name: str = "joint") -> tuple[float, float]:
    """The usable range of one joint: its limits moved inwards by the buffer (unlimited: +-inf)."""
    if lower is None or upper is None:
        return -math.inf, math.inf
    if buffer_d < 0.0:
        raise ValueError(f"{name}: soft buffer must not be negative, got {buffer_d}")
    lo, hi = lower + buffer_d, upper - buffer_d
    if lo >= hi:
        raise ValueError(f"{name}: soft buffer {buffer_d} leaves no usable range inside [{lower}, {upper}]")
    return lo, hi


def proximity_factor(q: float, rate: float, lo: float, hi: float, band: float) -> float:
    """Fraction (0..1) of the feed allowed at joint value q moving at `rate` (per s or per mm).

    Only the limit the joint is heading for counts, so a joint leaving a limit is never slowed.
    """
    if band <= 0.0:
        return 1.0
    if rate > 0.0:
        d = hi - q
    elif rate < 0.0:
        d = q - lo
    else:
        return 1.0
    if d >= band:
        return 1.0
    return max(0.0, d / band)
