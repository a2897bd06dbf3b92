"""The DriveBus facade: bring-up, tracking, quick stop, faults, injection, determinism, reset."""

import math
import time
from enum import Enum

import pytest

from printserver.config import ConfigError, demo_printer
from printserver.drivers.bus.cia402 import State
from printserver.drivers.bus.drive_bus import BusConfig, BusError, BusState, DriveBus
from printserver.drivers.bus.ethercat import OP_STATE
from printserver.drivers.bus.faults import FaultInjector, FaultKind, FaultSpecError, parse_fault_spec

NAMES = ("j1", "j2", "j3")
HOME = (0.0, 90.0, -20.0)


def smooth(k, step_t=0.001):
    """A rest-to-rest cosine move per joint: at most 188 deg/s and 1184 deg/s^2 (under the two-link limits)."""
    t = min(k * step_t, 1.0)
    s = (1 - math.cos(2 * math.pi * t)) / 2 if t < 0.5 else 1.0
    return tuple(h + (60.0 - 20.0 * i) * s * (1 if i % 2 == 0 else -1) for i, h in enumerate(HOME))


def ramp(k, speed=100.0, step_t=0.001):
    return tuple(h + speed * k * step_t for h in HOME)


def up(config=BusConfig(), injector=None, names=NAMES, home=HOME):
    bus = DriveBus(names, 0.001, config, injector)
    bus.bring_up(home)
    return bus


def run(bus, n, traj=smooth, start=0):
    return [bus.cycle(traj(start + k)) for k in range(n)]


def test_bring_up_reaches_op_and_operation_enabled_with_demand_at_actual():
    bus = up()
    assert bus.state is BusState.OPERATIONAL
    slaves = bus._master.slaves
    assert all(s.state == OP_STATE for s in slaves)
    assert all(s.drive_state is State.OPERATION_ENABLED for s in slaves)
    assert [s.target_position for s in slaves] == [s.position_actual for s in slaves]
    fb = bus.cycle(HOME)
    assert fb.cycle == 0 and fb.fault is None
    assert fb.q_actual == pytest.approx(HOME, abs=1e-4)
    assert max(abs(f) for f in fb.following_error) < 1e-3
    with pytest.raises(BusError, match="already up"):
        bus.bring_up(HOME)


def test_smooth_trajectory_tracks_well_inside_the_window():
    bus = up()
    fbs = run(bus, 1200)
    assert all(fb.fault is None for fb in fbs)
    window = bus.config.following_error_window
    assert max(bus.peak_following_error) < 0.1 * window
    assert min(bus.peak_following_error) > 0.0
    # the drive-reported position follows the command within the reported following error
    for k in (100, 300, 600):
        assert fbs[k].q_actual == pytest.approx(smooth(k), abs=0.1 * window)
    assert fbs[-1].at_rest
    assert fbs[-1].q_actual == pytest.approx(smooth(1199), abs=1e-3)


@pytest.mark.parametrize(
    "option,end_state",
    [
        (0, State.SWITCH_ON_DISABLED),
        (1, State.SWITCH_ON_DISABLED),
        (2, State.SWITCH_ON_DISABLED),
        (3, State.SWITCH_ON_DISABLED),
        (5, State.QUICK_STOP_ACTIVE),
        (6, State.QUICK_STOP_ACTIVE),
    ],
)
def test_quick_stop_brings_every_axis_to_rest_per_option_code(option, end_state):
    cfg = BusConfig(quick_stop_option=option, quick_stop_decel=2000.0, profile_decel=1000.0)
    bus = up(cfg)
    fbs = run(bus, 300, ramp)
    v0 = fbs[-1].v_actual
    assert v0 == pytest.approx((100.0,) * 3, rel=0.01)
    q0 = fbs[-1].q_actual
    bus.quick_stop()
    n = 0
    while True:
        fb = bus.cycle(ramp(300 + n))  # ignored: the drives brake by themselves
        n += 1
        if fb.at_rest or n > 5000:
            break
    assert fb.at_rest and fb.state is BusState.QUICK_STOP and fb.fault is None
    assert all(s.drive_state is end_state for s in bus._master.slaves)
    travelled = [a - b for a, b in zip(fb.q_actual, q0)]
    if option in (1, 2, 5, 6):
        decel = 1000.0 if option in (1, 5) else 2000.0
        assert travelled == pytest.approx([100.0**2 / (2 * decel)] * 3, rel=0.1)
        assert 100.0 / decel < n * 0.001 < 100.0 / decel + 0.1  # the ramp, then settling to standstill
    elif option == 3:  # at the torque limit: the shortest stop
        assert all(0 < d < 100.0**2 / (2 * 2000.0) for d in travelled)
    else:  # coasting: viscous decay, v0 * tau
        assert travelled == pytest.approx([100.0 * 0.2] * 3, rel=0.1)
    bus.reset()
    assert bus.state is BusState.OPERATIONAL
    here = fb.q_actual
    fb2 = bus.cycle(here)
    assert fb2.fault is None and max(abs(f) for f in fb2.following_error) < 1e-3


def test_following_error_fault_after_the_timeout():
    cfg = BusConfig(following_error_window=0.5, following_error_timeout_cycles=7)
    bus = up(cfg)
    run(bus, 5, lambda k: HOME)
    s = bus._master.slaves[1]
    over, last_over, fb = 0, None, None
    for k in range(200):
        # j2 is commanded at 3000 deg/s, beyond its 2000 deg/s velocity limit: the error grows
        q = (HOME[0], HOME[1] + 3.0 * k, HOME[2])
        fb = bus.cycle(q)
        if s.statusword & (1 << 13):  # the drive's own statusword after its cycle
            over, last_over = over + 1, fb.cycle
        if fb.fault:
            break
    f = fb.fault
    assert f.kind is FaultKind.FOLLOWING_ERROR and f.code == 0x8611 and f.joint == 1 and f.joint_name == "j2"
    assert f.message == "drive fault 0x8611 (following error) on j2"
    assert over == 7 + 1  # beyond the window for longer than the timeout, then it trips
    assert f.cycle == last_over + 2  # fault reaction next cycle, reported with the frame after
    assert fb.state is BusState.FAULT


def test_watchdog_fault_when_process_data_stop():
    # a master that tolerates 50 bad cycles: the drives behind the bad link fault first, on their own
    cfg = BusConfig(wkc_error_limit=50, watchdog_cycles=10)
    bus = up(cfg, FaultInjector(["frame-loss:j2@0.1x30"]))
    fbs = run(bus, 200)
    first = next(fb for fb in fbs if fb.fault)
    f = first.fault
    assert f.kind is FaultKind.WATCHDOG and f.code == 0x8130 and f.joint_name == "j2"
    assert f.message == "drive fault 0x8130 (process data watchdog) on j2"
    assert first.cycle == 130  # the first frame back after the 30 lost ones
    states = [s.drive_state for s in bus._master.slaves]
    assert states[0] is not State.FAULT and states[1] is State.FAULT and states[2] is State.FAULT
    bus.reset()
    assert bus.state is BusState.OPERATIONAL
    assert bus.cycle(fbs[-1].q_actual).fault is None


EXPECTED = {
    # kind: (cycle seen relative to the start, message start)
    "frame-loss": (2, "lost frames: 3 cycles in a row (CRC errors on the link into j2)"),
    "wkc": (2, "working counter mismatch: 3 cycles in a row (j2 in SAFE-OP+ERROR"),
    "drive-fault": (1, "drive fault 0x"),
}


@pytest.mark.parametrize("kind", ["frame-loss", "wkc", "drive-fault", "following-error"])
def test_every_injected_fault_kind_stops_with_a_fault_naming_kind_and_joint(kind):
    bus = up(injector=FaultInjector([f"{kind}:j2@0.25"], seed=7))
    fbs = run(bus, 600)
    first = next(fb for fb in fbs if fb.fault)
    f = first.fault
    assert f.kind.value == kind and f.joint == 1 and f.joint_name == "j2"
    assert all(fb.fault is None for fb in fbs[:250])
    if kind in EXPECTED:
        lag, msg = EXPECTED[kind]
        assert first.cycle == 250 + lag
        assert f.message.startswith(msg)
    else:
        assert f.code == 0x8611 and 250 < first.cycle <= 250 + 10 + 20
    assert "j2" in f.message
    # the fault stays reported, targets are ignored, and the reachable drives come to rest
    assert all(fb.fault == f and fb.state is BusState.FAULT for fb in fbs[first.cycle :])
    if kind != "frame-loss":
        assert fbs[-1].at_rest


def test_transient_faults_below_the_limit_do_not_stop_the_motion():
    bus = up(injector=FaultInjector(["frame-loss:j1@0.2x2", "wkc:j3@0.4x2"]))
    fbs = run(bus, 700)
    assert all(fb.fault is None for fb in fbs)
    assert max(bus.peak_following_error) < bus.config.following_error_window


def test_unnamed_joint_is_drawn_from_the_seed_and_runs_are_deterministic():
    def trace(seed):
        bus = up(injector=FaultInjector(["drive-fault@0.1", "following-error@0.3"], seed=seed))
        return [(fb.q_actual, fb.v_actual, fb.following_error, fb.fault, fb.state) for fb in run(bus, 500)]

    a, b = trace(3), trace(3)
    assert a == b
    joints = {trace(s)[-1][3].joint for s in range(6)}
    assert len(joints) > 1  # different seeds pick different joints


def test_host_stall_changes_nothing():
    a = up()
    b = up()
    fa = run(a, 300)
    fb = []
    for k in range(300):
        if k == 150:
            time.sleep(0.05)
        fb.append(b.cycle(smooth(k)))
    assert [x.q_actual for x in fa] == [x.q_actual for x in fb]
    assert all(x.fault is None for x in fb)


@pytest.mark.parametrize(
    "spec,words",
    [
        ("bogus@1", ["unknown kind 'bogus'", "frame-loss"]),
        ("wkc:j2", ["KIND[:JOINT]@SECONDS"]),
        ("wkc@abc", ["'abc' is not a number"]),
        ("wkc@-1", [">= 0"]),
        ("wkc@nan", ["finite"]),
        ("wkc@1x0", ["whole number of cycles"]),
        ("watchdog@1", ["unknown kind"]),
    ],
)
def test_fault_spec_parse_errors_are_clear(spec, words):
    with pytest.raises(FaultSpecError) as e:
        parse_fault_spec(spec)
    for w in words:
        assert w in str(e.value)
    assert repr(spec) in str(e.value)


def test_fault_spec_parsing_and_unknown_joint():
    s = parse_fault_spec("following-error:j3@1.5x20")
    assert (s.kind, s.joint, s.at_t, s.cycles) == (FaultKind.FOLLOWING_ERROR, "j3", 1.5, 20)
    with pytest.raises(FaultSpecError, match="no joint 'j9'; the joints are j1, j2, j3"):
        DriveBus(NAMES, 0.001, BusConfig(), FaultInjector(["wkc:j9@1"]))


def test_bus_config_from_the_printer_table():
    assert BusConfig.from_mapping({}) == BusConfig()
    cfg = BusConfig.from_mapping({"counts_per_unit": 4096.0, "wkc_error_limit": 5})
    assert cfg.counts_per_unit == 4096.0 and cfg.wkc_error_limit == 5
    with pytest.raises(ConfigError, match="unknown key.*watchdog_ms"):
        BusConfig.from_mapping({"watchdog_ms": 10})
    with pytest.raises(ConfigError, match="bus.following_error_window"):
        BusConfig.from_mapping({"following_error_window": -1.0})
    with pytest.raises(ConfigError, match="bus.quick_stop_option"):
        BusConfig.from_mapping({"quick_stop_option": 9})
    with pytest.raises(ConfigError, match="bus.watchdog_cycles"):
        BusConfig.from_mapping({"watchdog_cycles": 2.5})
    printer = demo_printer("two-link")
    bus = DriveBus([j.name for j in printer.joints], printer.step_t, BusConfig.from_mapping(printer.bus))
    bus.bring_up(printer.printer.home)
    assert bus.cycle(printer.printer.home).fault is None


def test_bad_input_gives_clear_errors():
    bus = DriveBus(NAMES, 0.001, BusConfig())
    with pytest.raises(BusError, match="not brought up"):
        bus.cycle(HOME)
    with pytest.raises(BusError, match="2 positions for 3 joints"):
        bus.bring_up(HOME[:2])
    with pytest.raises(BusError, match="position None of j2"):
        bus.bring_up((0.0, None, 0.0))
    bus.bring_up(HOME)
    with pytest.raises(BusError, match="target nan for j2"):
        bus.cycle((0.0, float("nan"), 0.0))
    with pytest.raises(BusError, match="j3"):
        bus.cycle((0.0, 0.0, 1e9))
    with pytest.raises(BusError, match="target 'x' for j1"):
        bus.cycle(("x", 0.0, 0.0))
    with pytest.raises(BusError, match="2 targets for 3 joints"):
        bus.cycle((0.0, 0.0))
    with pytest.raises(BusError):
        DriveBus(NAMES, 0.0, BusConfig())
    assert bus.cycle(HOME).fault is None


def test_reset_after_link_faults():
    # a slave that dropped out of OP is acknowledged and re-enabled at its actual position
    bus = up(injector=FaultInjector(["wkc:j3@0.1"]))
    fbs = run(bus, 400)
    assert fbs[-1].fault.kind is FaultKind.WKC and fbs[-1].at_rest
    bus.reset()
    assert bus.state is BusState.OPERATIONAL and bus.fault is None
    fb = bus.cycle(fbs[-1].q_actual)
    assert fb.fault is None and max(abs(f) for f in fb.following_error) < 1e-3
    # a link that still corrupts every frame cannot be reset, and the error says why
    bus = up(injector=FaultInjector(["frame-loss:j1@0.1"]))
    run(bus, 200)
    with pytest.raises(BusError, match="working counter -1"):
        bus.reset()


def _held(scenario):
    """A bus that has just made the smooth move (its drives still settling), then `scenario`."""
    bus = up()
    run(bus, 520)
    m = bus._master
    if scenario == "quick stop":
        bus.quick_stop()
    elif scenario == "out of OP":  # j2's drive gets no fresh outputs: its watchdog counts cycles
        m.drop_out_of_op(1)
    elif scenario == "drive fault":
        m.raise_drive_fault(2, 0x2310)
    return bus


def _everything(bus):
    """The values of the bus, its master and every drive (servo included), cycle counts too."""
    m = bus._master
    plain = (int, float, str, Enum, tuple, dict, type(None))
    drives = [
        ({k: v for k, v in vars(s).items() if isinstance(v, plain)}, tuple(s._si), s.servo.key()) for s in m.slaves
    ]
    return drives, bytes(m._iomap), m.cycle, m._last_wkc, bus._key()[:-1], bus._cycle


@pytest.mark.parametrize("scenario", ["settling", "quick stop", "out of OP", "drive fault"])
def test_a_batch_of_cycles_is_the_same_as_as_many_single_cycles(scenario):
    q = smooth(519)
    single, batched = _held(scenario), _held(scenario)
    k = 6000  # in every scenario the drives come to exact rest within it, and batches then skip
    fbs = [single.cycle(q) for _ in range(k)]
    done, ends = 0, set()
    while done < k:
        n, fb = batched.cycles(q, min(50, k - done))
        done += n
        # every feedback a batch returns is the one the single cycle of its number gave
        assert fb == fbs[fb.cycle - fbs[0].cycle]
        ends.add(fb.cycle)
    assert done == k and fb == fbs[-1]
    # what every drive is, does and counts (watchdog, cycles) is the same
    assert _everything(batched) == _everything(single)
    # each change of the bus state ended its batch: none is hidden inside one
    changes = {b.cycle for a, b in zip(fbs, fbs[1:]) if a.state is not b.state}
    assert changes <= ends
    assert bool(changes) is (scenario in ("out of OP", "drive fault"))
    # at exact rest a batch skips its cycles, in every state the scenarios leave the bus in
    assert _cpu_t_of(lambda: batched.cycles(q, 10_000)) < _cpu_t_of(lambda: [single.cycle(q) for _ in range(100)])
    if scenario == "out of OP":
        assert fbs[-1].fault is not None and fbs[-1].fault.kind is FaultKind.WKC
        assert batched._master.slaves[1].drive_state is State.FAULT  # its watchdog tripped
        assert batched._master.slaves[1].error_code == 0x8130


def _cpu_t_of(f):
    t0 = time.process_time()
    f()
    return time.process_time() - t0


def test_a_batch_at_rest_costs_far_less_than_its_cycles():
    bus = up()
    q = smooth(1999)
    run(bus, 2000)  # the drives come to rest exactly
    single_t = _cpu_t_of(lambda: [bus.cycle(q) for _ in range(100)])
    before = bus._master.cycle
    batch = []
    batch_t = _cpu_t_of(lambda: batch.append(bus.cycles(q, 10_000)))
    assert batch_t < single_t, (batch_t, single_t)  # 10 000 cycles cost less than 100 single ones
    n, fb = batch[0]
    assert n == 10_000 and bus._master.cycle == before + n and fb.cycle == 2000 + 100 + n - 1
    assert fb.fault is None and fb.at_rest
