"""Exponentially weighted moving average of the joint accelerations (paper section 4.6, eqs. 11-18).

Joint accelerations computed from the commanded positions oscillate with every S-curve transition;
the filter x_k = alpha x_{k-1} + (1 - alpha) x_k (eq. 11) smooths them so that a fit can predict
them. alpha = m / (m + 1) (eq. 12) with m the number of data points; as a first-order lag
H(s) = 1 / (tau s + 1) (eqs. 13-14) its time constant is tau = m Ts (eq. 15) and its gain
1 / sqrt((tau w)^2 + 1) (eq. 16). The S-curve's acceleration rise time A_r / J_m (eq. 1) sets the
frequency to keep: a 95 % gain there gives tau (eq. 17) and m (eq. 18).
"""

from __future__ import annotations

import math

_GAIN = 0.95


def filter_points(accel: float, jerk: float, step_t: float) -> float:
    """Eq. 18: m = A_r / (Ts J_m) * sqrt(1 - 0.95^2) / 0.95."""
    if accel <= 0.0 or jerk <= 0.0 or step_t <= 0.0:
        raise ValueError(f"filter_points needs positive accel, jerk and step, got {accel}, {jerk}, {step_t}")
    return accel / (step_t * jerk) * math.sqrt(1.0 - _GAIN * _GAIN) / _GAIN


def filter_factor(m: float) -> float:
    """Eq. 12: alpha = m / (m + 1)."""
    if m < 0.0:
        raise ValueError(f"the number of filter points must not be negative, got {m}")
    return m / (m + 1.0)


def time_constant(m: float, step_t: float) -> float:
    """Eq. 15: tau = m Ts."""
    return m * step_t


def gain(tau: float, omega: float) -> float:
    """Eq. 16: |H(j omega)| of the first-order lag."""
    return 1.0 / math.sqrt((tau * omega) ** 2 + 1.0)


class EwmaFilter:
    """Eq. 11 on one value per joint; the first sample initialises the average."""

    __slots__ = ("alpha", "value", "_primed")

    def __init__(self, alpha: float, n: int):
        if not 0.0 <= alpha < 1.0:
            raise ValueError(f"filter factor alpha must be in [0, 1), got {alpha}")
        self.alpha = alpha
        self.value = [0.0] * n
        self._primed = False

    def reset(self) -> None:
        self._primed = False

    def update(self, x) -> list[float]:
        v = self.value
        if not self._primed:
            v[:] = [float(xi) for xi in x]
            self._primed = True
            return v
        al = self.alpha
        be = 1.0 - al
        for i, xi in enumerate(x):
            v[i] = al * v[i] + be * xi
        return v
