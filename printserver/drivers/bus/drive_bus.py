"""The drive bus facade the worker and the dry run use: one CiA 402 drive per joint on EtherCAT.

Joint units (mm, deg) at this interface, encoder counts on the bus. The master behind it is the
simulated one unless a pysoem-shaped master is passed in; nothing else here knows the difference,
except that fault injection needs the simulation.

The caller's contract:
- `bring_up(q)` once; then `cycle(q_target)` every step (or `cycles(q_target, k)` for k steps
  that hold the same target).
- When `cycle` returns a feedback with `fault` set (or after `quick_stop()`), the motion is over:
  stop planning new motion. Keep calling `cycle` every step (any targets are ignored; the facade
  sends quick stop to every drive it can reach, and the drives brake by themselves) until
  `feedback.at_rest` (it stays False while frames are lost: the inputs are stale then, and the
  drives stop by their own watchdog within `watchdog_cycles` plus their ramp). The drives are then in Quick stop active, Switch on disabled or Fault; call
  `reset()` to clear faults and re-enable with the demand at the actual position, and plan the
  next motion from `feedback.q_actual`.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from enum import Enum
from typing import Any

import numpy as np

from printserver.config import ConfigError
from printserver.drivers.bus.cia402 import (
    CW_WORD,
    Command,
    Mode,
    State,
    command_towards_enabled,
    decode_statusword,
    error_text,
)
from printserver.drivers.bus.ethercat import (
    OP_STATE,
    SAFEOP_STATE,
    STATE_ACK,
    STATE_ERROR,
    DriveParams,
    SdoError,
    SimMaster,
    al_status_code_to_string,
    state_name,
)
from printserver.drivers.bus.faults import FaultInjector, FaultKind
from printserver.drivers.bus.process_image import put_targets, read_inputs
from printserver.drivers.bus.servo import ServoParams

_OUT = struct.Struct("<Hi")  # 0x6040 controlword, 0x607A target position
_IN = struct.Struct("<Hiii")  # 0x6041 statusword, 0x6064 position, 0x606C velocity, 0x60F4 following error
RX_MAPPING = (0x60400010, 0x607A0020)
TX_MAPPING = (0x60410010, 0x60640020, 0x606C0020, 0x60F40020)
_INT32_MAX = (1 << 31) - 1
_CW_ENABLE = CW_WORD[Command.ENABLE_OPERATION]
_CW_QUICK_STOP = CW_WORD[Command.QUICK_STOP]
_FAULTED = (State.FAULT, State.FAULT_REACTION_ACTIVE)
_F64 = np.dtype(np.float64)
_NO_FAULT_BIT = 0x08  # statusword bit 3: set in Fault and in Fault reaction active alone


class BusError(RuntimeError):
    """The bus cannot do what was asked; the message names the joint and the reason."""


class BusState(Enum):
    DOWN = "down"  # not brought up
    OPERATIONAL = "operational"  # drives enabled, following targets
    QUICK_STOP = "quick stop"  # quick stop commanded; drives brake by themselves
    FAULT = "fault"  # a fault stopped the motion; see the fault


@dataclass(frozen=True, slots=True)
class BusConfig:
    """The printer TOML's optional [bus] table. Lengths and speeds in joint units (mm or deg)."""

    counts_per_unit: float = 10000.0  # encoder counts per mm or per degree
    following_error_window: float = 1.0  # 0x6065
    following_error_timeout_cycles: int = 10  # 0x6066, in cycles
    watchdog_cycles: int = 10  # a drive faults when its process data stop this long
    wkc_error_limit: int = 3  # bad working counters / lost frames in a row that stop the motion
    position_gain: float = 100.0  # 1/s
    velocity_gain: float = 800.0  # 1/s
    velocity_limit: float = 2000.0  # per s: velocity loop command saturation
    accel_limit: float = 30000.0  # per s^2: torque saturation
    servo_substeps: int = 2  # servo loop runs per bus cycle
    quick_stop_option: int = 2  # 0x605A: 0 coast, 1/5 slow-down ramp, 2/6 quick stop ramp, 3/4/7/8 torque limit
    quick_stop_decel: float = 10000.0  # 0x6085, per s^2
    profile_decel: float = 5000.0  # 0x6084, per s^2 (the slow-down ramp)

    def __post_init__(self) -> None:
        positive = (
            "counts_per_unit",
            "following_error_window",
            "position_gain",
            "velocity_gain",
            "velocity_limit",
            "accel_limit",
            "quick_stop_decel",
            "profile_decel",
        )
        for name in positive:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"bus.{name}: must be a positive finite number, got {v!r}")
        for name in ("following_error_timeout_cycles", "watchdog_cycles", "wkc_error_limit", "servo_substeps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"bus.{name}: must be a whole number >= 1, got {v!r}")
        q = self.quick_stop_option
        if isinstance(q, bool) or not isinstance(q, int) or not 0 <= q <= 8:
            raise ConfigError(f"bus.quick_stop_option: must be a 0x605A option code 0..8, got {q!r}")
        if self.following_error_timeout_cycles > 0xFFFF:
            raise ConfigError("bus.following_error_timeout_cycles: 0x6066 holds at most 65535")
        if self.following_error_window * self.counts_per_unit > 0xFFFFFFFF:
            raise ConfigError("bus.following_error_window: too large for 0x6065 at this counts_per_unit")

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any]) -> BusConfig:
        """From printer.bus; unknown keys and bad values raise ConfigError naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ConfigError(f"bus: unknown key(s) {', '.join(unknown)}; known keys are {', '.join(sorted(known))}")
        return cls(**table)


@dataclass(frozen=True, slots=True)
class BusFault:
    """The first fault that stopped the motion."""

    kind: FaultKind
    joint: int | None
    joint_name: str | None
    code: int | None  # 0x603F for drive faults
    message: str
    cycle: int  # motion cycle in which the master saw it


@dataclass(slots=True)
class BusFeedback:
    q_actual: tuple[float, ...]  # drive-reported positions 0x6064, joint units
    v_actual: tuple[float, ...]  # 0x606C, joint units/s
    following_error: tuple[float, ...]  # 0x60F4, joint units
    fault: BusFault | None
    cycle: int  # motion cycle (0 = first cycle after bring_up)
    state: BusState
    at_rest: bool  # every drive reports standstill


def drive_params(config: BusConfig) -> DriveParams:
    """The simulated drive a [bus] table describes, in encoder counts."""
    cpu = config.counts_per_unit
    servo = ServoParams(
        config.position_gain,
        config.velocity_gain,
        config.velocity_limit * cpu,
        config.accel_limit * cpu,
        config.servo_substeps,
        standstill_velocity=0.01 * cpu,
    )
    return DriveParams(servo, config.watchdog_cycles)


class DriveBus:
    """One drive per joint. See the module docstring for what the caller does after a fault."""

    def __init__(
        self,
        joint_names: Sequence[str],
        step_t: float,
        config: BusConfig,
        injector: FaultInjector | None = None,
        master: Any = None,
    ) -> None:
        names = tuple(joint_names)
        if not names:
            raise BusError("a drive bus needs at least one joint")
        if not (isinstance(step_t, (int, float)) and math.isfinite(step_t) and step_t > 0):
            raise BusError(f"bus cycle step must be a positive number of seconds, got {step_t!r}")
        self.joint_names = names
        self.step_t = float(step_t)
        self.config = config
        cpu = config.counts_per_unit
        self._cpu = cpu
        self._inv_cpu = 1.0 / cpu
        if master is None:
            master = SimMaster(names, [drive_params(config)] * len(names), step_t)
        elif injector is not None:
            raise BusError("fault injection needs the simulated master")
        self._master = master
        self._injector = injector
        if injector is not None:
            injector.bind(names, step_t)
        self._standstill = 0.01 * cpu
        self.state = BusState.DOWN
        self.fault: BusFault | None = None
        self._peak = np.zeros(len(names), dtype=np.int64)  # counts
        self._cycle = 0
        self._bad = 0
        n = len(names)
        self._targets = [0] * n  # counts
        self._last_inputs: tuple[int, ...] = ()  # see `_inputs`
        self._inputs_unread = False  # the image holds inputs newer than _last_inputs
        self._outputs = [0] * (2 * n)  # _OUT of every drive, one after the other
        self._out_all = struct.Struct("<" + "Hi" * n)
        self._in_all = struct.Struct("<" + "Hiii" * n)
        self._image: tuple[memoryview, memoryview] | None = None
        # with an image: its two areas as uint8 arrays, and the scratch of process_image's calls
        self._out_np = self._in_np = np.zeros(0, dtype=np.uint8)
        self._counts = np.zeros(n, dtype=np.int64)
        self._scaled = np.zeros((3, n))  # positions, velocities, following errors: one tolist, three rows
        self._enable_cws = [_CW_ENABLE] * n
        self._quick_stop_cws = [_CW_QUICK_STOP] * n
        self._rx_errors_before: list[int] = []

    # --- bring-up ------------------------------------------------------------------------------

    def bring_up(self, q_actual: Sequence[float]) -> None:
        """INIT -> PRE-OP (map PDOs, set parameters) -> SAFE-OP -> OP, then enable every drive."""
        if self.state is not BusState.DOWN:
            raise BusError(f"bring_up: the bus is already up ({self.state.value})")
        counts = self._to_counts(q_actual, "bring_up")
        m = self._master
        if isinstance(m, SimMaster):
            m.place_axes(counts)
        m.open("sim")
        n = m.config_init()
        if n != len(self.joint_names):
            raise BusError(f"bring_up: found {n} slaves for {len(self.joint_names)} joints")
        for s in m.slaves:
            s.config_func = self._configure
        m.config_map()
        self._require_state(SAFEOP_STATE)
        # the simulated master hands over its whole IO map (one datagram, as SOEM lays it out)
        image = getattr(m, "process_image", None)
        self._image = image() if image is not None else None
        if self._image is not None:
            self._out_np, self._in_np = (np.frombuffer(area, dtype=np.uint8) for area in self._image)
        self._exchange()  # SAFE-OP: inputs valid, read the actual positions
        self._targets = list(self._inputs[1::4])
        self._put([CW_WORD[Command.DISABLE_VOLTAGE]] * n, self._targets)
        m.state = OP_STATE
        m.write_state()
        self._require_state(OP_STATE)
        for i, s in enumerate(m.slaves):
            (mode,) = struct.unpack("<b", s.sdo_read(0x6061, 0))
            if mode != Mode.CYCLIC_SYNC_POSITION:
                raise BusError(f"bring_up: {self.joint_names[i]} reports mode {mode} in 0x6061, not CSP 8")
        self._enable("bring_up")

    def _configure(self, pos: int) -> None:
        """config_func, run in PRE-OP: PDO mapping and the drive parameters, by SDO."""
        c, cpu = self.config, self._cpu
        s = self._master.slaves[pos]
        name = self.joint_names[pos]
        try:
            for index, entries in ((0x1600, RX_MAPPING), (0x1A00, TX_MAPPING)):
                s.sdo_write(index, 0, b"\x00")
                for sub, e in enumerate(entries, 1):
                    s.sdo_write(index, sub, struct.pack("<I", e))
                s.sdo_write(index, 0, struct.pack("<B", len(entries)))
            s.sdo_write(0x6060, 0, struct.pack("<b", Mode.CYCLIC_SYNC_POSITION))
            s.sdo_write(0x6065, 0, struct.pack("<I", round(c.following_error_window * cpu)))
            s.sdo_write(0x6066, 0, struct.pack("<H", c.following_error_timeout_cycles))
            s.sdo_write(0x605A, 0, struct.pack("<h", c.quick_stop_option))
            s.sdo_write(0x6085, 0, struct.pack("<I", min(0xFFFFFFFF, round(c.quick_stop_decel * cpu))))
            s.sdo_write(0x6084, 0, struct.pack("<I", min(0xFFFFFFFF, round(c.profile_decel * cpu))))
        except SdoError as e:
            raise BusError(f"configuring {name} in PRE-OP: {e}") from None

    def _require_state(self, wanted: int) -> None:
        m = self._master
        m.state_check(wanted, 50000)
        bad = [
            f"{self.joint_names[i]} in {state_name(s.state)} ({al_status_code_to_string(s.al_status)})"
            for i, s in enumerate(m.slaves)
            if s.state != wanted
        ]
        if bad:
            raise BusError(f"slaves did not reach {state_name(wanted)}: {'; '.join(bad)}")

    def _enable(self, what: str) -> None:
        """CiA 402 enabling, one transition per cycle, target = actual position throughout."""
        m = self._master
        cws = [0] * len(self.joint_names)
        for _ in range(16):
            wkc = self._exchange()
            if wkc != m.expected_wkc:
                lost = " (no frame came back)" if wkc < 0 else ""
                raise BusError(f"{what}: working counter {wkc}, expected {m.expected_wkc}{lost}")
            done = True
            inputs = self._inputs
            for i in range(len(cws)):
                state = decode_statusword(inputs[4 * i])
                if state is not State.OPERATION_ENABLED:
                    done = False
                    self._targets[i] = inputs[4 * i + 1]
                cws[i] = command_towards_enabled(state, cws[i])
            self._put(cws, self._targets)
            if done:
                break
        else:
            states = [decode_statusword(sw) for sw in self._inputs[0::4]]
            stuck = [
                f"{self.joint_names[i]} in {st.value}"
                + (f" (error 0x{self._read_error(i):04X})" if st in _FAULTED else "")
                for i, st in enumerate(states)
                if st is not State.OPERATION_ENABLED
            ]
            raise BusError(f"{what}: drives not enabled after 16 cycles: {'; '.join(stuck)}")
        self.state = BusState.OPERATIONAL
        self.fault = None
        self._bad = 0

    # --- cyclic --------------------------------------------------------------------------------

    def cycle(self, q_target: Sequence[float]) -> BusFeedback:
        """One bus cycle: write targets (joint units), exchange the frame, read back."""
        state = self.state
        image = self._image
        if (
            state is BusState.OPERATIONAL
            and image is not None
            and type(q_target) is np.ndarray
            and q_target.ndim == 1
            and q_target.dtype == _F64
            and not put_targets(q_target, self._cpu, _CW_ENABLE, self._out_np, self._counts)
        ):
            self._targets = self._counts.tolist()
        elif state is BusState.OPERATIONAL:
            q = q_target.tolist() if isinstance(q_target, np.ndarray) else q_target
            if len(q) != len(self.joint_names):
                raise BusError(f"cycle: {len(q)} targets for {len(self.joint_names)} joints")
            cpu = self._cpu
            try:
                counts = [round(x * cpu) for x in q]  # refuses NaN and infinities too
            except (TypeError, ValueError, OverflowError):
                counts = None
            # strictly inside, the unrounded targets are within +-_INT32_MAX; at the edge decide exactly
            if counts is None or min(counts) <= -_INT32_MAX or max(counts) >= _INT32_MAX:
                self._check_targets(q)
            self._targets = counts
            self._put(self._enable_cws, counts)
        elif state is BusState.DOWN:
            raise BusError("cycle: the bus is not brought up")
        else:
            self._put(self._quick_stop_cws, self._targets)
        m = self._master
        if self._injector is not None:
            self._injector.apply(self._cycle, m)
        wkc = self._exchange()
        k = self._cycle
        if wkc == m.expected_wkc:
            self._bad = 0
        else:
            # bounded: a count past the limit tells nothing more, and a stopped bus whose count
            # stands still repeats its cycles exactly (see `cycles`)
            self._bad = min(self._bad + 1, self.config.wkc_error_limit)
            if self._bad == 1:
                self._rx_errors_before = self._link_errors()
            if self._bad >= self.config.wkc_error_limit and self.fault is None:
                self._stop(self._diagnose_link(wkc, k))
        inv, st, peak = self._inv_cpu, self._standstill, self._peak
        if image is not None:  # the image holds the inputs _exchange left unread
            faulted, at_rest = read_inputs(self._in_np, inv, st, peak, self._scaled)
            if faulted >= 0 and self.fault is None:
                self._stop(self._drive_fault(faulted, k))
            self._cycle = k + 1
            q, v, f = self._scaled.tolist()
            return BusFeedback(
                tuple(q),
                tuple(v),
                tuple(f),
                self.fault,
                k,
                self.state,
                at_rest == 1,
            )
        inputs = self._last_inputs  # without an image nothing is left unread
        if self.fault is None:
            for i, sw in enumerate(inputs[0::4]):
                if sw & _NO_FAULT_BIT and (sw & 0x0F == 0x08 or sw & 0x4F == 0x0F):  # Fault, Fault reaction active
                    self._stop(self._drive_fault(i, k))
                    break
        v = inputs[2::4]
        f = inputs[3::4]
        for i, e in enumerate(f):
            if e < 0:
                e = -e
            if e > peak[i]:
                peak[i] = e
        self._cycle = k + 1
        return BusFeedback(
            tuple([x * inv for x in inputs[1::4]]),
            tuple([x * inv for x in v]),
            tuple([x * inv for x in f]),
            self.fault,
            k,
            self.state,
            -st < min(v) and max(v) < st,
        )

    def cycles(self, q_target: Sequence[float], k: int) -> tuple[int, BusFeedback]:
        """Up to k cycles holding q_target: the drives, counters and feedback of as many calls of
        `cycle(q_target)`, with the number made and the last feedback. It ends early after a cycle
        that changed the bus state, so that the caller sees each change with its own cycle.

        When a simulated segment's cycle repeats itself exactly (drives at rest, no fault
        injection), the cycles left are not computed one by one: see `SimMaster.advance`."""
        state = self.state
        m = self._master
        # One probe per call, around its first cycle: probing every cycle would cost as much as
        # the cycles while the drives settle, and a repeating cycle is found a call later at worst.
        probe = k > 1 and self._injector is None and isinstance(m, SimMaster)
        before = self._key() if probe else None
        fb = self.cycle(q_target)
        done = 1
        if probe and self._key() == before:
            rest = k - done
            m.advance(rest)
            self._cycle += rest
            fb.cycle += rest
            return k, fb
        while done < k and fb.state is state:
            fb = self.cycle(q_target)
            done += 1
        return done, fb

    def _key(self) -> tuple:
        """The bus's state and its segment's but the cycle counts, comparable with ==."""
        return (
            self.state,
            self.fault,
            self._bad,
            tuple(self._peak.tolist()),
            self._inputs,
            tuple(self._targets),  # the outputs are in the master's IO map
            self._master.state_key(),
        )

    def _check_targets(self, q: Sequence[Any]) -> None:
        """BusError naming the first target the encoder cannot count (|target| > _INT32_MAX counts)."""
        for i, x in enumerate(q):
            try:
                c = x * self._cpu
                ok = -_INT32_MAX <= c <= _INT32_MAX  # also refuses NaN
            except TypeError:
                ok = False
            if not ok:
                raise BusError(f"cycle: target {x!r} for {self.joint_names[i]} is not a position the encoder can count")
        try:
            [round(x * self._cpu) for x in q]
        except (TypeError, ValueError, OverflowError) as e:
            raise BusError(f"cycle: targets {list(q)!r} do not round to encoder counts: {e}") from None

    @property
    def peak_following_error(self) -> tuple[float, ...]:
        """Largest |following error| per joint since bring_up or `restart_peak`, joint units."""
        inv = self._inv_cpu
        return tuple(p * inv for p in self._peak.tolist())

    def restart_peak(self) -> None:
        """`peak_following_error` from the next cycle on (a job's, from its first step)."""
        self._peak[:] = 0

    def quick_stop(self) -> None:
        """Quick stop to every drive from the next cycle on (estop); they brake per 0x605A."""
        if self.state is BusState.OPERATIONAL:
            self.state = BusState.QUICK_STOP

    def reset(self) -> None:
        """Acknowledge slave errors, bring them back to OP, fault reset (rising edge), re-enable."""
        if self.state is BusState.DOWN:
            raise BusError("reset: the bus is not brought up")
        m = self._master
        for s in m.slaves:
            if s.state & STATE_ERROR or s.state != OP_STATE:
                s.state = (s.state & 0x0F) | STATE_ACK
                s.write_state()
                for wanted in (SAFEOP_STATE, OP_STATE):
                    if s.state < wanted:
                        s.state = wanted
                        s.write_state()
        self._require_state(OP_STATE)
        self._enable("reset")

    # --- internals -----------------------------------------------------------------------------

    @property
    def _inputs(self) -> tuple[int, ...]:
        """The inputs of the last exchange whose frame came back (of the first, if none did): _IN
        of every drive, one after the other. With a process image they are unpacked from it only
        when asked for, as `cycle` reads the image itself; the same as unpacking it at the exchange,
        as the master writes the image's input area with a returned frame alone."""
        if self._inputs_unread:
            self._inputs_unread = False
            self._last_inputs = self._in_all.unpack_from(self._image[1])  # type: ignore[index]
        return self._last_inputs

    def _exchange(self) -> int:
        m = self._master
        m.send_processdata()
        wkc = m.receive_processdata(2000)
        if wkc >= 0 or not self._last_inputs:
            if self._image is not None:
                self._inputs_unread = True
            else:
                self._last_inputs = tuple(x for s in m.slaves for x in _IN.unpack(s.input))
        return wkc

    def _put(self, cws: Sequence[int], targets: Sequence[int]) -> None:
        """The outputs of every drive: controlword and target position (counts)."""
        out = self._outputs
        out[0::2] = cws
        out[1::2] = targets
        image = self._image
        if image is not None:
            self._out_all.pack_into(image[0], 0, *out)
        else:
            for i, s in enumerate(self._master.slaves):
                s.output = _OUT.pack(out[2 * i], out[2 * i + 1])

    def _stop(self, fault: BusFault) -> None:
        self.fault = fault
        self.state = BusState.FAULT

    def _read_error(self, i: int) -> int:
        try:
            return struct.unpack("<H", self._master.slaves[i].sdo_read(0x603F, 0))[0]
        except SdoError:
            return 0

    def _drive_fault(self, i: int, k: int) -> BusFault:
        code = self._read_error(i)
        name = self.joint_names[i]
        kind = (
            FaultKind.FOLLOWING_ERROR
            if code == 0x8611
            else FaultKind.WATCHDOG
            if code == 0x8130
            else FaultKind.DRIVE_FAULT
        )
        return BusFault(kind, i, name, code, f"drive fault 0x{code:04X} ({error_text(code)}) on {name}", k)

    def _diagnose_link(self, wkc: int, k: int) -> BusFault:
        """Name the slave behind a bad working counter (AL states) or lost frames (RX error counters)."""
        m, n = self._master, self._bad
        if wkc < 0:
            # ESC register 0x0300: the first slave whose RX errors grew sits behind the bad link
            grew = [i for i, (a, b) in enumerate(zip(self._link_errors(), self._rx_errors_before)) if a > b]
            j = grew[0] if grew else None
            where = f" (CRC errors on the link into {self.joint_names[j]})" if j is not None else ""
            return BusFault(
                FaultKind.FRAME_LOSS,
                j,
                None if j is None else self.joint_names[j],
                None,
                f"lost frames: {n} cycles in a row{where}",
                k,
            )
        m.read_state()
        out = [i for i, s in enumerate(m.slaves) if s.state != OP_STATE]
        j = out[0] if out else None
        where = ""
        if out:
            where = (
                " ("
                + "; ".join(
                    f"{self.joint_names[i]} in {state_name(m.slaves[i].state)}: "
                    f"{al_status_code_to_string(m.slaves[i].al_status)}"
                    for i in out
                )
                + ")"
            )
        return BusFault(
            FaultKind.WKC,
            j,
            None if j is None else self.joint_names[j],
            None,
            f"working counter mismatch: {n} cycles in a row{where}",
            k,
        )

    def _link_errors(self) -> list[int]:
        # with pysoem this is an FPRD of ESC register 0x0300 per slave
        return [s.rx_error_count for s in self._master.slaves]

    def _to_counts(self, q: Sequence[float], what: str) -> list[float]:
        if len(q) != len(self.joint_names):
            raise BusError(f"{what}: {len(q)} positions for {len(self.joint_names)} joints")
        out = []
        for name, v in zip(self.joint_names, q):
            try:
                c = float(v) * self._cpu
            except (TypeError, ValueError):
                c = math.nan
            if not -_INT32_MAX <= c <= _INT32_MAX:
                raise BusError(f"{what}: position {v!r} of {name} is not a position the encoder can count")
            out.append(c)
        return out
