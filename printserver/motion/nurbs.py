"""A NURBS curve re-parameterized by arc length, cheap to evaluate per trajectory step.

The paper's introduction has the CAM program hand NURBS paths to the controller in their native
form; the trajectory generator then needs the point at a given path length s, every step. The
curve is evaluated exactly (as a B-spline in homogeneous coordinates, scipy.interpolate.BSpline,
vectorized over many parameters at once) only while the table is built:

1. the parameter range is cut at the knots and each span is subdivided adaptively until
   (a) 8-point Gauss-Legendre arc length on the piece agrees with the sum over its two halves and
   (b) the cubic Hermite interpolant in s through the piece's end points and unit tangents matches
   the curve at the piece's middle, both to `tol_d` (default 1e-8 of the control polygon's length,
   which bounds the curve's length), and (c) the interpolant's speed a quarter of the way in is 1 within 1e-7;
2. each piece stores its Hermite polynomial in the local fraction t = (s - s_i) / h_i.

Per step, `position(s)` is a bisect plus one cubic, no curve evaluation, compiled: one call on the
table's rows costs 0.6 us, where the same arithmetic on Python floats and the array made of them
cost 1.5. The exact curvature is
sampled at every piece's ends and middle for the speed caps. A stationary point of the curve
(C'(u) = 0, as where a control point is repeated: LinuxCNC's G5.2 starts so when the first point
repeats the current one) has no tangent and unbounded curvature: it is a kink with a full stop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_GL_X = 0.5 * (_GL_X + 1.0)  # on [0, 1]
_GL_W = 0.5 * _GL_W
MAX_DEPTH = 40
SPEED_TOL = 1e-7  # |ds_true/ds - 1| accepted at a piece's middle
MAX_TURN_R = np.radians(20.0)  # a piece may not turn more than this: keeps the midpoint check representative
STILL_REL = 1e-12  # a parametric speed below this fraction of the curve's largest is a stationary point


def clamped_uniform_knots(n_points: int, degree: int) -> list[float]:
    inner = n_points - degree - 1
    return [0.0] * (degree + 1) + [i / (inner + 1) for i in range(1, inner + 1)] + [1.0] * (degree + 1)


@dataclass(frozen=True, slots=True)
class NurbsTable:
    """The arc-length table of one curve: piece i covers s in [s_d[i], s_d[i+1]]."""

    s_d: np.ndarray  # (N+1,) cumulative length at the piece boundaries, s_d[0] = 0
    coef: np.ndarray  # (N, 4, 3) Hermite polynomial per piece in t: c0 + c1 t + c2 t^2 + c3 t^3
    h_d: np.ndarray  # (N,) piece lengths
    u: np.ndarray  # (N+1,) curve parameter at the boundaries
    kappa_max: np.ndarray  # (N,) largest sampled curvature on each piece, 1/mm
    kinks: tuple[tuple[float, float], ...]  # (s_d, angle_r) at knots where the tangent jumps
    # per piece, for `position` (every step): s_d, h_d and coef in one row of 14, as the compiled
    # evaluation takes them (one array for three: every array argument costs the call its unboxing)
    rows: np.ndarray

    @property
    def length_d(self) -> float:
        return float(self.s_d[-1])

    def _piece(self, s_d: float) -> int:
        return _piece_at(s_d, self.rows)

    def position(self, s_d: float) -> np.ndarray:
        out = np.empty(3)
        _position(s_d, self.rows, out)
        return out

    def tangent(self, s_d: float) -> np.ndarray:
        i = self._piece(s_d)
        c = self.coef[i]
        t = (s_d - self.s_d[i]) / self.h_d[i]
        d = c[1] + t * (2.0 * c[2] + 3.0 * t * c[3])
        return d / np.linalg.norm(d)

    def positions(self, s_d: np.ndarray) -> np.ndarray:
        """Vectorized `position` for previews and tests."""
        i = np.clip(np.searchsorted(self.s_d, s_d, side="right") - 1, 0, len(self.h_d) - 1)
        t = ((s_d - self.s_d[i]) / self.h_d[i])[:, None]
        c = self.coef[i]
        return c[:, 0] + t * (c[:, 1] + t * (c[:, 2] + t * c[:, 3]))


class _Curve:
    """Exact rational evaluation: C(u) = N(u) / w(u) with (N, w) a polynomial B-spline."""

    def __init__(self, points: np.ndarray, weights: np.ndarray, knots: np.ndarray, degree: int):
        # Imported on first use: scipy.interpolate costs about 0.5 s to import, which every worker,
        # door helper and CLI call would pay at start even when no job of theirs has a NURBS move.
        from scipy.interpolate import BSpline

        hom = np.hstack([points * weights[:, None], weights[:, None]])
        # derivatives through __call__(nu=...): they are per span, so repeated inner knots are fine
        self.b0 = BSpline(knots, hom, degree, extrapolate=False)

    def eval(self, u: np.ndarray, order: int) -> list[np.ndarray]:
        h0 = self.b0(u)
        w = h0[:, 3:]
        p = h0[:, :3] / w
        out = [p]
        if order >= 1:
            h1 = self.b0(u, 1)
            d1 = (h1[:, :3] - p * h1[:, 3:]) / w
            out.append(d1)
        if order >= 2:
            h2 = self.b0(u, 2) if self.b0.k >= 2 else np.zeros_like(h0)
            out.append((h2[:, :3] - 2.0 * d1 * h1[:, 3:] - p * h2[:, 3:]) / w)
        return out

    def speed(self, u: np.ndarray) -> np.ndarray:
        return np.linalg.norm(self.eval(u, 1)[1], axis=1)

    def gl_length(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        x = a[:, None] + (b - a)[:, None] * _GL_X[None, :]
        sp = self.speed(x.ravel()).reshape(x.shape)
        return (b - a) * (sp @ _GL_W)


def _unit(d: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(d, axis=1, keepdims=True)
    fb = fallback / np.maximum(np.linalg.norm(fallback, axis=1, keepdims=True), 1e-300)
    return np.where(n > 1e-12, d / np.maximum(n, 1e-300), fb)


def _hermite(p0, t0, p1, t1, h):
    h = h[:, None]
    return np.stack([p0, h * t0, 3.0 * (p1 - p0) - h * (2.0 * t0 + t1), 2.0 * (p0 - p1) + h * (t0 + t1)], axis=1)


def _curvature(d1: np.ndarray, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Curvature at each sample, and which samples are stationary (C'(u) = 0, e.g. a repeated
    control point): there the curvature is unbounded, kappa ~ 1/sqrt(s), and it is left out (NaN)."""
    sp = np.linalg.norm(d1, axis=1)
    still = sp <= STILL_REL * sp.max()
    with np.errstate(divide="ignore", invalid="ignore"):
        kap = np.linalg.norm(np.cross(d1, d2), axis=1) / sp**3
    return np.where(still, np.nan, kap), still


def build_table(points, degree: int, weights=None, knots=None, tol_d: float | None = None) -> NurbsTable:
    """Arc-length table of a NURBS; the inputs are assumed checked (see printserver.jobdoc)."""
    pts = np.asarray(points, dtype=float)
    n = len(pts)
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=float)
    kv = np.asarray(clamped_uniform_knots(n, degree) if knots is None else knots, dtype=float)
    curve = _Curve(pts, w, kv, degree)
    if tol_d is None:
        poly = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
        tol_d = max(1e-8 * poly, 1e-10)
    spans = np.unique(kv[degree : n + 1])
    a = np.repeat(spans[:-1], 4) + np.tile(np.arange(4) / 4.0, len(spans) - 1) * np.repeat(np.diff(spans), 4)
    b = np.append(a[1:], spans[-1])
    keep = b > a
    a, b = a[keep], b[keep]
    la = np.full(len(a), np.nan)
    leaves_a, leaves_b, leaves_l = [], [], []
    for _ in range(MAX_DEPTH):
        if len(a) == 0:
            break
        c = 0.5 * (a + b)
        whole = np.where(np.isnan(la), curve.gl_length(a, b), la)
        l1, l2 = curve.gl_length(a, c), curve.gl_length(c, b)
        ends = np.concatenate([a, np.nextafter(b, -np.inf), c])
        p, d1 = curve.eval(ends, 1)
        m = len(a)
        pa, pb, pc = p[:m], p[m : 2 * m], p[2 * m :]
        chord = pb - pa
        ta, tb = _unit(d1[:m], chord), _unit(d1[m : 2 * m], chord)
        h = l1 + l2
        coef = _hermite(pa, ta, pb, tb, np.maximum(h, 1e-300))
        t = (l1 / np.maximum(h, 1e-300))[:, None]
        mid = coef[:, 0] + t * (coef[:, 1] + t * (coef[:, 2] + t * coef[:, 3]))
        err = np.linalg.norm(mid - pc, axis=1)
        # the interpolant's own speed must be 1 too, so that equal steps in s are equal distances
        # its error is odd about the middle, so it is looked at a quarter of the way in
        dq = coef[:, 1] + 0.25 * (2.0 * coef[:, 2] + 0.75 * coef[:, 3])
        speed_err = np.abs(np.linalg.norm(dq, axis=1) / np.maximum(h, 1e-300) - 1.0)
        turn = np.arccos(np.clip(np.sum(ta * tb, axis=1), -1.0, 1.0))
        ok = (np.abs(whole - h) <= tol_d) & (err <= tol_d) & (speed_err <= SPEED_TOL) & (turn <= MAX_TURN_R)
        ok |= h <= tol_d  # a vanishing piece cannot be refined further, and does not matter
        leaves_a.append(a[ok])
        leaves_b.append(b[ok])
        leaves_l.append(h[ok])
        bad = ~ok
        a, b, la = (
            np.concatenate([a[bad], c[bad]]),
            np.concatenate([c[bad], b[bad]]),
            np.concatenate([l1[bad], l2[bad]]),
        )
    if len(a):  # depth exhausted (a cusp): keep the finest pieces rather than fail
        leaves_a.append(a)
        leaves_b.append(b)
        leaves_l.append(curve.gl_length(a, b))
    a = np.concatenate(leaves_a)
    order = np.argsort(a)
    a, b, h = a[order], np.concatenate(leaves_b)[order], np.concatenate(leaves_l)[order]
    nz = h > 0.0
    a, b, h = a[nz], b[nz], h[nz]
    m = len(a)
    ends = np.concatenate([a, np.nextafter(b, -np.inf), 0.5 * (a + b)])
    p, d1, d2 = curve.eval(ends, 2)
    chord = p[m : 2 * m] - p[:m]
    ta, tb = _unit(d1[:m], chord), _unit(d1[m : 2 * m], chord)
    pa = p[:m]
    pb = np.vstack([p[1:m], p[2 * m - 1 : 2 * m]])  # the next piece's start: the table is continuous
    coef = _hermite(pa, ta, pb, tb, h)
    kap, still = _curvature(d1, d2)
    # a piece's cap comes from its other samples; near a stationary point the S-curve is at rest
    kap = np.nan_to_num(np.fmax.reduce(kap.reshape(3, m), axis=0), nan=0.0)
    s = np.concatenate([[0.0], np.cumsum(h)])
    cosj = np.clip(np.sum(tb[:-1] * ta[1:], axis=1), -1.0, 1.0)
    ang = np.arccos(cosj)
    turns = {float(s[i + 1]): float(ang[i]) for i in np.nonzero(ang > np.radians(0.1))[0]}
    # the tangent is undefined at a stationary point (and the curvature unbounded next to it): a full stop
    for at in np.concatenate([s[:-1][still[:m]], s[1:][still[m : 2 * m]]]):
        turns[float(at)] = float(np.pi)
    kinks = tuple(sorted(turns.items()))
    return NurbsTable(
        s_d=s,
        coef=coef,
        h_d=h,
        u=np.append(a, b[-1]),
        kappa_max=kap,
        kinks=kinks,
        rows=np.column_stack([s[:-1], h, coef.reshape(m, 12)]),
    )


@numba.njit("int64(float64, float64[:, ::1])", cache=True)
def _piece_at(s_d: float, rows: np.ndarray) -> int:
    """The piece of the table's `rows` that s_d is on (bisect_right on their starts; the first
    before the start, the last past the end)."""
    lo, hi = 0, rows.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if s_d < rows[mid, 0]:
            hi = mid
        else:
            lo = mid + 1
    return max(lo - 1, 0)


@numba.njit("void(float64, float64[:, ::1], float64[::1])", cache=True)
def _position(s_d: float, rows: np.ndarray, out: np.ndarray) -> None:
    """`NurbsTable.position` into `out`: the cubic of s_d's piece at s_d."""
    i = _piece_at(s_d, rows)
    t = (s_d - rows[i, 0]) / rows[i, 1]
    for k in range(3):
        out[k] = rows[i, 2 + k] + t * (rows[i, 5 + k] + t * (rows[i, 8 + k] + t * rows[i, 11 + k]))
