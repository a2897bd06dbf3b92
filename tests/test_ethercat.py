"""The simulated EtherCAT master and slaves: AL states, PDO mapping by SDO, images, working counter, watchdog."""

import struct
import time

import pytest

from printserver.drivers.bus.cia402 import State, command_towards_enabled, decode_statusword
from printserver.drivers.bus.ethercat import (
    EC_NOFRAME,
    INIT_STATE,
    OP_STATE,
    PREOP_STATE,
    SAFEOP_STATE,
    STATE_ACK,
    STATE_ERROR,
    DriveParams,
    SdoError,
    SimMaster,
)
from printserver.drivers.bus.servo import ServoParams

SERVO = ServoParams(100.0, 800.0, 2000.0 * 1e4, 30000.0 * 1e4)


def csp_mapping(slave):
    for index, entries in (
        (0x1600, (0x60400010, 0x607A0020)),
        (0x1A00, (0x60410010, 0x60640020, 0x606C0020, 0x60F40020)),
    ):
        slave.sdo_write(index, 0, b"\x00")
        for sub, e in enumerate(entries, 1):
            slave.sdo_write(index, sub, struct.pack("<I", e))
        slave.sdo_write(index, 0, bytes([len(entries)]))
    slave.sdo_write(0x6060, 0, struct.pack("<b", 8))


def master(n=2, watchdog=10, mapped=True):
    m = SimMaster([f"j{i + 1}" for i in range(n)], [DriveParams(SERVO, watchdog)] * n, 0.001)
    m.open("sim")
    assert m.config_init() == n
    if mapped:
        for s in m.slaves:
            s.config_func = lambda pos, m=m: csp_mapping(m.slaves[pos])
    return m


def exchange(m):
    m.send_processdata()
    return m.receive_processdata(2000)


def test_states_come_up_in_order_and_skips_are_refused():
    m = master(mapped=False)
    assert all(s.state == PREOP_STATE for s in m.slaves)
    s = m.slaves[0]
    s.state = OP_STATE  # PRE-OP -> OP skips SAFE-OP
    s.write_state()
    assert s.state == PREOP_STATE | STATE_ERROR and s.al_status == 0x0011
    s.state = SAFEOP_STATE  # refused until the error is acknowledged
    s.write_state()
    assert s.state == PREOP_STATE | STATE_ERROR
    s.state = PREOP_STATE | STATE_ACK
    s.write_state()
    assert s.state == PREOP_STATE and s.al_status == 0
    # SAFE-OP without a valid mapping: invalid output configuration
    m.config_map()
    assert all(x.state == PREOP_STATE | STATE_ERROR and x.al_status == 0x001D for x in m.slaves)


def test_bring_up_to_op_and_mapping_only_in_preop():
    m = master()
    size = m.config_map()
    assert size == 2 * (6 + 14)
    assert m.state_check(SAFEOP_STATE) == SAFEOP_STATE
    s = m.slaves[1]
    for state in (SAFEOP_STATE, OP_STATE):
        with pytest.raises(SdoError) as e:
            s.sdo_write(0x1600, 0, b"\x00")
        assert e.value.abort_code == 0x08000022 and "PRE-OP" in str(e.value)
        if state == SAFEOP_STATE:
            m.state = OP_STATE
            m.write_state()
            assert m.state_check(OP_STATE) == OP_STATE
    # going down is always allowed, and INIT has no mailbox
    m.state = INIT_STATE
    m.write_state()
    assert m.read_state() == INIT_STATE
    with pytest.raises(SdoError):
        s.sdo_read(0x6041, 0)


def test_bad_mapping_entries_and_sdo_values_are_refused():
    m = master(mapped=False)
    s = m.slaves[0]
    with pytest.raises(SdoError) as e:  # statusword is an input, not an output
        s.sdo_write(0x1600, 1, struct.pack("<I", 0x60410010))
    assert e.value.abort_code == 0x06040041
    with pytest.raises(SdoError) as e:  # wrong bit length
        s.sdo_write(0x1A00, 1, struct.pack("<I", 0x60640010))
    assert e.value.abort_code == 0x06040041
    with pytest.raises(SdoError) as e:  # unsupported mode
        s.sdo_write(0x6060, 0, struct.pack("<b", 1))
    assert e.value.abort_code == 0x06090030
    with pytest.raises(SdoError):  # read-only object
        s.sdo_write(0x6041, 0, b"\x00\x00")
    with pytest.raises(SdoError):  # no such object
        s.sdo_read(0x1234, 0)
    s.sdo_write(0x6060, 0, struct.pack("<b", 8))
    assert struct.unpack("<b", s.sdo_read(0x6061, 0)) == (8,)


def test_working_counter_is_three_per_drive_in_op():
    for n in (1, 3, 6):
        m = master(n)
        m.config_map()
        assert exchange(m) == n  # SAFE-OP: read only
        m.state = OP_STATE
        m.write_state()
        assert m.expected_wkc == 3 * n
        assert exchange(m) == 3 * n
        m.drop_out_of_op(n - 1)  # one slave back in SAFE-OP
        assert exchange(m) == 3 * n - 2
        m.corrupt_link(0, True)
        assert exchange(m) == EC_NOFRAME


def test_pdo_images_are_little_endian_and_round_trip():
    m = master(1)
    m.config_map()
    m.state = OP_STATE
    m.write_state()
    s = m.slaves[0]
    for cw, target in ((0x0006, -123456789), (0x000F, 2**31 - 1), (0x0080, -(2**31))):
        s.output = cw.to_bytes(2, "little") + target.to_bytes(4, "little", signed=True)
        exchange(m)
        assert (s.controlword, s.target_position) == (cw, target)
        assert s.output == struct.pack("<Hi", cw, target)
    m.place_axes([-98765.0])
    exchange(m)  # the drive ticks
    exchange(m)  # and reports what it latched
    raw = s.input
    assert len(raw) == 14
    assert int.from_bytes(raw[0:2], "little") == s.statusword
    assert int.from_bytes(raw[2:6], "little", signed=True) == s.position_actual == -98765
    assert int.from_bytes(raw[6:10], "little", signed=True) == s.velocity_actual
    assert int.from_bytes(raw[10:14], "little", signed=True) == s.following_error_actual
    with pytest.raises(ValueError, match="6 bytes"):
        s.output = b"\x00"


def test_watchdog_counts_cycles_not_time():
    m = master(2, watchdog=5)
    m.config_map()
    m.state = OP_STATE
    m.write_state()
    cws = [0, 0]
    for k in range(8):
        exchange(m)
        for i, s in enumerate(m.slaves):
            sw, pos = struct.unpack_from("<Hi", s.input)
            cws[i] = command_towards_enabled(decode_statusword(sw), cws[i])
            s.output = struct.pack("<Hi", cws[i], pos)
        time.sleep(0.02 if k == 4 else 0.0)  # a host stall changes nothing
    assert all(s.drive_state is State.OPERATION_ENABLED for s in m.slaves)
    m.corrupt_link(1, True)  # j2 gets no outputs from now on; j1 still does
    for _ in range(4):
        exchange(m)
    assert m.slaves[1].drive_state is State.OPERATION_ENABLED and m.slaves[1].state == OP_STATE
    exchange(m)  # the 5th cycle without outputs
    s = m.slaves[1]
    assert s.state == SAFEOP_STATE | STATE_ERROR and s.al_status == 0x001B
    assert s.drive_state is State.FAULT_REACTION_ACTIVE and s.error_code == 0x8130
    assert m.slaves[0].drive_state is State.OPERATION_ENABLED
    assert s.rx_error_count == 5 and m.slaves[0].rx_error_count == 0


def _drive_view(m):
    return [
        (
            s.state,
            s.al_status,
            s.drive_state,
            s.last_transition,
            s.error_code,
            s.controlword,
            s.target_position,
            s.statusword,
            s.position_actual,
            s.velocity_actual,
            s.following_error_actual,
            s.servo.x,
            s.servo.v,
            s.servo.demand,
            s.servo.demand_v,
        )
        for s in m.slaves
    ]


@pytest.mark.parametrize("seed", range(4))
def test_one_struct_frame_is_the_slave_by_slave_frame(seed):
    """Seeded random commands, targets, AL state changes and drive faults on two identical segments:
    one exchanges its CSP frame with one struct each way, the other slave by slave (`_send_frame`,
    the path for any mapping and for link faults). Images, working counters and drives stay equal."""
    import random

    rng = random.Random(seed)
    fast, ref = master(4), master(4)
    for m in (fast, ref):
        m.config_map()
        m.state = OP_STATE
        m.write_state()
    assert fast.process_image() is not None
    words = (0x00, 0x02, 0x06, 0x07, 0x0F, 0x0F, 0x0F, 0x0F, 0x80)
    for k in range(600):
        j = rng.randrange(4)
        event = rng.random()
        load = rng.choice((0.0, 9e8))
        al = rng.choice((PREOP_STATE, SAFEOP_STATE, OP_STATE, OP_STATE | STATE_ACK))
        for m in (fast, ref):
            if event < 0.02:
                m.drop_out_of_op(j)
            elif event < 0.04:
                m.rejoin_op(j)
            elif event < 0.05:
                m.raise_drive_fault(j, 0x2310)
            elif event < 0.06:
                m.push_axis(j, load)
            elif event < 0.07:
                s = m.slaves[j]
                s.state = al
                s.write_state()
        rng_state = rng.getstate()
        for m in (fast, ref):
            rng.setstate(rng_state)
            for s in m.slaves:
                sw, pos = struct.unpack_from("<Hi", s.input)
                cw = (
                    rng.choice(words)
                    if rng.random() < 0.1
                    else command_towards_enabled(decode_statusword(sw), s.controlword)
                )
                s.output = struct.pack("<Hi", cw, pos + rng.randrange(-3000, 3000))
        fast.send_processdata()
        ref._send_frame()
        assert fast.receive_processdata() == ref.receive_processdata(), k
        assert fast._iomap == ref._iomap, k
        assert _drive_view(fast) == _drive_view(ref), k
    states = {s.drive_state for s in fast.slaves} | {s.state for s in fast.slaves}
    assert len(states) > 2  # the walk left the plain enabled case


def test_other_mappings_have_no_one_struct_frame():
    m = master(2, mapped=False)
    for s in m.slaves:
        s.config_func = lambda pos, m=m: (
            csp_mapping(m.slaves[pos]),
            m.slaves[pos].sdo_write(0x1A00, 0, b"\x00"),
            m.slaves[pos].sdo_write(0x1A00, 5, struct.pack("<I", 0x603F0010)),
            m.slaves[pos].sdo_write(0x1A00, 0, b"\x05"),
        )
    m.config_map()
    assert all(s.state == SAFEOP_STATE for s in m.slaves)
    assert m.process_image() is None
    assert exchange(m) == 2
