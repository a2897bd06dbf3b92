"""Quadratic fitting of recent joint samples, and the time (or distance) to a limit (paper eqs. 7-10).

The paper fits y = a t^2 + b t + c (eq. 7) through the present sample P[0] and the two previous
ones P[1], P[2], spaced one trajectory step Ts apart (eqs. 8-10), with t measured forward from the
present sample. `fit_uniform` is that, literally, and `first_crossing` gives the minimum real
positive root of the fitted quadratic against a limit: the paper's time-to-limit.

`fit_points` generalises it to three samples at arbitrary, distinct abscissae, one row of values
per joint. The predictive limiter uses it with the abscissa being the path length s of each
sample, spaced several steps (and millimetres) apart: q(s) is pure geometry, so its derivatives dq/ds and d2q/ds2 carry no speed
noise, and the samples can be far enough apart for the curvature to be meaningful. With abscissae
0, -Ts, -2Ts, `fit_points` reduces exactly to eqs. 8-10.
"""

from __future__ import annotations

import math
from collections.abc import Sequence


def fit_uniform(p0, p1, p2, step_t: float):
    """Eqs. 8-10: coefficients (a, b, c) of y = a t^2 + b t + c through y(0)=p0, y(-Ts)=p1, y(-2Ts)=p2."""
    c = p0
    b = (-1.5 * p0 + 2.0 * p1 - 0.5 * p2) / step_t
    a = (0.5 * p0 - p1 + 0.5 * p2) / (step_t * step_t)
    # Eqs. 8-10 measure t backwards (P[1] at t = Ts, P[2] at 2 Ts); predicting forward flips b.
    return a, -b, c


def fit_points(
    x0: float, y0: Sequence[float], x1: float, y1: Sequence[float], x2: float, y2: Sequence[float]
) -> tuple[list[float], list[float]]:
    """Per row i, (a_i, b_i) of y_i = a_i u^2 + b_i u + y0[i] with u = x - x0, through three samples.

    y0, y1, y2 hold one value per joint at the abscissae x0 (the present one), x1, x2 (the earlier
    ones, any order, all distinct). b_i is the slope dy_i/dx at x0 and 2 a_i the (constant) second
    derivative. Plain floats: on a handful of joints numpy costs more per step than it saves.
    """
    h1 = x1 - x0
    h2 = x2 - x0
    if h1 == 0.0 or h2 == 0.0 or h1 == h2:
        raise ValueError(f"quadratic fit needs three distinct abscissae, got {x0}, {x1}, {x2}")
    h12 = h1 - h2
    a_out: list[float] = []
    b_out: list[float] = []
    for p0, p1, p2 in zip(y0, y1, y2):
        d1 = (p1 - p0) / h1
        a = (d1 - (p2 - p0) / h2) / h12
        a_out.append(a)
        b_out.append(d1 - a * h1)
    return a_out, b_out


def first_crossing(a: float, b: float, c: float, limit: float) -> float:
    """The smallest root u > 0 of a u^2 + b u + c = limit, or +inf when there is none.

    This is the paper's time-to-limit (u = t) or, with the path-length fit, distance-to-limit.
    """
    cc = c - limit
    if a == 0.0 or abs(a) * 1e12 < abs(b):
        if b == 0.0:
            return math.inf
        u = -cc / b
        return u if u > 0.0 else math.inf
    disc = b * b - 4.0 * a * cc
    if disc < 0.0:
        return math.inf
    r = math.sqrt(disc)
    # The numerically stable pair of roots (no cancellation between b and r).
    q = -0.5 * (b + math.copysign(r, b))
    roots = (q / a, cc / q if q != 0.0 else math.inf)
    best = math.inf
    for u in roots:
        if 0.0 < u < best:
            best = u
    return best
