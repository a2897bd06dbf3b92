"""The closed-form inverses of `printserver.drivers.dh_robot` ("ur" and "spherical-wrist"),
compiled with numba.

They run every trajectory step of such an arm. As plain Python floats the UR form cost about
8 us a pose and the spherical wrist's (a PUMA 560) 15 us; compiled, about 1 us with the call, and
0.5 us a pose in a chain. The arithmetic is the same IEEE operations in the same order as the
Python they replaced (numba compiles without fast-math, the math functions are the C library's),
and the branch walk, its pruning and its ties are the same, so the joints are too, but for one
thing: the wrist centre's distance from joint 1's axis is a sqrt here, where the interpreted
spherical wrist took math.hypot (numba's hypot is not CPython's either), and the two differ in the
last bit of about one distance in six. The spherical wrist's joints then differ from the
interpreted solver's by up to some 1e-13 deg; up to 1e-9 deg near the elbow's and the shoulder's
singularities, where acos and asin magnify that bit; and by anything at a wrist singularity, where
it can move |sin theta5| across SINGULAR_SIN, or pick the other of two branches about as near the
seed.

Both solvers take the same arguments, so that one chain kernel serves both: the arm's constants,
one array built once by the driver (`ur_arm`, `wrist_arm`: what each form takes from the DH table
alone; the spherical wrist's with CPython's hypot, as the interpreted solver did), an array
because numba unboxes one faster than tuples of as many floats. Imported only by a driver that
uses a closed form: numba costs about 0.4 s to import.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numba
import numpy as np
from numba import types

from printserver.drivers.base import DEG_TO_RAD, RAD_TO_DEG
from printserver.drivers.dh_robot import quat_rotation

# The quaternion's rotation as dh_robot's interpreted code has it: the same source, compiled.
_rotation_nb = numba.njit("UniTuple(float64, 9)(float64, float64, float64, float64)", cache=True)(quat_rotation)
# a pose's vectors and the seed, of any layout, writable or not (a mutable array passes too)
_VEC = types.Array(types.float64, 1, "A", readonly=True)
_POSE = "UniTuple(float64, 9), UniTuple(float64, 3), UniTuple(float64, 6), float64[::1], UniTuple(float64, 2), boolean"
_ONE = f"Tuple((boolean, UniTuple(float64, 6)))({_POSE}"
Joints = tuple[float, float, float, float, float, float]


def ur_arm(a: Sequence[float], d: Sequence[float], off: Sequence[float]) -> np.ndarray:
    """`ur_inverse`'s constants of a DH table (a, d in mm, the offsets in rad): the offsets, then
    d1, a2, a3, d4, d5, d6."""
    return np.array([*off, d[0], a[1], a[2], d[3], d[4], d[5]])


def wrist_arm(a: Sequence[float], d: Sequence[float], alpha: Sequence[float], off: Sequence[float]) -> np.ndarray:
    """`wrist_inverse`'s constants of a DH table (a, d in mm, alpha and the offsets in rad): the
    offsets, then a1, a2, d1, d6, the signs of alpha1, alpha3 and alpha4, cos and sin alpha6, the
    length from joint 3 to the wrist centre and its angle, and the shoulder's offset d2 + d3
    signed by alpha1."""
    s_al1, s_al3 = math.copysign(1.0, alpha[0]), math.copysign(1.0, alpha[2])
    link = (math.copysign(1.0, alpha[3]), math.cos(alpha[5]), math.sin(alpha[5]), math.hypot(a[2], d[3]))
    return np.array(
        [*off, a[0], a[1], d[0], d[5], s_al1, s_al3, *link, math.atan2(-s_al3 * d[3], a[2]), s_al1 * (d[1] + d[2])]
    )


@numba.njit("UniTuple(float64, 6)(float64[::1])", cache=True)
def _offsets(arm: np.ndarray) -> Joints:
    return arm[0], arm[1], arm[2], arm[3], arm[4], arm[5]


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
    "UniTuple(float64, 3)(Tuple((int64, float64, float64, float64, float64, float64, float64)), int64)", cache=True
)
def _branch(o: tuple[int, float, float, float, float, float, float], i: int) -> tuple[float, float, float]:
    """(theta, joint value, distance to the seed) of branch i (0 the nearest) of an `_ordered`."""
    return (o[1], o[2], o[3]) if i == 0 else (o[4], o[5], o[6])


@numba.njit(
    "Tuple((int64, float64, float64, float64, float64, float64, float64))(float64, float64, float64, float64, float64, float64)",
    cache=True,
)
def _shoulder(
    x: float, y: float, k: float, off: float, seed: float, reach_tol: float
) -> tuple[int, float, float, float, float, float, float]:
    """Joint 1's branches as `_ordered`: the thetas that put the point (x, y) (the wrist's, in the
    base frame) at the distance k from joint 1's plane, none when the point is on the axis."""
    rho = math.sqrt(x * x + y * y)  # not hypot: numba's differs from CPython's in the last bit
    if rho < 1e-12:
        return 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    psi = math.atan2(y, x)
    n, a, b = _branches(k / rho, False, reach_tol)
    return _ordered(n, psi + a, psi + b, off, seed)


@numba.njit(_ONE + ")", cache=True)
def ur_inverse(r, p, seed, arm, tols, prune: bool) -> tuple[bool, Joints]:
    """The UR closed form: whether the pose is reachable, and the joints (deg) of the branch nearest
    the seed (r the rotation row-major, p the flange position, seed the joints in degrees, arm
    `ur_arm`'s, tols the driver's (REACH_TOL, SINGULAR_SIN): arguments, not globals, because
    numba's cache would not see a global change)."""
    reach_tol, singular_sin = tols
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
    px, py, pz = p
    off = _offsets(arm)
    d1, a2, a3, d4, d5, d6 = arm[6], arm[7], arm[8], arm[9], arm[10], arm[11]
    wx, wy, wz = px - d6 * r02, py - d6 * r12, pz - d6 * r22  # origin of frame 5
    best, best_dist, found = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), math.inf, False
    o1 = _shoulder(wx, wy, d4, off[0], seed[0], reach_tol)
    for i1 in range(o1[0]):
        th1, q1, dist1 = _branch(o1, i1)
        if prune and dist1 > best_dist:
            continue
        s1, c1 = math.sin(th1), math.cos(th1)
        n5, a5, b5 = _branches((s1 * px - c1 * py - d4) / d6, True, reach_tol)
        o5 = _ordered(n5, a5, b5, off[4], seed[4])
        for i5 in range(o5[0]):
            th5, q5, dist5 = _branch(o5, i5)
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
                th3, q3, dist3 = _branch(o3, i3)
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


@numba.njit(_ONE + ")", cache=True)
def wrist_inverse(r, p, seed, arm, tols, prune: bool) -> tuple[bool, Joints]:
    """The spherical-wrist closed form, arguments and result as `ur_inverse`'s (arm `wrist_arm`'s)."""
    reach_tol, singular_sin = tols
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
    px, py, pz = p
    off = _offsets(arm)
    a1, a2, d1, d6, s_al1, s_al3 = arm[6], arm[7], arm[8], arm[9], arm[10], arm[11]
    sigma, c_al6, s_al6, link_d, phi, shoulder = arm[12], arm[13], arm[14], arm[15], arm[16], arm[17]
    # flange orientation without joint 6's twist, R Rx(alpha6)^T: columns x, c y - s z, s y + c z
    ux, uy, uz = r00, r10, r20
    vz = c_al6 * r21 - s_al6 * r22
    wx, wy, wz = s_al6 * r01 + c_al6 * r02, s_al6 * r11 + c_al6 * r12, s_al6 * r21 + c_al6 * r22
    cx, cy, cz = px - d6 * wx, py - d6 * wy, pz - d6 * wz  # wrist centre
    best, best_dist, found = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), math.inf, False
    o1 = _shoulder(cx, cy, shoulder, off[0], seed[0], reach_tol)
    for i1 in range(o1[0]):
        th1, q1, dist1 = _branch(o1, i1)
        if prune and dist1 > best_dist:
            continue
        s1, c1 = math.sin(th1), math.cos(th1)
        x, y = c1 * cx + s1 * cy - a1, s_al1 * (cz - d1)  # wrist centre in frame 1
        c_gam = (x * x + y * y - a2 * a2 - link_d * link_d) / (2.0 * a2 * link_d)
        n3, a3b, b3b = _branches(c_gam, True, reach_tol)
        o3 = _ordered(n3, a3b - phi, b3b - phi, off[2], seed[2])
        for i3 in range(o3[0]):
            th3, q3, dist3 = _branch(o3, i3)
            dist3 += dist1
            if prune and dist3 > best_dist:
                continue
            gam = th3 + phi
            th2 = math.atan2(y, x) - math.atan2(link_d * math.sin(gam), a2 + link_d * math.cos(gam))
            q2 = _unwrap(th2, off[1], seed[1])
            dist = dist3 + abs(q2 - seed[1])
            if prune and dist > best_dist:
                continue
            # m = R_0_3^T R Rx(alpha6)^T, R_0_3^T = Rx(-alpha3) Rz(-theta2-theta3) Rx(-alpha1) Rz(-theta1)
            s23, c23 = math.sin(th2 + th3), math.cos(th2 + th3)
            au, bu = c1 * ux + s1 * uy, c1 * uy - s1 * ux
            aw, bw = c1 * wx + s1 * wy, c1 * wy - s1 * wx
            av = c1 * (c_al6 * r01 - s_al6 * r02) + s1 * (c_al6 * r11 - s_al6 * r12)
            m00, m10, m20 = c23 * au + s_al1 * s23 * uz, -s_al3 * s_al1 * bu, s_al3 * (s23 * au - s_al1 * c23 * uz)
            m02, m12, m22 = c23 * aw + s_al1 * s23 * wz, -s_al3 * s_al1 * bw, s_al3 * (s23 * aw - s_al1 * c23 * wz)
            m21 = s_al3 * (s23 * av - s_al1 * c23 * vz)
            n5, a5b, b5b = _branches(m22, True, reach_tol)
            o5 = _ordered(n5, -sigma * a5b, -sigma * b5b, off[4], seed[4])
            for i5 in range(o5[0]):
                th5, q5, dist5 = _branch(o5, i5)
                dist5 += dist
                if prune and dist5 > best_dist:
                    continue
                beta = -sigma * th5
                sb = math.sin(beta)
                if abs(sb) < singular_sin:
                    th4 = seed[3] * DEG_TO_RAD + off[3]
                    cb, s4, c4 = math.cos(beta), math.sin(th4), math.cos(th4)
                    th6 = math.atan2(c4 * m10 - s4 * m00, cb * (c4 * m00 + s4 * m10) - sb * m20)
                else:
                    th4 = math.atan2(m12 / sb, m02 / sb)
                    th6 = math.atan2(m21 / sb, -m20 / sb)
                q4 = _unwrap(th4, off[3], seed[3])
                q6 = _unwrap(th6, off[5], seed[5])
                total = dist5 + abs(q4 - seed[3]) + abs(q6 - seed[5])
                if total < best_dist:
                    best, best_dist, found = (q1, q2, q3, q4, q5, q6), total, True
    return found, best


@numba.njit(_ONE + ", boolean)", cache=True)
def closed_form(r, p, seed, arm, tols, prune: bool, spherical: bool) -> tuple[bool, Joints]:
    """`wrist_inverse` if `spherical`, else `ur_inverse`."""
    if spherical:
        return wrist_inverse(r, p, seed, arm, tols, prune)
    return ur_inverse(r, p, seed, arm, tols, prune)


@numba.njit(
    "float64[:, :](float64[:, ::1], float64[:, ::1], boolean[::1], UniTuple(float64, 6), float64[::1], UniTuple(float64, 2), boolean, boolean)",
    cache=True,
    nogil=True,  # a plan made beside the real-time loop leaves it the interpreter meanwhile
)
def closed_form_many(rot, xyz, ok, seed, arm, tols, prune: bool, spherical: bool):
    """`closed_form` pose by pose (rows of rot (n, 9) and xyz (n, 3); ok: the rows whose inputs are
    finite), each seeded with the last: the joints of the rows before the first unreachable or
    bad one, as an (m, 6) array. The feed plan's scan takes thousands at once."""
    n = rot.shape[0]
    out = np.empty((n, 6))
    for i in range(n):
        if not ok[i]:
            return out[:i]
        r = (rot[i, 0], rot[i, 1], rot[i, 2], rot[i, 3], rot[i, 4], rot[i, 5], rot[i, 6], rot[i, 7], rot[i, 8])
        found, best = closed_form(r, (xyz[i, 0], xyz[i, 1], xyz[i, 2]), seed, arm, tols, prune, spherical)
        if not found:
            return out[:i]
        for j in range(6):
            out[i, j] = best[j]
        seed = best
    return out


@numba.njit(
    types.boolean(
        _VEC,
        _VEC,
        _VEC,
        types.float64[::1],
        types.float64[::1],
        types.UniTuple(types.float64, 2),
        types.boolean,
        types.boolean,
    ),
    cache=True,
)
def pose_inverse(xyz, quat, seed, out, arm, tols, prune: bool, spherical: bool) -> bool:
    """`closed_form` of one pose as `DhRobotDriver.inverse` takes it (position, quaternion, made
    unit here, and seed, in degrees), its joints into `out`; False, `out` untouched, when there is
    none or the arrays are not 3, 4 and 6 finite values: the driver then says why. One call where
    the interpreted checks, conversions and rotation cost the driver's step 4 us."""
    if xyz.shape[0] != 3 or quat.shape[0] != 4 or seed.shape[0] != 6:
        return False
    x, y, z = xyz[0], xyz[1], xyz[2]
    s = (seed[0], seed[1], seed[2], seed[3], seed[4], seed[5])
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return False
    for v in s:
        if not math.isfinite(v):
            return False
    w, qx, qy, qz = quat[0], quat[1], quat[2], quat[3]
    n = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
    if not math.isfinite(n) or n < 1e-12:
        return False
    r = _rotation_nb(w / n, qx / n, qy / n, qz / n)
    found, best = closed_form(r, (x, y, z), s, arm, tols, prune, spherical)
    if found:
        for j in range(6):
            out[j] = best[j]
    return found
