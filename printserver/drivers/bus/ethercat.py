"""A simulated EtherCAT segment of CiA 402 servo drives, behind a master shaped like pysoem's.

`SimMaster` has the calls (and the state constants) of `pysoem.Master` that a cyclic application
uses: `open`, `config_init`, `config_map`, `state`/`write_state`/`read_state`/`state_check`,
`send_processdata`, `receive_processdata` returning the working counter (-1 when no frame came
back, SOEM's EC_NOFRAME), `expected_wkc`, and `slaves[i]` with `state`, `al_status`, `input`,
`output`, `sdo_read`, `sdo_write`, `config_func`. A pysoem master can replace it; what is not in
pysoem is marked "simulation only" (fault hooks used by the fault injector).

What the simulation keeps from the real thing:
- AL states INIT 1, PRE-OP 2, SAFE-OP 4, OP 8, error flag 0x10: only the standard steps up
  (INIT -> PRE-OP -> SAFE-OP -> OP), any step down; a refused request sets the error flag and an
  AL status code, and nothing changes until the error is acknowledged (state | 0x10).
- PDO mapping (0x1600 outputs, 0x1A00 inputs, entries index << 16 | sub << 8 | bits) only by SDO
  in PRE-OP; SAFE-OP checks it. Process data are little-endian images packed with `struct`.
- One read-write datagram per cycle: a slave in OP adds 3 to its working counter (2 for the write,
  1 for the read), in SAFE-OP 1 (inputs only). The ESC applies the outputs only when the frame's
  checksum is good where it passes; a corrupted frame counts in the RX error counter of every
  slave downstream of the fault and never returns to the master.
- Every slave runs one drive cycle per bus cycle (distributed clocks), with or without fresh
  outputs; its process data watchdog counts those cycles, never wall-clock time.
- Inputs are latched at the sync before the outputs of the frame take effect: the master reads
  the state of the previous cycle, as with a real drive.

A segment mapped for CSP whose drives all follow their targets runs its cycle compiled
(`segment.csp_cycle`, bit for bit the cycle of this module's Python); any other cycle runs here.
"""

from __future__ import annotations

import math
import struct
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from operator import attrgetter

import numpy as np

from printserver.drivers.bus.cia402 import (
    SW_FOLLOWING_ERROR,
    SW_FOLLOWS_COMMAND,
    SW_INTERNAL_LIMIT,
    SW_REMOTE,
    Mode,
    State,
    decode_controlword,
    encode_statusword,
    step,
)
from printserver.drivers.bus.process_image import IN_SIZE, OUT_SIZE
from printserver.drivers.bus.segment import (
    AL_STATE,
    CONTROLWORD,
    DRIVE_F,
    DRIVE_I,
    ENABLED,
    FE_ACTUAL,
    FE_CYCLES,
    FE_TIMEOUT,
    FE_WINDOW,
    LAST_TRANSITION,
    MISSED,
    MODE,
    PENDING_FAULT,
    POSITION_ACTUAL,
    PREV_CW,
    PUBLISH,
    STATUSWORD,
    SUBSTEPS,
    SW_BASE,
    TARGET_POSITION,
    VELOCITY_ACTUAL,
    csp_cycle,
    slot,
)
from printserver.drivers.bus.servo import Servo, ServoParams

# pysoem's constants
NONE_STATE = 0
INIT_STATE = 1
PREOP_STATE = 2
BOOT_STATE = 3
SAFEOP_STATE = 4
OP_STATE = 8
STATE_ACK = 0x10
STATE_ERROR = 0x10
EC_NOFRAME = -1

AL_STATUS_TEXT = {
    0x0000: "no error",
    0x0011: "invalid requested state change",
    0x0012: "unknown requested state",
    0x001A: "synchronization error",
    0x001B: "sync manager watchdog",
    0x001D: "invalid output configuration",
    0x001E: "invalid input configuration",
}

STATE_NAMES = {INIT_STATE: "INIT", PREOP_STATE: "PRE-OP", BOOT_STATE: "BOOT", SAFEOP_STATE: "SAFE-OP", OP_STATE: "OP"}


def al_status_code_to_string(code: int) -> str:
    return AL_STATUS_TEXT.get(code, f"AL status 0x{code:04X}")


def state_name(state: int) -> str:
    name = STATE_NAMES.get(state & 0x0F, f"state {state & 0x0F}")
    return name + "+ERROR" if state & STATE_ERROR else name


class SdoError(Exception):
    """An SDO abort, as pysoem raises it."""

    def __init__(self, slave_pos: int, index: int, subindex: int, abort_code: int, desc: str) -> None:
        super().__init__(f"slave {slave_pos}: SDO 0x{index:04X}:{subindex} aborted 0x{abort_code:08X}: {desc}")
        self.slave_pos, self.index, self.subindex, self.abort_code, self.desc = (
            slave_pos,
            index,
            subindex,
            abort_code,
            desc,
        )


ABORT_NO_OBJECT = 0x06020000
ABORT_READ_ONLY = 0x06010002
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_TOO_LONG = 0x06040042
ABORT_LENGTH = 0x06070010
ABORT_VALUE_RANGE = 0x06090030
ABORT_DEVICE_STATE = 0x08000022

RX, TX, NO_PDO = "rx", "tx", "-"


@dataclass(frozen=True, slots=True)
class _Obj:
    attr: str
    fmt: str  # struct code
    writable: bool
    pdo: str  # RX (master -> drive), TX (drive -> master) or NO_PDO


# The drive's object dictionary (subindex 0 objects); values live in slave attributes.
OBJECTS: dict[int, _Obj] = {
    0x603F: _Obj("error_code", "H", False, TX),
    0x6040: _Obj("controlword", "H", True, RX),
    0x6041: _Obj("statusword", "H", False, TX),
    0x605A: _Obj("quick_stop_option", "h", True, NO_PDO),
    0x6060: _Obj("mode", "b", True, RX),
    0x6061: _Obj("mode_display", "b", False, TX),
    0x6064: _Obj("position_actual", "i", False, TX),
    0x6065: _Obj("following_error_window", "I", True, NO_PDO),
    0x6066: _Obj("following_error_timeout", "H", True, NO_PDO),  # counted in bus cycles (= ms at 1 ms)
    0x606C: _Obj("velocity_actual", "i", False, TX),
    0x607A: _Obj("target_position", "i", True, RX),
    0x6084: _Obj("profile_deceleration", "I", True, NO_PDO),
    0x6085: _Obj("quick_stop_deceleration", "I", True, NO_PDO),
    0x60F4: _Obj("following_error_actual", "i", False, TX),
    0x6502: _Obj("supported_modes", "I", False, NO_PDO),
}
MAPPING = {0x1600: RX, 0x1A00: TX}
MAX_ENTRIES = 8
_INT32 = 1 << 32
_HALF32 = 1 << 31
_OE = State.OPERATION_ENABLED
_CSP = int(Mode.CYCLIC_SYNC_POSITION)
_floor = math.floor
# The CSP mapping the drive bus uses (0x1600 and 0x1A00): a segment mapped so exchanges its whole
# frame with one struct (`SimMaster._plan_frame`).
CSP_RX = ("controlword", "target_position")
CSP_TX = ("statusword", "position_actual", "velocity_actual", "following_error_actual")
_CSP_TX_GET = attrgetter(*CSP_TX)
_NO_INPUTS = (0, 0, 0, 0)


def _wrap32(v: int) -> int:
    """A position counter wraps at 32 bits, as on a real drive."""
    return ((v + (1 << 31)) % _INT32) - (1 << 31)


@dataclass(frozen=True, slots=True)
class DriveParams:
    """The simulated hardware of one drive: servo loop (counts) and its process data watchdog."""

    servo: ServoParams
    watchdog_cycles: int = 10

    def __post_init__(self) -> None:
        if self.watchdog_cycles < 1:
            raise ValueError(f"watchdog_cycles must be at least 1, got {self.watchdog_cycles}")


class SimSlave:
    """One EtherCAT slave: its ESC (AL state, PDO images, watchdog) and the CiA 402 drive behind it."""

    def __init__(
        self, pos: int, name: str, params: DriveParams, cycle_t: float, fstore: memoryview, istore: memoryview
    ) -> None:
        self.pos = pos
        self.name = name
        self.config_func: Callable[[int], None] | None = None
        self._si = istore
        istore[SUBSTEPS] = params.servo.substeps
        self._state = INIT_STATE  # AL state with error flag
        self._requested = INIT_STATE
        self.al_status = 0
        self.rx_error_count = 0  # ESC register 0x0300; a real master reads it with FPRD
        self._master: SimMaster | None = None
        self._out_off = self._in_off = self._out_end = self._in_end = 0
        self._mapping: dict[str, list[int]] = {RX: [], TX: []}
        self._mapped_count: dict[str, int] = {RX: 0, TX: 0}
        self._rx: struct.Struct | None = None
        self._tx: struct.Struct | None = None
        self._rx_attrs: tuple[str, ...] = ()
        self._tx_get: Callable[[SimSlave], tuple] | None = None
        self._csp_pdo = False  # mapped exactly as CSP_RX / CSP_TX: the master's one-struct frame
        self._watchdog = params.watchdog_cycles
        self._missed = 0
        self.servo = Servo(params.servo, cycle_t, fstore)
        # CiA 402 objects
        self.drive_state = State.NOT_READY_TO_SWITCH_ON  # transition 0 at power on
        self.controlword = 0
        self._prev_cw = 0
        self.statusword = self._sw_base = encode_statusword(self.drive_state) | SW_REMOTE
        self.error_code = 0
        self.quick_stop_option = 2
        self.mode = 0
        self.mode_display = 0
        self.position_actual = 0
        self.velocity_actual = 0
        self.following_error_actual = 0
        self.target_position = 0
        self.following_error_window = 10000
        self.following_error_timeout = 10
        self.profile_deceleration = max(1, int(params.servo.accel_limit / 2))
        self.quick_stop_deceleration = max(1, int(params.servo.accel_limit))
        self.supported_modes = 1 << (Mode.CYCLIC_SYNC_POSITION - 1)
        self._fe_cycles = 0
        self._pending_fault = 0
        self.last_transition = None

    # what a bus cycle reads and writes, in the segment's int store (see `segment`)
    _state = slot("_si", AL_STATE)
    mode = slot("_si", MODE)
    _pending_fault = slot("_si", PENDING_FAULT)
    _sw_base = slot("_si", SW_BASE)
    following_error_window = slot("_si", FE_WINDOW)
    following_error_timeout = slot("_si", FE_TIMEOUT)
    controlword = slot("_si", CONTROLWORD)
    target_position = slot("_si", TARGET_POSITION)
    _missed = slot("_si", MISSED)
    _prev_cw = slot("_si", PREV_CW)
    _fe_cycles = slot("_si", FE_CYCLES)
    statusword = slot("_si", STATUSWORD)
    position_actual = slot("_si", POSITION_ACTUAL)
    velocity_actual = slot("_si", VELOCITY_ACTUAL)
    following_error_actual = slot("_si", FE_ACTUAL)

    @property
    def drive_state(self) -> State:
        return self._drive_state

    @drive_state.setter
    def drive_state(self, state: State) -> None:
        self._drive_state = state
        self._si[ENABLED] = state is _OE

    @property
    def last_transition(self) -> int | None:
        t = self._si[LAST_TRANSITION]
        return None if t < 0 else t

    @last_transition.setter
    def last_transition(self, t: int | None) -> None:
        self._si[LAST_TRANSITION] = -1 if t is None else t

    # --- pysoem slave API ------------------------------------------------------------------------

    @property
    def state(self) -> int:
        return self._state

    @state.setter
    def state(self, value: int) -> None:
        self._requested = value

    def write_state(self) -> None:
        req = self._requested
        if req & STATE_ACK:
            self._state &= 0x0F
            self.al_status = 0
            req &= 0x0F
        if self._state & STATE_ERROR:
            return  # nothing changes until the error is acknowledged
        cur = self._state
        if req not in STATE_NAMES or req == BOOT_STATE:
            self._refuse(0x0012)
            return
        if req == cur:
            return
        if req < cur:
            self._state = req
            return
        allowed = {INIT_STATE: PREOP_STATE, PREOP_STATE: SAFEOP_STATE, SAFEOP_STATE: OP_STATE}
        if allowed.get(cur) != req:
            self._refuse(0x0011)
            return
        if req == SAFEOP_STATE and not self._activate_mapping():
            return
        self._state = req
        if req == OP_STATE:
            self._missed = 0

    @property
    def input(self) -> bytes:
        m = self._require_map()
        return bytes(m._iomap[self._in_off : self._in_end])

    @property
    def output(self) -> bytes:
        m = self._require_map()
        return bytes(m._iomap[self._out_off : self._out_end])

    @output.setter
    def output(self, data: bytes) -> None:
        m = self._master
        if m is None or len(data) != self._out_end - self._out_off:
            m = self._require_map()
            raise ValueError(
                f"slave {self.pos} ({self.name}): output image is "
                f"{self._out_end - self._out_off} bytes, got {len(data)}"
            )
        m._iomap[self._out_off : self._out_end] = data

    def sdo_read(self, index: int, subindex: int, size: int = 0, ca: bool = False) -> bytes:
        self._mailbox(index, subindex)
        if index in MAPPING:
            entries = self._mapping[MAPPING[index]]
            if subindex == 0:
                return struct.pack("<B", self._mapped_count[MAPPING[index]])
            if 1 <= subindex <= MAX_ENTRIES:
                return struct.pack("<I", entries[subindex - 1] if subindex <= len(entries) else 0)
            self._abort(index, subindex, ABORT_NO_OBJECT, "subindex does not exist")
        obj = self._obj(index, subindex)
        return struct.pack("<" + obj.fmt, getattr(self, obj.attr))

    def sdo_write(self, index: int, subindex: int, data: bytes, ca: bool = False) -> None:
        self._mailbox(index, subindex)
        if index in MAPPING:
            self._write_mapping(index, subindex, data)
            return
        obj = self._obj(index, subindex)
        if not obj.writable:
            self._abort(index, subindex, ABORT_READ_ONLY, "attempt to write a read only object")
        fmt = struct.Struct("<" + obj.fmt)
        if len(data) != fmt.size:
            self._abort(index, subindex, ABORT_LENGTH, f"data type does not match: {fmt.size} bytes expected")
        (value,) = fmt.unpack(data)
        if index == 0x6060 and value not in (0, Mode.CYCLIC_SYNC_POSITION):
            self._abort(index, subindex, ABORT_VALUE_RANGE, f"mode {value} not supported (only CSP 8)")
        if index == 0x605A and not 0 <= value <= 8:
            self._abort(index, subindex, ABORT_VALUE_RANGE, f"quick stop option code {value} not supported (0..8)")
        if index in (0x6084, 0x6085) and value == 0:
            self._abort(index, subindex, ABORT_VALUE_RANGE, "deceleration must be positive")
        setattr(self, obj.attr, value)
        if index == 0x6060:
            self.mode_display = value

    # --- internals -------------------------------------------------------------------------------

    def _abort(self, index: int, subindex: int, code: int, desc: str):
        raise SdoError(self.pos, index, subindex, code, desc)

    def _mailbox(self, index: int, subindex: int) -> None:
        if self._state & 0x0F == INIT_STATE:
            self._abort(index, subindex, ABORT_DEVICE_STATE, "no mailbox in INIT")

    def _obj(self, index: int, subindex: int) -> _Obj:
        obj = OBJECTS.get(index)
        if obj is None or subindex != 0:
            self._abort(index, subindex, ABORT_NO_OBJECT, "object does not exist in the object dictionary")
        return obj  # type: ignore[return-value]

    def _write_mapping(self, index: int, subindex: int, data: bytes) -> None:
        if self._state & 0x0F != PREOP_STATE:
            self._abort(
                index,
                subindex,
                ABORT_DEVICE_STATE,
                f"PDO mapping only in PRE-OP (slave is in {state_name(self._state)})",
            )
        direction = MAPPING[index]
        entries = self._mapping[direction]
        if subindex == 0:
            if len(data) != 1:
                self._abort(index, 0, ABORT_LENGTH, "subindex 0 is one byte")
            n = data[0]
            if n > len(entries) or n > MAX_ENTRIES:
                self._abort(index, 0, ABORT_PDO_TOO_LONG, f"{n} entries, {len(entries)} written")
            self._mapped_count[direction] = n
            return
        if not 1 <= subindex <= MAX_ENTRIES:
            self._abort(index, subindex, ABORT_NO_OBJECT, "subindex does not exist")
        if self._mapped_count[direction]:
            self._abort(index, subindex, ABORT_DEVICE_STATE, "set subindex 0 to 0 before changing entries")
        if len(data) != 4:
            self._abort(index, subindex, ABORT_LENGTH, "mapping entries are 4 bytes")
        (entry,) = struct.unpack("<I", data)
        obj_index, obj_sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        obj = OBJECTS.get(obj_index)
        if obj is None or obj_sub != 0 or obj.pdo != direction:
            self._abort(
                index, subindex, ABORT_NOT_MAPPABLE, f"object 0x{obj_index:04X}:{obj_sub} cannot be mapped here"
            )
        if bits != 8 * struct.calcsize(obj.fmt):
            self._abort(
                index,
                subindex,
                ABORT_NOT_MAPPABLE,
                f"object 0x{obj_index:04X} is {8 * struct.calcsize(obj.fmt)} bits, mapped as {bits}",
            )
        del entries[subindex - 1 :]
        while len(entries) < subindex - 1:
            entries.append(0)
        entries.append(entry)

    def _mapped(self, direction: str) -> list[_Obj]:
        return [OBJECTS[e >> 16] for e in self._mapping[direction][: self._mapped_count[direction]]]

    def _activate_mapping(self) -> bool:
        rx, tx = self._mapped(RX), self._mapped(TX)
        rx_attrs = {o.attr for o in rx}
        tx_attrs = {o.attr for o in tx}
        self._csp_pdo = False
        if not {"controlword", "target_position"} <= rx_attrs:
            self._refuse(0x001D)
            return False
        if not {"statusword", "position_actual"} <= tx_attrs:
            self._refuse(0x001E)
            return False
        self._rx = struct.Struct("<" + "".join(o.fmt for o in rx))
        self._tx = struct.Struct("<" + "".join(o.fmt for o in tx))
        self._rx_attrs = tuple(o.attr for o in rx)
        get = attrgetter(*(o.attr for o in tx))
        self._tx_get = get if len(tx) > 1 else (lambda s, g=get: (g(s),))
        self._csp_pdo = self._rx_attrs == CSP_RX and tuple(o.attr for o in tx) == CSP_TX
        if self._master is not None:
            self._master._plan_frame()
        return True

    def _key(self) -> tuple:
        """Everything a cycle reads or writes (simulation only), servo included, for `SimMaster.state_key`."""
        return (*(v for k, v in vars(self).items() if k != "_si"), tuple(self._si), self.servo.key())

    def _refuse(self, code: int) -> None:
        self._state |= STATE_ERROR
        self.al_status = code

    def _rx_size(self) -> int:
        return sum(struct.calcsize(o.fmt) for o in self._mapped(RX))

    def _tx_size(self) -> int:
        return sum(struct.calcsize(o.fmt) for o in self._mapped(TX))

    def _require_map(self) -> SimMaster:
        if self._master is None:
            raise RuntimeError(f"slave {self.pos} ({self.name}): process data not mapped (call config_map)")
        return self._master

    def _datagram(self, frame: bytearray) -> int:
        """The LRW passes this slave with a good checksum: exchange images, return the wkc increment."""
        al = self._state
        if al == OP_STATE:
            vals = self._rx.unpack_from(frame, self._out_off)  # type: ignore[union-attr]
            for name, val in zip(self._rx_attrs, vals):
                setattr(self, name, val)
            self._missed = -1  # fresh outputs this cycle
            self._tx.pack_into(frame, self._in_off, *self._tx_get(self))  # type: ignore[union-attr,misc]
            return 3
        if al & 0x0F == SAFEOP_STATE:  # with or without the error flag
            self._tx.pack_into(frame, self._in_off, *self._tx_get(self))  # type: ignore[union-attr,misc]
            return 1
        return 0

    def _tick(self) -> None:
        """One drive cycle at the sync event (runs every bus cycle, frame or not)."""
        if self._missed < 0 and self._state == OP_STATE:
            self._sync(self.controlword, self.target_position)
        else:
            self._tick_general(self.controlword)

    def _sync(self, cw: int, target: int) -> None:
        """Fresh outputs (controlword, target) from a frame in OP, then the drive cycle."""
        self.controlword = cw
        self.target_position = target
        if self.drive_state is _OE and cw & 0x8F == 0x0F and not self._pending_fault and self.mode == _CSP:
            # the cyclic case: enabled, following the target
            self._missed = 0
            self._prev_cw = cw
            self.last_transition = None
            self._follow(self.servo.track(float(target)))
        else:
            self._missed = -1
            self._tick_general(cw)

    def _follow(self, saturated: bool) -> None:
        """Following-error monitor (0x6065 window, 0x6066 cycles) and the inputs, in Operation enabled."""
        servo = self.servo
        enc = _floor(servo.x)
        fe = servo.demand - enc
        sw = self._sw_base
        if self.mode == _CSP:
            sw |= SW_FOLLOWS_COMMAND
        window = self.following_error_window
        if fe > window or -fe > window:
            sw |= SW_FOLLOWING_ERROR
            self._fe_cycles += 1
            if self._fe_cycles > self.following_error_timeout:
                self._pending_fault = 0x8611
        else:
            self._fe_cycles = 0
        self.statusword = sw | SW_INTERNAL_LIMIT if saturated else sw
        v = round(servo.v)
        fe_i = round(fe)
        # _publish's in-range case, inline: this runs for every drive every cycle
        if -_HALF32 <= enc < _HALF32 and -_HALF32 <= v < _HALF32 and -_HALF32 <= fe_i < _HALF32:
            self.position_actual = enc
            self.velocity_actual = v
            self.following_error_actual = fe_i
        else:
            self._publish(self.statusword, enc, fe)

    def _publish(self, sw: int, enc: int, fe: float) -> None:
        self.statusword = sw
        v = round(self.servo.v)
        fe_i = round(fe)
        if -_HALF32 <= enc < _HALF32 and -_HALF32 <= v < _HALF32 and -_HALF32 <= fe_i < _HALF32:
            self.position_actual, self.velocity_actual, self.following_error_actual = enc, v, fe_i
        else:
            self.position_actual, self.velocity_actual, self.following_error_actual = (
                _wrap32(enc),
                _wrap32(v),
                _wrap32(fe_i),
            )

    def _tick_general(self, cw: int) -> None:
        # The process data watchdog runs while the ESC is in OP or the motor is powered; without
        # fresh outputs the drive keeps the last controlword and target it latched.
        ds = self.drive_state
        if self._state == OP_STATE or ds is _OE or ds is State.QUICK_STOP_ACTIVE or ds is State.FAULT_REACTION_ACTIVE:
            self._missed += 1
            if self._missed == self._watchdog:
                if self._state == OP_STATE:
                    self._refuse(0x001B)
                    self._state = SAFEOP_STATE | STATE_ERROR
                self._pending_fault = self._pending_fault or 0x8130
        else:
            self._missed = 0
        command = decode_controlword(cw, self._prev_cw)
        self._prev_cw = cw
        servo = self.servo
        fault = self._pending_fault != 0 and ds is not State.FAULT
        new, t = step(
            ds,
            command,
            fault=fault,
            qs_option=self.quick_stop_option,
            at_rest=servo.at_rest,
            reaction_done=servo.at_rest,
        )
        if t == 13:
            self.error_code = self._pending_fault
            self._pending_fault = 0
            servo.load_a = 0.0  # an injected push ends once the drive gives way
        elif t == 15:
            self.error_code = 0
            self._fe_cycles = 0
        elif t == 4 or t == 16:
            servo.align_demand()  # on enable the demand is the actual position
        self.drive_state = new
        self.last_transition = t
        if t is not None:
            self._sw_base = encode_statusword(new) | SW_REMOTE
        if new is _OE:
            if self.mode == _CSP:
                saturated = servo.track(float(self.target_position) if t is None else servo.demand)
            else:
                saturated = servo.ramp(self.quick_stop_deceleration)
            self._follow(saturated)
            return
        saturated = False
        if new is State.QUICK_STOP_ACTIVE:
            qs = self.quick_stop_option
            decel = (
                self.profile_deceleration
                if qs in (1, 5)
                else self.quick_stop_deceleration
                if qs in (2, 6)
                else servo.accel_limit
            )
            saturated = servo.ramp(decel)
        elif new is State.FAULT_REACTION_ACTIVE:
            saturated = servo.ramp(self.quick_stop_deceleration)
        else:
            servo.coast()
        enc = _floor(servo.x)
        self._publish(self._sw_base | SW_INTERNAL_LIMIT if saturated else self._sw_base, enc, servo.demand - enc)


class SimMaster:
    """The simulated EtherCAT master and its segment; the API is the subset of pysoem.Master we use."""

    def __init__(self, names: Sequence[str], params: Sequence[DriveParams], cycle_t: float) -> None:
        if len(names) != len(params):
            raise ValueError(f"{len(names)} slave names for {len(params)} drive parameter sets")
        if not (math.isfinite(cycle_t) and cycle_t > 0):
            raise ValueError(f"bus cycle must be a positive number of seconds, got {cycle_t!r}")
        k = len(names)
        # the drives' stores, one after the other, with a numpy view of each for `csp_cycle`
        self._fs = array("d", bytes(8 * DRIVE_F * k))
        self._is = array("q", bytes(8 * DRIVE_I * k))
        self._fs_np = np.frombuffer(self._fs, dtype=np.float64)
        self._is_np = np.frombuffer(self._is, dtype=np.int64)
        fs, ist = memoryview(self._fs), memoryview(self._is)
        self._segment = [
            SimSlave(i, n, p, cycle_t, fs[DRIVE_F * i : DRIVE_F * (i + 1)], ist[DRIVE_I * i : DRIVE_I * (i + 1)])
            for i, (n, p) in enumerate(zip(names, params))
        ]
        self.slaves: list[SimSlave] = []
        self.state = INIT_STATE
        self._iomap = bytearray()
        self._frame = bytearray()
        self._out_size = 0
        self._opened = False
        self._corrupt: set[int] = set()  # simulation only: slaves whose incoming link corrupts frames
        self._last_wkc = EC_NOFRAME
        self.cycle = 0  # bus cycles exchanged
        # every slave mapped CSP_RX / CSP_TX in slave order: the frame is one struct each way
        self._csp: list[SimSlave] | None = None
        self._csp_rx: struct.Struct | None = None
        self._csp_tx: struct.Struct | None = None
        self._io: np.ndarray | None = None  # the IO map as uint8, for csp_cycle

    # --- pysoem master API -----------------------------------------------------------------------

    def open(self, ifname: str) -> None:
        self._opened = True

    def close(self) -> None:
        self._opened = False

    def config_init(self, usetable: bool = False) -> int:
        if not self._opened:
            raise RuntimeError("config_init before open")
        self.slaves = list(self._segment)
        for s in self.slaves:
            s.state = INIT_STATE | STATE_ACK
            s.write_state()
            s.state = PREOP_STATE
            s.write_state()
        return len(self.slaves)

    def config_map(self) -> int:
        """Run each slave's config_func (PDO mapping, in PRE-OP), lay out the IO map, request SAFE-OP."""
        for s in self.slaves:
            if s.config_func is not None:
                s.config_func(s.pos)
        off = 0
        for s in self.slaves:
            s._out_off = off
            off += s._rx_size()
            s._out_end = off
        self._out_size = off
        for s in self.slaves:
            s._in_off = off
            off += s._tx_size()
            s._in_end = off
        self._iomap = bytearray(off)
        self._frame = bytearray(off)
        for s in self.slaves:
            s._master = self
            s.state = SAFEOP_STATE
            s.write_state()
        self._plan_frame()
        return off

    def write_state(self) -> None:
        for s in self.slaves:
            s.state = self.state
            s.write_state()

    def read_state(self) -> int:
        return min((s.state for s in self.slaves), default=NONE_STATE)

    def state_check(self, expected_state: int, timeout: int = 50000) -> int:
        # state changes take effect at once here, so there is nothing to wait for
        return self.read_state()

    @property
    def expected_wkc(self) -> int:
        return 3 * len(self.slaves)

    def send_processdata(self) -> None:
        if self._csp is None or self._corrupt:
            self._send_frame()
            return
        left = csp_cycle(self._io, self._out_size, self._fs_np, self._is_np)
        if left >= 0:  # every drive followed its target
            if left:
                for s in self._csp:
                    if s._si[PUBLISH]:
                        s._si[PUBLISH] = 0
                        servo = s.servo
                        enc = _floor(servo.x)
                        s._publish(s.statusword, enc, servo.demand - enc)
            self.cycle += 1
            self._last_wkc = 3 * len(self._csp)
            return
        # The frame of a CSP segment, one struct each way, straight over the IO map: with no
        # corruption the frame returns whole, so the copy `_send_frame` works on would be the IO map.
        iomap = self._iomap
        rx = self._csp_rx.unpack_from(iomap)  # type: ignore[union-attr]
        tx: list[int] = []
        wkc = 0
        keep = None
        get = _CSP_TX_GET
        for s, cw, target in zip(self._csp, rx[0::2], rx[1::2]):
            al = s._state
            # drives are independent: each one's sync may follow its datagram at once
            if al == OP_STATE:
                tx += get(s)
                wkc += 3
                s._sync(cw, target)
                continue
            if al & 0x0F == SAFEOP_STATE:
                tx += get(s)
                wkc += 1
            else:  # no PDO exchange: its input image stays as it was
                tx += _NO_INPUTS
                keep = (keep or []) + [(s._in_off, iomap[s._in_off : s._in_end])]
            s._tick()
        self._csp_tx.pack_into(iomap, self._out_size, *tx)  # type: ignore[union-attr]
        if keep:
            for off, data in keep:
                iomap[off : off + len(data)] = data
        self.cycle += 1
        self._last_wkc = wkc

    def _send_frame(self) -> None:
        """One frame through the segment, slave by slave: any mapping, any link fault."""
        frame = self._frame
        frame[:] = self._iomap
        wkc = 0
        corrupt = min(self._corrupt) if self._corrupt else None
        for s in self.slaves:
            if corrupt is not None and s.pos >= corrupt:
                s.rx_error_count += 1
            else:
                wkc += s._datagram(frame)
        for s in self.slaves:
            s._tick()
        self.cycle += 1
        if corrupt is None:
            self._iomap[self._out_size :] = memoryview(frame)[self._out_size :]
            self._last_wkc = wkc
        else:
            self._last_wkc = EC_NOFRAME

    def _plan_frame(self) -> None:
        """Use the one-struct frame when every slave is mapped CSP_RX / CSP_TX, laid out in slave order."""
        n = len(self.slaves)
        ok = n > 0 and self._out_size == n * OUT_SIZE and len(self._iomap) == n * (OUT_SIZE + IN_SIZE)
        ok = ok and all(
            s._csp_pdo and s._out_off == i * OUT_SIZE and s._in_off == self._out_size + i * IN_SIZE
            for i, s in enumerate(self.slaves)
        )
        self._csp = list(self.slaves) if ok else None
        self._csp_rx = struct.Struct("<" + "Hi" * n) if ok else None
        self._csp_tx = struct.Struct("<" + "Hiii" * n) if ok else None
        self._io = np.frombuffer(self._iomap, dtype=np.uint8) if ok else None

    def receive_processdata(self, timeout: int = 2000) -> int:
        return self._last_wkc

    # --- simulation only: the process image, the fault injector's hooks, the initial positions ----

    def state_key(self) -> tuple:
        """The whole state of the segment but its cycle count, comparable with ==. A cycle is a pure
        function of this state, so a cycle that leaves it unchanged is repeated exactly by every
        later cycle with the same outputs: see `advance`."""
        return (
            tuple(s._key() for s in self.slaves),
            bytes(self._iomap),
            self.state,
            frozenset(self._corrupt),
            self._last_wkc,
        )

    def advance(self, n: int) -> None:
        """n more cycles of a segment whose last cycle left `state_key` unchanged, with the same
        outputs: each of them would repeat it exactly (the drives at rest receive the same process
        data, their watchdogs stay where they are), so only the cycle count moves. The caller
        vouches for that condition (the drive bus checks it); it saves the simulated drives'
        work, never changes what they do."""
        self.cycle += n

    def process_image(self) -> tuple[memoryview, memoryview] | None:
        """The IO map's output and input areas when every slave is mapped CSP_RX / CSP_TX in slave
        order (else None), so that a caller packs all outputs and unpacks all inputs in one go.
        Valid until the next `config_map`."""
        if self._csp is None:
            return None
        view = memoryview(self._iomap)
        return view[: self._out_size], view[self._out_size :]

    def place_axes(self, counts: Sequence[float]) -> None:
        """Put the simulated axes at these positions (counts), standing still (power-on state)."""
        for s, c in zip(self._segment, counts):
            s.servo.x = float(c)
            s.servo.v = 0.0
            s.servo.align_demand()

    def corrupt_link(self, pos: int, on: bool) -> None:
        """Corrupt every frame on the link into slave `pos` (on), or stop doing so."""
        if on:
            self._corrupt.add(pos)
        else:
            self._corrupt.discard(pos)

    def drop_out_of_op(self, pos: int) -> None:
        """Slave `pos` leaves OP for SAFE-OP with the error flag, as on a local synchronisation error.

        Its drive keeps the outputs it latched last until its watchdog trips."""
        s = self._segment[pos]
        if s._state & 0x0F == OP_STATE:
            s._state = SAFEOP_STATE | STATE_ERROR
            s.al_status = 0x001A

    def rejoin_op(self, pos: int) -> None:
        """Acknowledge slave `pos`'s error and bring it back to OP (what SOEM's check loop does)."""
        s = self._segment[pos]
        if s._state == SAFEOP_STATE | STATE_ERROR and s.al_status == 0x001A:
            s._state = OP_STATE
            s.al_status = 0

    def raise_drive_fault(self, pos: int, code: int) -> None:
        self._segment[pos]._pending_fault = code

    def push_axis(self, pos: int, accel_counts: float) -> None:
        """An external load on axis `pos`, counts/s^2 (0 removes it)."""
        self._segment[pos].servo.load_a = accel_counts
