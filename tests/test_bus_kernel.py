"""The compiled bus cycle is bit-identical to the Python one.

Two drive buses, side by side, get the same random targets and the same faults. One runs as the
worker runs it: numpy targets into the process image and the feedback out of it in one compiled
call each (`process_image`), the simulated master's compiled cycle whenever every drive follows its
target (`segment.csp_cycle`). The other has a master that keeps its IO map to itself, so that the
bus packs and unpacks each slave's images in Python as with pysoem, and that always takes its
general path, the frame slave by slave (`_send_frame`, `_datagram`, `_tick`). Every feedback,
the bus's own state and every drive's whole state, servo included, must be the same bits."""

import math
import random
import struct
import subprocess
import sys
from enum import Enum

import numpy as np
import pytest

from printserver.drivers.bus.cia402 import State
from printserver.drivers.bus.drive_bus import BusConfig, BusError, BusState, DriveBus, drive_params
from printserver.drivers.bus.ethercat import OP_STATE, SimMaster
from printserver.drivers.bus.faults import FaultKind

STEP_T = 0.001
PLAIN = (int, float, str, Enum, tuple, dict, type(None))


class SlaveBySlave(SimMaster):
    """A simulated master that exchanges every frame slave by slave, as for any mapping or a link
    fault, and hands over no process image, as pysoem."""

    def send_processdata(self) -> None:
        self._send_frame()

    def process_image(self) -> None:
        return None


def bits(value):
    """`value` with every float replaced by its IEEE bits: equal only when bit-identical."""
    if isinstance(value, float):
        return struct.pack("<d", value)
    if isinstance(value, (tuple, list)):
        return tuple(bits(v) for v in value)
    if isinstance(value, dict):
        return {k: bits(v) for k, v in value.items()}
    return value


def feedback_bits(fb):
    return bits((fb.q_actual, fb.v_actual, fb.following_error, fb.fault, fb.cycle, fb.state, fb.at_rest))


def drives_bits(bus):
    m = bus._master
    return bits(
        [({k: v for k, v in vars(s).items() if isinstance(v, PLAIN)}, tuple(s._si), s.servo.key()) for s in m.slaves]
    ) + (bytes(m._iomap), m.cycle, m._last_wkc, bits(bus.peak_following_error))


def all_following(bus):
    """Every drive in OP and Operation enabled: the cycle the compiled path takes."""
    return all(s.state == OP_STATE and s.drive_state is State.OPERATION_ENABLED for s in bus._master.slaves)


CASES = [
    # seed, drives, [bus] table, start position (joint units)
    (0, 6, {}, 0.0),
    (1, 6, {"servo_substeps": 1, "following_error_window": 0.05, "following_error_timeout_cycles": 3}, 10.0),
    (2, 3, {"servo_substeps": 3, "quick_stop_option": 5, "velocity_limit": 300.0}, -50.0),
    (3, 6, {"quick_stop_option": 1, "accel_limit": 15000.0, "following_error_window": 0.3}, 0.0),
    (4, 2, {"quick_stop_option": 0, "watchdog_cycles": 3}, 0.0),
    # at the edge of the encoder's 32 bits: overshoot wraps the reported position (`_publish`)
    (5, 2, {"following_error_window": 40.0, "following_error_timeout_cycles": 10000}, 214740.0),
]


@pytest.mark.parametrize(("seed", "n", "table", "start"), CASES)
def test_the_compiled_cycle_is_the_slave_by_slave_cycle(seed, n, table, start):
    rng = random.Random(seed)
    config = BusConfig.from_mapping(table)
    names = [f"j{i + 1}" for i in range(n)]
    fast = DriveBus(names, STEP_T, config)
    ref = DriveBus(names, STEP_T, config, master=SlaveBySlave(names, [drive_params(config)] * n, STEP_T))
    q0 = [start + rng.uniform(-1.0, 1.0) for _ in range(n)]
    for bus in (fast, ref):
        bus.bring_up(q0)
    assert fast._image is not None and fast._master._io is not None and ref._image is None
    q, v = list(q0), [0.0] * n
    edge = 214748.3647 - 1e-4  # the largest target the encoder counts
    seen = {"compiled": 0, "saturated": 0, "wrapped": 0, "quick stop": 0, "reset": 0}
    kinds = set()
    for k in range(10000):
        # targets: a random walk in speed, now and then a jump the servo cannot follow
        for i in range(n):
            v[i] = max(-200.0, min(200.0, v[i] + rng.gauss(0.0, 5.0)))
            q[i] += v[i] * STEP_T
            jump = rng.random()
            if jump < 0.003:  # the servo saturates; past the window for longer than 0x6066, a fault
                q[i] += rng.choice((-1.0, 1.0)) * (rng.uniform(0.5, 3.0) if jump < 0.0027 else rng.uniform(5.0, 30.0))
            q[i] = max(-edge, min(edge, q[i]))
        event, j, load = rng.random(), rng.randrange(n), rng.choice((2e8, -2e8))
        for bus in (fast, ref):
            m = bus._master
            if bus.state is not BusState.OPERATIONAL:
                if event < 0.02:  # the faults end a while after the stop
                    for i in range(n):
                        m.corrupt_link(i, False)
                        m.push_axis(i, 0.0)
                        m.rejoin_op(i)
            elif event < 0.001:
                bus.quick_stop()
            elif event < 0.0015:
                m.raise_drive_fault(j, 0x2310)
            elif event < 0.002:
                m.push_axis(j, load)
            elif event < 0.003:
                m.push_axis(j, 0.0)
            elif event < 0.0035:
                m.drop_out_of_op(j)
            elif event < 0.0045:
                m.rejoin_op(j)
            elif event < 0.005:
                m.corrupt_link(j, True)
            elif event < 0.007:
                m.corrupt_link(j, False)
        compiled = all_following(fast) and not fast._master._corrupt and fast.state is BusState.OPERATIONAL
        seen["compiled"] += compiled
        target = np.array(q)
        fb, fb_ref = fast.cycle(target), ref.cycle(target)
        assert feedback_bits(fb) == feedback_bits(fb_ref), k
        assert bits(fast._key()[:-1]) == bits(ref._key()[:-1]), k
        assert drives_bits(fast) == drives_bits(ref), k
        seen["saturated"] += any(s.statusword & 0x0800 for s in fast._master.slaves)
        seen["wrapped"] += any(x < -(2**31) or x >= 2**31 for x in (math.floor(s.servo.x) for s in fast._master.slaves))
        seen["quick stop"] += fb.state is BusState.QUICK_STOP
        if fb.fault is not None:
            kinds.add(fb.fault.kind)
        if fb.state is not BusState.OPERATIONAL and fb.at_rest and rng.random() < 0.5:
            errors = []
            for bus in (fast, ref):
                try:
                    bus.reset()
                except BusError as e:
                    errors.append(str(e))
            assert len(errors) in (0, 2) and len(set(errors)) <= 1, errors
            assert drives_bits(fast) == drives_bits(ref), k
            seen["reset"] += not errors
            if not errors:
                q = list(fb.q_actual)
                v = [0.0] * n
    # the walk took the compiled cycle most of the time, and left it for every kind of stop
    assert seen["compiled"] > 500, seen
    assert seen["saturated"] > 0 and seen["reset"] > 0, seen
    assert seen["quick stop"] > 0 or kinds, seen
    if seed == 1:
        assert FaultKind.FOLLOWING_ERROR in kinds, kinds
    if seed == 5:
        assert seen["wrapped"] > 0, seen


def test_a_fresh_process_loads_the_compiled_cycle_from_the_cache():
    """The first bus of a process compiles nothing when the cache holds the cycle (numba's own cache)."""
    code = (
        "from printserver.drivers.bus.drive_bus import BusConfig, DriveBus\n"
        "from printserver.drivers.bus.segment import csp_cycle\n"
        "bus = DriveBus(['a', 'b'], 0.001, BusConfig())\n"
        "bus.bring_up([0.0, 0.0])\n"
        "bus.cycle([0.1, 0.2])\n"
        "s = csp_cycle.stats\n"
        "print(sum(s.cache_hits.values()), sum(s.cache_misses.values()))\n"
    )
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True) for _ in (0, 1)]
    hits, misses = map(int, runs[1].stdout.split())
    assert (hits, misses) == (1, 0), [r.stdout for r in runs]


@pytest.mark.parametrize(
    "x",
    [math.nan, math.inf, -math.inf, 3e5, -3e5, 214748.3647, -214748.3647, 214748.36475, 214748.36465, -214748.36485],
)
def test_targets_the_compiled_call_leaves_to_python_end_the_same(x):
    """At or past the encoder's 32 bits, or not finite: the same BusError, or the same cycle."""
    names = ["j1", "j2"]
    config = BusConfig()
    fast = DriveBus(names, STEP_T, config)
    ref = DriveBus(names, STEP_T, config, master=SlaveBySlave(names, [drive_params(config)] * 2, STEP_T))
    ends = []
    for bus in (fast, ref):
        bus.bring_up([214748.0, -214748.0])
        try:
            ends.append(feedback_bits(bus.cycle(np.array([x, 214748.0]))))
        except BusError as e:
            ends.append(str(e))
    assert ends[0] == ends[1]
    assert drives_bits(fast) == drives_bits(ref)
    with pytest.raises(BusError, match="3 targets for 2 joints"):
        fast.cycle(np.zeros(3))
