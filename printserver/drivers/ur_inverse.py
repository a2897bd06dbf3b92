"""The UR closed-form inverse (see `printserver.drivers.dh_robot`), compiled with numba.

It runs every trajectory step of a UR-type arm: as plain Python floats it cost about 8 us a pose,
compiled about 1 us with the call. The arithmetic is the same IEEE operations in the same order
as the Python it replaced (numba compiles without fast-math, the math functions are the C
library's), and the branch walk, its pruning and its ties are the same, so the joints are too.

Imported only by a driver that uses the "ur" solver: numba costs about 0.4 s to import.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# CPython's math.degrees and math.radians multiply by these; numba's divide, a last bit apart
RAD_TO_DEG = 180.0 / math.pi
DEG_TO_RAD = math.pi / 180.0


@numba.njit("Tuple((int64, float64, float64))(float64, boolean, float64)", cache=True)
def _branches(c: float, acos: bool, reach_tol: float) -> tuple[int, float, float]:
    """Both solutions of cos(x) = c (acos) or sin(x) = c, or none (0) when |c| > 1 beyond rounding."""
    if abs(c) > 1.0 + reach_tol:
        return 0, 0.0, 0.0
    c = max(-1.0, min(1.0, c))
    if acos:
        v = math.acos(c)
        return 2, v, -v
    v = math.asin(c)
    return 2, v, math.pi - v


@numba.njit("float64(float64, float64, float64)", cache=True)
def _unwrap(th: float, off: float, seed: float) -> float:
    """The joint value (deg) of theta `th` (rad), on the turn nearest the seed's."""
    q = (th - off) * RAD_TO_DEG
    # Python's round: to even on a tie, as the interpreted solver did
    return q + 360.0 * round((seed - q) / 360.0)


@numba.njit(
    "Tuple((int64, float64, float64, float64, float64, float64, float64))(int64, float64, float64, float64, float64)",
    cache=True,
)
def _ordered(
    n: int, a: float, b: float, off: float, seed: float
) -> tuple[int, float, float, float, float, float, float]:
    """(count, theta, joint value, distance to the seed) twice, of a joint's branch values, nearest first."""
    if n == 0:
        return 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    qa, qb = _unwrap(a, off, seed), _unwrap(b, off, seed)
    da, db = abs(qa - seed), abs(qb - seed)
    if db < da:
        return 2, b, qb, db, a, qa, da
    return 2, a, qa, da, b, qb, db


@numba.njit(
    "Tuple((boolean, UniTuple(float64, 6)))(UniTuple(float64, 9), UniTuple(float64, 3), UniTuple(float64, 6), UniTuple(float64, 6), UniTuple(float64, 6), UniTuple(float64, 2), boolean)",
    cache=True,
)
def ur_inverse(
    r, p, seed, dims, off, tols, prune: bool
) -> tuple[bool, tuple[float, float, float, float, float, float]]:
    """The joints (deg) of the branch nearest the seed (all tuples of floats: r the rotation
    row-major, p the flange position, seed the joints in degrees, dims (d1, a2, a3, d4, d5, d6),
    off the table's offsets in rad, tols the driver's (REACH_TOL, SINGULAR_SIN): arguments, not
    globals, because numba's cache would not see a global change), and whether the pose is
    reachable."""
    reach_tol, singular_sin = tols
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
    px, py, pz = p
    d1, a2, a3, d4, d5, d6 = dims
    wx, wy, wz = px - d6 * r02, py - d6 * r12, pz - d6 * r22  # origin of frame 5
    rho = math.sqrt(wx * wx + wy * wy)  # not hypot: numba's differs from CPython's in the last bit
    best = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    found = False
    if rho < 1e-12:
        return found, best
    psi = math.atan2(wy, wx)
    best_dist = math.inf
    n1, a1, b1 = _branches(d4 / rho, False, reach_tol)
    o1 = _ordered(n1, psi + a1, psi + b1, off[0], seed[0])
    for i1 in range(o1[0]):
        th1, q1, dist1 = (o1[1], o1[2], o1[3]) if i1 == 0 else (o1[4], o1[5], o1[6])
        if prune and dist1 > best_dist:
            continue
        s1, c1 = math.sin(th1), math.cos(th1)
        n5, a5, b5 = _branches((s1 * px - c1 * py - d4) / d6, True, reach_tol)
        o5 = _ordered(n5, a5, b5, off[4], seed[4])
        for i5 in range(o5[0]):
            th5, q5, dist5 = (o5[1], o5[2], o5[3]) if i5 == 0 else (o5[4], o5[5], o5[6])
            dist = dist1 + dist5
            if prune and dist > best_dist:
                continue
            s5, c5 = math.sin(th5), math.cos(th5)
            if abs(s5) < singular_sin:
                th6 = seed[5] * DEG_TO_RAD + off[5]
            else:
                th6 = math.atan2((c1 * r11 - s1 * r01) / s5, (s1 * r00 - c1 * r10) / s5)
            q6 = _unwrap(th6, off[5], seed[5])
            dist += abs(q6 - seed[5])
            if prune and dist > best_dist:
                continue
            s6, c6 = math.sin(th6), math.cos(th6)
            # frame 4 (origin, x axis) = T_0_6 T_6^-1 T_5^-1, seen from frame 1: a planar two-link arm
            ox = wx + d5 * (s6 * r00 + c6 * r01)
            oy = wy + d5 * (s6 * r10 + c6 * r11)
            oz = wz + d5 * (s6 * r20 + c6 * r21)
            xx = c5 * (c6 * r00 - s6 * r01) - s5 * r02
            xy = c5 * (c6 * r10 - s6 * r11) - s5 * r12
            xz = c5 * (c6 * r20 - s6 * r21) - s5 * r22
            u, v = c1 * ox + s1 * oy, oz - d1
            c3 = (u * u + v * v - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
            n3, a3b, b3b = _branches(c3, True, reach_tol)
            o3 = _ordered(n3, a3b, b3b, off[2], seed[2])
            for i3 in range(o3[0]):
                th3, q3, dist3 = (o3[1], o3[2], o3[3]) if i3 == 0 else (o3[4], o3[5], o3[6])
                dist3 += dist
                if prune and dist3 > best_dist:
                    continue
                th2 = math.atan2(v, u) - math.atan2(a3 * math.sin(th3), a2 + a3 * math.cos(th3))
                q2 = _unwrap(th2, off[1], seed[1])
                q4 = _unwrap(math.atan2(xz, c1 * xx + s1 * xy) - th2 - th3, off[3], seed[3])
                total = dist3 + abs(q2 - seed[1]) + abs(q4 - seed[3])
                if total < best_dist:
                    best, best_dist, found = (q1, q2, q3, q4, q5, q6), total, True
    return found, best


@numba.njit(
    "float64[:, :](float64[:, ::1], float64[:, ::1], boolean[::1], UniTuple(float64, 6), UniTuple(float64, 6), UniTuple(float64, 6), UniTuple(float64, 2), boolean)",
    cache=True,
    nogil=True,  # a plan made beside the real-time loop leaves it the interpreter meanwhile
)
def ur_inverse_many(rot, xyz, ok, seed, dims, off, tols, prune: bool):
    """`ur_inverse` pose by pose (rows of rot (n, 9) and xyz (n, 3); ok: the rows whose inputs are
    finite), each seeded with the last: the joints of the rows before the first unreachable or
    bad one, as an (m, 6) array. The feed plan's scan takes thousands at once."""
    n = rot.shape[0]
    out = np.empty((n, 6))
    for i in range(n):
        if not ok[i]:
            return out[:i]
        r = (rot[i, 0], rot[i, 1], rot[i, 2], rot[i, 3], rot[i, 4], rot[i, 5], rot[i, 6], rot[i, 7], rot[i, 8])
        found, best = ur_inverse(r, (xyz[i, 0], xyz[i, 1], xyz[i, 2]), seed, dims, off, tols, prune)
        if not found:
            return out[:i]
        for j in range(6):
            out[i, j] = best[j]
        seed = best
    return out
