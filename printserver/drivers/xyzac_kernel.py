"""The xyzac driver's inverse of one pose with a tool axis, compiled with numba.

It runs every trajectory step of the machine: as interpreted floats, with its checks and the array
made of them, it cost about 5 us a pose; compiled, about 1.5 with the call. It is the driver's own
arithmetic: its formulas (`joints_xyz`, `branch`, base's `nearest_turn_deg`) are compiled here from
their source, and what it computes around them are the same IEEE operations in the same order
(numba compiles without fast-math, the math functions are the C library's, and degrees and
radians are products with CPython's constants). One decision is left to the interpreted code:
whether the axis is along C's (`math.hypot` of its x and y below SINGULAR_SIN_A), as numba's hypot
is not CPython's; the square root of the sum of the squares taken here is within a few parts in
1e16 of it, so only a pose that close to the threshold goes back to the driver to decide.
Imported by the driver alone: numba costs about 0.4 s to import.
"""

from __future__ import annotations

import math

import numba
from numba import types
from numba.extending import register_jitable

from printserver.drivers.base import DEG_TO_RAD, RAD_TO_DEG, nearest_turn_deg
from printserver.drivers.xyzac import SINGULAR_SIN_A, branch, joints_xyz

# sqrt(i*i + j*j) and CPython's hypot(i, j) differ by less than this, relatively
_HYPOT_REL = 1e-15

_F = types.float64
# `branch` calls nearest_turn_deg by its name: compiled, that is its own source compiled
register_jitable(nearest_turn_deg)
_branch = numba.njit(types.Tuple((types.boolean, _F, _F))(_F, _F, types.boolean, _F, _F, _F, _F), cache=True)(branch)
_joints_xyz = numba.njit(types.UniTuple(_F, 3)(_F, _F, _F, _F, _F, _F, _F, types.UniTuple(_F, 5)), cache=True)(
    joints_xyz
)
# a pose's vectors and the seed, of any layout, writable or not (a mutable array passes too)
_VEC = types.Array(_F, 1, "A", readonly=True)


@numba.njit(types.boolean(_VEC, _VEC, _VEC, _F[::1], _F, _F, types.UniTuple(_F, 5)), cache=True)
def pose_inverse(xyz, axis, seed, out, a_lower: float, a_upper: float, offsets) -> bool:
    """`XyzacDriver.inverse` of a pose with a tool axis, the joints into `out`; False, `out`
    untouched, when the arrays are not 3, 3 and 5 values with a finite position, a finite
    non-zero axis and finite rotary seeds, when no branch is within joint a's limits, or near the
    axis's singularity: the driver then decides, or says why."""
    if xyz.shape[0] != 3 or axis.shape[0] != 3 or seed.shape[0] != 5:
        return False
    x, y, z = xyz[0], xyz[1], xyz[2]
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return False
    # numba's round of a NaN or an infinity is no error, as CPython's is (nearest_turn_deg)
    if not (math.isfinite(seed[3]) and math.isfinite(seed[4])):
        return False
    i, j, k = axis[0], axis[1], axis[2]
    n = math.sqrt(i * i + j * j + k * k)
    if not math.isfinite(n) or n < 1e-12:
        return False
    i, j, k = i / n, j / n, k / n
    rho = math.sqrt(i * i + j * j)
    if abs(rho - SINGULAR_SIN_A) <= _HYPOT_REL * SINGULAR_SIN_A:
        return False
    singular = rho < SINGULAR_SIN_A
    a_pos = math.acos(max(-1.0, min(1.0, k))) * RAD_TO_DEG
    c_raw = 0.0 if singular else math.atan2(i, j) * RAD_TO_DEG
    found, a_deg, c_deg = _branch(a_pos, c_raw, singular, seed[3], seed[4], a_lower, a_upper)
    if not found:
        return False
    a, c = a_deg * DEG_TO_RAD, c_deg * DEG_TO_RAD
    jx, jy, jz = _joints_xyz(x, y, z, math.sin(a), math.cos(a), math.sin(c), math.cos(c), offsets)
    out[0], out[1], out[2], out[3], out[4] = jx, jy, jz, a_deg, c_deg
    return True
