"""The CiA 402 (IEC 61800-7-201) power drive state machine, as tables.

The statusword masks and controlword command tests are the ones real masters decode (python-canopen
``profiles/p402.py``, ros2_canopen, ICube ethercat_driver_ros2). The transitions carry the standard's
numbers 0 to 16. A drive takes at most one transition per cycle; `step` is pure, so the drive
model, the master's enabling logic and the tests share it.

Choices where the standard leaves room:
- Enable operation received in Ready to switch on performs transition 3 (the standard's "3 + 4":
  the automatic transition 4 follows on the next cycle, keeping one transition per cycle).
- Fault reset acts on the rising edge of controlword bit 7 only; holding bit 7 is no command.
- Quick stop option code 0x605A: 0 disables the drive at once (the motor coasts, transition 12
  immediately); 1 to 4 decelerate and then disable (transition 12 when at rest); 5 to 8 decelerate
  and stay in Quick stop active, from where Enable operation returns (transition 16).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, IntEnum


class State(Enum):
    NOT_READY_TO_SWITCH_ON = "Not ready to switch on"
    SWITCH_ON_DISABLED = "Switch on disabled"
    READY_TO_SWITCH_ON = "Ready to switch on"
    SWITCHED_ON = "Switched on"
    OPERATION_ENABLED = "Operation enabled"
    QUICK_STOP_ACTIVE = "Quick stop active"
    FAULT_REACTION_ACTIVE = "Fault reaction active"
    FAULT = "Fault"


class Command(Enum):
    """A decoded controlword 0x6040. `NONE` is bit 7 held high (a fault reset already taken)."""

    SHUTDOWN = "Shutdown"
    SWITCH_ON = "Switch on"
    ENABLE_OPERATION = "Enable operation"
    DISABLE_VOLTAGE = "Disable voltage"
    QUICK_STOP = "Quick stop"
    FAULT_RESET = "Fault reset"
    NONE = "none"


class Mode(IntEnum):
    """Modes of operation 0x6060 / display 0x6061."""

    PROFILE_POSITION = 1
    PROFILE_VELOCITY = 3
    HOMING = 6
    CYCLIC_SYNC_POSITION = 8
    CYCLIC_SYNC_VELOCITY = 9
    CYCLIC_SYNC_TORQUE = 10


class Guard(Enum):
    """When a transition may fire, besides its command."""

    ALWAYS = "always"
    QS_STAY = "quick stop option 5..8"  # 16: quick stop active may be left to operation
    QS_DISABLE_AT_REST = "quick stop option 1..4, at rest"
    QS_COAST = "quick stop option 0"
    REACTION_DONE = "fault reaction done"


# Statusword 0x6041: (mask, value) of each state.
SW_MASK: dict[State, tuple[int, int]] = {
    State.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    State.SWITCH_ON_DISABLED: (0x4F, 0x40),
    State.READY_TO_SWITCH_ON: (0x6F, 0x21),
    State.SWITCHED_ON: (0x6F, 0x23),
    State.OPERATION_ENABLED: (0x6F, 0x27),
    State.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    State.FAULT: (0x4F, 0x08),
}

# Other statusword bits.
SW_VOLTAGE_ENABLED = 1 << 4
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_FOLLOWS_COMMAND = 1 << 12  # CSP: drive follows the command value
SW_FOLLOWING_ERROR = 1 << 13  # CSP: following error

# Controlword 0x6040: (command, mask, value); the five tests partition every word with bit 7 clear.
CW_TESTS: tuple[tuple[Command, int, int], ...] = (
    (Command.SHUTDOWN, 0x87, 0x06),
    (Command.SWITCH_ON, 0x8F, 0x07),
    (Command.ENABLE_OPERATION, 0x8F, 0x0F),
    (Command.DISABLE_VOLTAGE, 0x82, 0x00),
    (Command.QUICK_STOP, 0x86, 0x02),
)
CW_FAULT_RESET_BIT = 0x80

# The words a master sends for each command.
CW_WORD: dict[Command, int] = {
    Command.SHUTDOWN: 0x06,
    Command.SWITCH_ON: 0x07,
    Command.ENABLE_OPERATION: 0x0F,
    Command.DISABLE_VOLTAGE: 0x00,
    Command.QUICK_STOP: 0x02,
    Command.FAULT_RESET: 0x80,
}


@dataclass(frozen=True, slots=True)
class Transition:
    number: int
    source: State
    command: Command | None  # None: taken by the drive itself
    target: State
    guard: Guard = Guard.ALWAYS


S = State
C = Command
# Transition 0 (power on -> Not ready to switch on) is the drive's initial state; 13 (any state ->
# Fault reaction active on a fault) is taken before any command, see `step`.
TRANSITIONS: tuple[Transition, ...] = (
    Transition(1, S.NOT_READY_TO_SWITCH_ON, None, S.SWITCH_ON_DISABLED),
    Transition(2, S.SWITCH_ON_DISABLED, C.SHUTDOWN, S.READY_TO_SWITCH_ON),
    Transition(3, S.READY_TO_SWITCH_ON, C.SWITCH_ON, S.SWITCHED_ON),
    Transition(3, S.READY_TO_SWITCH_ON, C.ENABLE_OPERATION, S.SWITCHED_ON),
    Transition(4, S.SWITCHED_ON, C.ENABLE_OPERATION, S.OPERATION_ENABLED),
    Transition(5, S.OPERATION_ENABLED, C.SWITCH_ON, S.SWITCHED_ON),
    Transition(6, S.SWITCHED_ON, C.SHUTDOWN, S.READY_TO_SWITCH_ON),
    Transition(7, S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),
    Transition(7, S.READY_TO_SWITCH_ON, C.QUICK_STOP, S.SWITCH_ON_DISABLED),
    Transition(8, S.OPERATION_ENABLED, C.SHUTDOWN, S.READY_TO_SWITCH_ON),
    Transition(9, S.OPERATION_ENABLED, C.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),
    Transition(10, S.SWITCHED_ON, C.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),
    Transition(10, S.SWITCHED_ON, C.QUICK_STOP, S.SWITCH_ON_DISABLED),
    Transition(11, S.OPERATION_ENABLED, C.QUICK_STOP, S.QUICK_STOP_ACTIVE),
    Transition(12, S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),
    Transition(12, S.QUICK_STOP_ACTIVE, None, S.SWITCH_ON_DISABLED, Guard.QS_COAST),
    Transition(12, S.QUICK_STOP_ACTIVE, None, S.SWITCH_ON_DISABLED, Guard.QS_DISABLE_AT_REST),
    Transition(14, S.FAULT_REACTION_ACTIVE, None, S.FAULT, Guard.REACTION_DONE),
    Transition(15, S.FAULT, C.FAULT_RESET, S.SWITCH_ON_DISABLED),
    Transition(16, S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION, S.OPERATION_ENABLED, Guard.QS_STAY),
)
del S, C

_BY_COMMAND: dict[tuple[State, Command], tuple[Transition, ...]] = {}
_AUTOMATIC: dict[State, tuple[Transition, ...]] = {}
for _t in TRANSITIONS:
    if _t.command is None:
        _AUTOMATIC[_t.source] = _AUTOMATIC.get(_t.source, ()) + (_t,)
    else:
        _BY_COMMAND[(_t.source, _t.command)] = _BY_COMMAND.get((_t.source, _t.command), ()) + (_t,)
del _t

_SW_VALUE = {s: v for s, (_, v) in SW_MASK.items()}
_SW_VOLTAGE = frozenset(
    {
        State.READY_TO_SWITCH_ON,
        State.SWITCHED_ON,
        State.OPERATION_ENABLED,
        State.QUICK_STOP_ACTIVE,
        State.FAULT_REACTION_ACTIVE,
    }
)


def _decode_slow(cw: int, previous_cw: int) -> Command:
    if cw & CW_FAULT_RESET_BIT:
        return Command.FAULT_RESET if not previous_cw & CW_FAULT_RESET_BIT else Command.NONE
    for command, mask, value in CW_TESTS:
        if cw & mask == value:
            return command
    raise AssertionError(f"controlword 0x{cw:04X} matched no command")  # the tests partition words


# Only bits 0-7 of the word and bit 7 of the previous word matter: a 512-entry table per cycle.
_CW_TABLE: tuple[Command, ...] = tuple(_decode_slow(i & 0xFF, (i >> 1) & 0x80) for i in range(512))


def decode_controlword(cw: int, previous_cw: int) -> Command:
    """The command of controlword `cw`, given the word of the previous cycle (for bit 7's edge)."""
    return _CW_TABLE[(cw & 0xFF) | ((previous_cw & 0x80) << 1)]


def decode_statusword(sw: int) -> State:
    """The state a statusword 0x6041 reports; ValueError for a word no state matches."""
    for state, (mask, value) in SW_MASK.items():
        if sw & mask == value:
            return state
    raise ValueError(f"statusword 0x{sw:04X} matches no CiA 402 state")


def encode_statusword(state: State) -> int:
    """The state bits (0-6) of the statusword, with bit 4 (voltage enabled) where the stage is on."""
    sw = _SW_VALUE[state]
    if state in _SW_VOLTAGE:
        sw |= SW_VOLTAGE_ENABLED
    return sw


def _guard_holds(guard: Guard, qs_option: int, at_rest: bool, reaction_done: bool) -> bool:
    if guard is Guard.ALWAYS:
        return True
    if guard is Guard.QS_STAY:
        return 5 <= qs_option <= 8
    if guard is Guard.QS_COAST:
        return qs_option == 0
    if guard is Guard.QS_DISABLE_AT_REST:
        return 1 <= qs_option <= 4 and at_rest
    return reaction_done


def step(
    state: State,
    command: Command,
    *,
    fault: bool = False,
    qs_option: int = 2,
    at_rest: bool = False,
    reaction_done: bool = False,
) -> tuple[State, int | None]:
    """One cycle of the state machine: the next state and the transition number (None: no change).

    `fault` is a fault the drive detected this cycle (transition 13, before any command);
    `at_rest` says a quick stop deceleration has finished; `reaction_done` that the fault reaction
    has. A command that is not allowed in `state` changes nothing.
    """
    if fault and state is not State.FAULT and state is not State.FAULT_REACTION_ACTIVE:
        return State.FAULT_REACTION_ACTIVE, 13
    for t in _BY_COMMAND.get((state, command), ()):
        if _guard_holds(t.guard, qs_option, at_rest, reaction_done):
            return t.target, t.number
    for t in _AUTOMATIC.get(state, ()):
        if _guard_holds(t.guard, qs_option, at_rest, reaction_done):
            return t.target, t.number
    return state, None


def command_towards_enabled(state: State, previous_cw: int) -> int:
    """The controlword a master sends to move a drive one step towards Operation enabled.

    In Fault it alternates bit 7 so that each reset is a fresh rising edge.
    """
    if state is State.FAULT:
        return CW_WORD[Command.DISABLE_VOLTAGE] if previous_cw & CW_FAULT_RESET_BIT else CW_WORD[Command.FAULT_RESET]
    if state is State.SWITCH_ON_DISABLED or state is State.NOT_READY_TO_SWITCH_ON:
        return CW_WORD[Command.SHUTDOWN]
    if state is State.READY_TO_SWITCH_ON:
        return CW_WORD[Command.SWITCH_ON]
    if state is State.QUICK_STOP_ACTIVE:
        return CW_WORD[Command.DISABLE_VOLTAGE]
    return CW_WORD[Command.ENABLE_OPERATION]


# Error codes 0x603F the simulated drives raise, with the names masters show.
ERROR_CODES: dict[int, str] = {
    0x2310: "continuous overcurrent",
    0x3210: "DC link overvoltage",
    0x4310: "drive overtemperature",
    0x7305: "incremental encoder broken",
    0x8130: "process data watchdog",
    0x8611: "following error",
}


def error_text(code: int) -> str:
    return ERROR_CODES.get(code, "manufacturer specific")
