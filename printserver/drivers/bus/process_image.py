"""The process image of a CSP segment, compiled: its fields, and the drive bus's side of it.

When the master hands over its IO map (`SimMaster.process_image`: every drive mapped 0x6040,
0x607A out and 0x6041, 0x6064, 0x606C, 0x60F4 in, in slave order), `DriveBus.cycle` writes its
targets and reads its feedback here, one call each way, instead of a Python loop per drive
(4.8 against 8.8 us a 6-drive cycle); `segment.csp_cycle` reads and writes the same fields.
Bit-identical to the Python of `DriveBus.cycle` (tests/test_bus_kernel.py): CPython's round of a
float and np.rint both round half to even, and an int32 times a float64 is the same product either
way. Targets these calls do not take (not finite, or at or past +-(2**31 - 1) counts) are left to
that Python, which decides exactly and names the joint.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types

OUT_SIZE = 6  # "<Hi" a drive
IN_SIZE = 14  # "<Hiii" a drive
_INT32_MAX = float((1 << 31) - 1)


@njit("int64(uint8[::1], int64, int64, boolean)", cache=True)
def get_field(image: np.ndarray, o: int, size: int, signed: bool) -> int:
    """The little-endian integer of `size` bytes at offset `o`."""
    u = np.int64(0)
    for k in range(size):
        u |= np.int64(image[o + k]) << (8 * k)
    half = np.int64(1) << (8 * size - 1)
    return u - 2 * half if signed and u >= half else u


@njit("void(uint8[::1], int64, int64, int64)", cache=True)
def put_field(image: np.ndarray, o: int, value: int, size: int) -> None:
    """`value` as a little-endian integer of `size` bytes at offset `o` (two's complement)."""
    for k in range(size):
        image[o + k] = (value >> (8 * k)) & 0xFF


# q of any layout, writable or not (a mutable array passes where a read-only one is typed)
_Q = types.Array(types.float64, 1, "A", readonly=True)


@njit(types.int64(_Q, types.float64, types.int64, types.uint8[::1], types.int64[::1]), cache=True)
def put_targets(q: np.ndarray, cpu: float, cw: int, out: np.ndarray, counts: np.ndarray) -> int:
    """Controlword `cw` and target round(q * cpu) of every drive into the output image `out`, the
    targets also into `counts`: 0, or 1 (and nothing written) for targets left to Python."""
    n = counts.shape[0]
    if q.shape[0] != n:
        return 1
    for i in range(n):
        c = np.rint(q[i] * cpu)
        if not -_INT32_MAX < c < _INT32_MAX:  # NaN too
            return 1
    for i in range(n):
        c = np.int64(np.rint(q[i] * cpu))
        counts[i] = c
        put_field(out, OUT_SIZE * i, cw, 2)
        put_field(out, OUT_SIZE * i + 2, c, 4)
    return 0


@njit("UniTuple(int64, 2)(uint8[::1], float64, float64, int64[::1], float64[:, ::1])", cache=True)
def read_inputs(image: np.ndarray, inv: float, standstill: float, peak: np.ndarray, out: np.ndarray):
    """From the input image: positions, velocities and following errors times `inv` into the three
    rows of `out` (n each), the peaks of |following error| in `peak`; returns the
    first drive whose statusword says Fault or Fault reaction active (-1: none), and 1 when every
    drive's velocity is inside +-standstill."""
    n = peak.shape[0]
    faulted = -1
    at_rest = 1
    for i in range(n):
        o = IN_SIZE * i
        sw = get_field(image, o, 2, False)
        pos = get_field(image, o + 2, 4, True)
        vel = get_field(image, o + 6, 4, True)
        fe = get_field(image, o + 10, 4, True)
        if faulted < 0 and sw & 0x08 and (sw & 0x0F == 0x08 or sw & 0x4F == 0x0F):
            faulted = i
        e = -fe if fe < 0 else fe
        if e > peak[i]:
            peak[i] = e
        if not -standstill < vel < standstill:
            at_rest = 0
        out[0, i] = pos * inv
        out[1, i] = vel * inv
        out[2, i] = fe * inv
    return faulted, at_rest
