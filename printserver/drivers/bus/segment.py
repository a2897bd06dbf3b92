"""The state of a simulated segment's drives in two flat stores, and its cycle compiled.

Each drive of a `SimMaster` keeps what a bus cycle reads or writes in `DRIVE_F` float64 slots and
`DRIVE_I` int64 slots of the segment's two stores, one drive after the other; `Servo` and
`SimSlave` reach their slots through properties (`slot`). `csp_cycle` is the cycle of a segment
whose drives all follow their targets (AL state OP, Operation enabled, CSP, enable operation
commanded, no fault pending): for each drive its datagram (inputs latched, outputs taken),
`Servo.track` and `SimSlave._follow`, in one compiled loop. In Python these cost about 2.5 us a
drive; the compiled cycle of 6 drives about 0.6 us with its call (tests/bench/bus_cycle.py).

It is bit-identical to the Python path (tests/test_bus_kernel.py). The servo loop uses + - * /,
floor and comparisons on float64, which LLVM without fastmath evaluates as CPython does: no
contraction into fused multiply-adds, no reassociation. np.floor stays a float, as exact as
CPython's int from math.floor; CPython's round of a float and np.rint both round half to even; the
int64 slots hold what the attributes held (counters stay far below 2**63). A drive whose position,
velocity or following error leaves int32 is left to `SimSlave._publish` (the wrap, and the error
CPython raises on a value that is not finite): its `PUBLISH` slot says so.
"""

from __future__ import annotations

from operator import attrgetter

import numpy as np
from numba import njit

from printserver.drivers.bus.process_image import IN_SIZE, OUT_SIZE, get_field, put_field

# float64 slots of a drive: the servo's state, then its constants
X, V, DEMAND, DEMAND_V, LOAD_A, H, KP, KV, VMAX, AMAX, DT = range(11)
DRIVE_F = 11
# int64 slots of a drive (the SimSlave attribute each one holds)
(
    AL_STATE,  # _state: AL state with error flag
    ENABLED,  # 1 while drive_state is Operation enabled
    MODE,  # mode, 0x6060
    PENDING_FAULT,  # _pending_fault
    SW_BASE,  # _sw_base: the state bits of the statusword, remote bit set
    FE_WINDOW,  # following_error_window, 0x6065
    FE_TIMEOUT,  # following_error_timeout, 0x6066
    CONTROLWORD,
    TARGET_POSITION,
    MISSED,  # _missed: watchdog count, -1 with fresh outputs
    PREV_CW,  # _prev_cw
    LAST_TRANSITION,  # last_transition, -1 for None
    FE_CYCLES,  # _fe_cycles
    STATUSWORD,
    POSITION_ACTUAL,
    VELOCITY_ACTUAL,
    FE_ACTUAL,  # following_error_actual, 0x60F4
    SUBSTEPS,  # the servo's substeps
    PUBLISH,  # 1: the last csp_cycle left this drive's inputs to SimSlave._publish
) = range(19)
DRIVE_I = 19

_OP = 8
_CSP = 8
_SW_FOLLOWS_COMMAND = 1 << 12
_SW_FOLLOWING_ERROR = 1 << 13
_SW_INTERNAL_LIMIT = 1 << 11
_HALF32 = 2.0**31


# with its signature it is loaded (or compiled) at import, never at a first call in the loop
@njit("int64(uint8[::1], int64, float64[::1], int64[::1])", cache=True)
def csp_cycle(io: np.ndarray, out_size: int, fs: np.ndarray, ist: np.ndarray) -> int:
    """One cycle of a segment mapped for the one-struct frame, over its IO map `io` (uint8) and
    the drives' stores: the number of drives left to `_publish`, or -1 (and nothing done) when
    some drive is not following its target."""
    n = ist.shape[0] // DRIVE_I
    for i in range(n):
        b = i * DRIVE_I
        cw = get_field(io, OUT_SIZE * i, 2, False)
        if (
            ist[b + AL_STATE] != _OP
            or ist[b + ENABLED] == 0
            or cw & 0x8F != 0x0F
            or ist[b + PENDING_FAULT] != 0
            or ist[b + MODE] != _CSP
        ):
            return -1
    left = 0
    for i in range(n):
        b = i * DRIVE_I
        f = i * DRIVE_F
        o = OUT_SIZE * i
        p = out_size + IN_SIZE * i
        # the datagram: the inputs latched at the last sync, then the fresh outputs
        put_field(io, p, ist[b + STATUSWORD], 2)
        put_field(io, p + 2, ist[b + POSITION_ACTUAL], 4)
        put_field(io, p + 6, ist[b + VELOCITY_ACTUAL], 4)
        put_field(io, p + 10, ist[b + FE_ACTUAL], 4)
        cw = get_field(io, o, 2, False)
        target = get_field(io, o + 2, 4, True)
        ist[b + CONTROLWORD] = cw
        ist[b + TARGET_POSITION] = target
        ist[b + MISSED] = 0
        ist[b + PREV_CW] = cw
        ist[b + LAST_TRANSITION] = -1
        # Servo.track
        h, kp, kv, vmax, amax = fs[f + H], fs[f + KP], fs[f + KV], fs[f + VMAX], fs[f + AMAX]
        vmin, amin = -vmax, -amax
        load, x, v, d = fs[f + LOAD_A], fs[f + X], fs[f + V], fs[f + DEMAND]
        t = float(target)
        vff = (t - d) / fs[f + DT]
        saturated = False
        for _ in range(ist[b + SUBSTEPS]):
            d += vff * h
            vc = vff + kp * (d - np.floor(x))
            if vc > vmax:
                vc = vmax
                saturated = True
            elif vc < vmin:
                vc = vmin
                saturated = True
            a = kv * (vc - v)
            if a > amax:
                a = amax
                saturated = True
            elif a < amin:
                a = amin
                saturated = True
            v += (a + load) * h
            x += v * h
        fs[f + X] = x
        fs[f + V] = v
        fs[f + DEMAND] = t
        fs[f + DEMAND_V] = vff
        # SimSlave._follow
        enc = np.floor(x)
        fe = t - enc
        sw = ist[b + SW_BASE] | _SW_FOLLOWS_COMMAND
        window = ist[b + FE_WINDOW]
        if fe > window or -fe > window:
            sw |= _SW_FOLLOWING_ERROR
            ist[b + FE_CYCLES] += 1
            if ist[b + FE_CYCLES] > ist[b + FE_TIMEOUT]:
                ist[b + PENDING_FAULT] = 0x8611
        else:
            ist[b + FE_CYCLES] = 0
        ist[b + STATUSWORD] = sw | _SW_INTERNAL_LIMIT if saturated else sw
        vr = np.rint(v)
        fer = np.rint(fe)
        if -_HALF32 <= enc < _HALF32 and -_HALF32 <= vr < _HALF32 and -_HALF32 <= fer < _HALF32:
            ist[b + POSITION_ACTUAL] = np.int64(enc)
            ist[b + VELOCITY_ACTUAL] = np.int64(vr)
            ist[b + FE_ACTUAL] = np.int64(fer)
            ist[b + PUBLISH] = 0
        else:
            ist[b + PUBLISH] = 1
            left += 1
    return left


def slot(store: str, index: int) -> property:
    """An attribute held in slot `index` of the object's store named `store` (a memoryview)."""
    get = attrgetter(store)
    return property(lambda obj: get(obj)[index], lambda obj, value: get(obj).__setitem__(index, value))
