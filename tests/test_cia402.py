"""The CiA 402 state machine against every transition of the standard, written out independently."""

import itertools
import random

import pytest

from printserver.drivers.bus.cia402 import (
    SW_MASK,
    Command,
    State,
    command_towards_enabled,
    decode_controlword,
    decode_statusword,
    encode_statusword,
    step,
)

NR, SOD, RTSO, SO, OE, QSA, FRA, F = (
    State.NOT_READY_TO_SWITCH_ON,
    State.SWITCH_ON_DISABLED,
    State.READY_TO_SWITCH_ON,
    State.SWITCHED_ON,
    State.OPERATION_ENABLED,
    State.QUICK_STOP_ACTIVE,
    State.FAULT_REACTION_ACTIVE,
    State.FAULT,
)
SD, SWO, EN, DV, QS, FR, NONE = (
    Command.SHUTDOWN,
    Command.SWITCH_ON,
    Command.ENABLE_OPERATION,
    Command.DISABLE_VOLTAGE,
    Command.QUICK_STOP,
    Command.FAULT_RESET,
    Command.NONE,
)

# (state, command) -> (next state, transition number) with quick stop option 2, not at rest,
# fault reaction not done. Everything not listed must change nothing.
LEGAL = {
    (SOD, SD): (RTSO, 2),
    (RTSO, SWO): (SO, 3),
    (RTSO, EN): (SO, 3),
    (SO, EN): (OE, 4),
    (OE, SWO): (SO, 5),
    (SO, SD): (RTSO, 6),
    (RTSO, DV): (SOD, 7),
    (RTSO, QS): (SOD, 7),
    (OE, SD): (RTSO, 8),
    (OE, DV): (SOD, 9),
    (SO, DV): (SOD, 10),
    (SO, QS): (SOD, 10),
    (OE, QS): (QSA, 11),
    (QSA, DV): (SOD, 12),
    (F, FR): (SOD, 15),
}
AUTOMATIC = {NR: (SOD, 1)}


@pytest.mark.parametrize("state,command", list(itertools.product(State, Command)))
def test_every_state_command_pair(state, command):
    expected = LEGAL.get((state, command)) or AUTOMATIC.get(state) or (state, None)
    assert step(state, command, qs_option=2) == expected


def test_transition_0_and_13_and_14():
    # 13: a fault takes any state (but the two fault states) to fault reaction active, before commands
    for s in State:
        for c in Command:
            nxt = step(s, c, fault=True)
            if s in (FRA, F):
                assert nxt[0] in (FRA, F, SOD)
            else:
                assert nxt == (FRA, 13)
    # 14: fault reaction active goes to fault by itself once the reaction is done, whatever is commanded
    for c in Command:
        assert step(FRA, c) == (FRA, None)
        assert step(FRA, c, reaction_done=True) == (F, 14)
    # fault stays in fault under a fault still present, until a reset edge
    assert step(F, EN, fault=True) == (F, None)


def test_quick_stop_option_codes():
    # 12 by itself: option 0 at once (coast), 1..4 only when at rest, never for 5..8
    for c in (SD, SWO, QS, NONE):
        assert step(QSA, c, qs_option=0) == (SOD, 12)
        for opt in (1, 2, 3, 4):
            assert step(QSA, c, qs_option=opt) == (QSA, None)
            assert step(QSA, c, qs_option=opt, at_rest=True) == (SOD, 12)
        for opt in (5, 6, 7, 8):
            assert step(QSA, c, qs_option=opt, at_rest=True) == (QSA, None)
    # 16 only for option codes 5..8
    for opt in range(9):
        expected = (OE, 16) if opt >= 5 else (SOD, 12) if opt == 0 else (QSA, None)
        assert step(QSA, EN, qs_option=opt) == expected
    assert step(QSA, DV, qs_option=6) == (SOD, 12)


def test_fault_reset_only_on_rising_edge():
    assert decode_controlword(0x80, 0x00) is FR
    assert decode_controlword(0x80, 0x80) is NONE  # held high: no new reset
    assert decode_controlword(0x8F, 0x0F) is FR
    assert step(F, decode_controlword(0x80, 0x80)) == (F, None)
    # a master holding bit 7 for many cycles resets once
    state, prev, resets = F, 0x00, 0
    for _ in range(10):
        state, t = step(state, decode_controlword(0x80, prev))
        resets += t == 15
        prev = 0x80
    assert resets == 1 and state is SOD


def test_controlword_decode_matches_masks():
    # the command tests of the notes, checked on every 16-bit word
    for cw in range(0x10000):
        c = decode_controlword(cw, 0xFFFF)
        if cw & 0x80:
            assert c is NONE
        elif (cw & 0x87) == 0x06:
            assert c is SD
        elif (cw & 0x8F) == 0x07:
            assert c is SWO
        elif (cw & 0x8F) == 0x0F:
            assert c is EN
        elif (cw & 0x82) == 0x00:
            assert c is DV
        else:
            assert (cw & 0x86) == 0x02 and c is QS


def test_statusword_round_trip_with_random_extra_bits():
    rng = random.Random(402)
    for state in State:
        mask, value = SW_MASK[state]
        assert encode_statusword(state) & mask == value
        for _ in range(200):
            extra = rng.randrange(0x10000) & ~mask & 0xFFFF
            assert decode_statusword(encode_statusword(state) & mask | extra) is state


def test_enabling_sequence_reaches_operation_enabled_from_every_state():
    for start in State:
        if start is FRA:
            continue
        state, prev = start, 0x00
        for _ in range(8):
            cw = command_towards_enabled(state, prev)
            state, _ = step(state, decode_controlword(cw, prev))
            prev = cw
        assert state is OE, start
