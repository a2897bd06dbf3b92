"""A seeded, deterministic fault injector for the simulated bus, and its spec strings.

A spec is ``KIND[:JOINT]@SECONDS[xCYCLES]``: the fault starts in the bus cycle of motion time
SECONDS (cycle = round(SECONDS / step)) and lasts CYCLES cycles, or until the end without ``x``.
Kinds, and what they do on the simulated hardware:

- ``frame-loss``: every frame is corrupted on the link into JOINT's drive; it and the drives behind
  it see a bad checksum and keep their last outputs, and no frame returns to the master.
- ``wkc``: JOINT's slave leaves OP for SAFE-OP+ERROR (working counter 2 short per cycle); its
  drive keeps its last outputs. With ``xCYCLES`` it rejoins OP afterwards (the master's error
  acknowledgement).
- ``drive-fault``: JOINT's drive raises an internal fault (overcurrent, overvoltage,
  overtemperature or encoder, drawn from the seed).
- ``following-error``: an external load three times the drive's torque limit pushes JOINT's axis
  (direction drawn from the seed) until the drive's following-error monitor trips (0x8611); the
  push ends when the drive faults.

Without JOINT the joint is drawn from the seed. Same specs and seed, same faults.
"""

from __future__ import annotations

import math
import random
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum

from printserver.drivers.bus.ethercat import SimMaster


class FaultKind(str, Enum):
    FRAME_LOSS = "frame-loss"
    WKC = "wkc"
    DRIVE_FAULT = "drive-fault"
    FOLLOWING_ERROR = "following-error"
    WATCHDOG = "watchdog"  # not injectable: the consequence of process data that stopped


INJECTABLE = (FaultKind.FRAME_LOSS, FaultKind.WKC, FaultKind.DRIVE_FAULT, FaultKind.FOLLOWING_ERROR)
DRIVE_FAULT_CODES = (0x2310, 0x3210, 0x4310, 0x7305)
LOAD_FACTOR = 3.0

_SPEC = re.compile(r"^(?P<kind>[a-z-]+)(?::(?P<joint>[^@\s]+))?@(?P<t>[^x\s]+)(?:x(?P<n>\S+))?$")


class FaultSpecError(ValueError):
    """A fault spec that cannot be used; the message quotes the spec and says why."""


@dataclass(frozen=True, slots=True)
class FaultSpec:
    kind: FaultKind
    joint: str | None
    at_t: float
    cycles: int | None  # None: until the end
    text: str


@dataclass(frozen=True, slots=True)
class PlannedFault:
    """A spec resolved against a bus: joint index and name, first and end cycle, drive fault code."""

    kind: FaultKind
    joint: int
    joint_name: str
    start_cycle: int
    end_cycle: int | None
    code: int | None
    text: str


def parse_fault_spec(text: str) -> FaultSpec:
    kinds = ", ".join(k.value for k in INJECTABLE)
    m = _SPEC.match(text.strip())
    if m is None:
        raise FaultSpecError(f"fault spec {text!r}: expected KIND[:JOINT]@SECONDS[xCYCLES], e.g. 'wkc:j2@0.5'")
    try:
        kind = FaultKind(m["kind"])
    except ValueError:
        kind = None
    if kind not in INJECTABLE:
        raise FaultSpecError(f"fault spec {text!r}: unknown kind {m['kind']!r}; the kinds are {kinds}")
    try:
        at_t = float(m["t"])
    except ValueError:
        raise FaultSpecError(f"fault spec {text!r}: time {m['t']!r} is not a number of seconds") from None
    if not math.isfinite(at_t) or at_t < 0:
        raise FaultSpecError(f"fault spec {text!r}: time must be a finite number of seconds >= 0")
    cycles = None
    if m["n"] is not None:
        if not m["n"].isdigit() or int(m["n"]) < 1:
            raise FaultSpecError(f"fault spec {text!r}: duration {m['n']!r} must be a whole number of cycles >= 1")
        cycles = int(m["n"])
    return FaultSpec(kind, m["joint"], at_t, cycles, text.strip())


class FaultInjector:
    """Applies planned faults to a `SimMaster` at their bus cycles of motion time."""

    def __init__(self, specs: Sequence[str | FaultSpec], seed: int = 0) -> None:
        self.specs = tuple(parse_fault_spec(s) if isinstance(s, str) else s for s in specs)
        self.seed = seed
        self.planned: tuple[PlannedFault, ...] = ()
        self._actions: dict[int, list[Callable[[SimMaster], None]]] = {}

    def bind(self, joint_names: Sequence[str], step_t: float) -> tuple[PlannedFault, ...]:
        """Resolve the specs for this bus (joint names, cycle time); the same seed gives the same plan."""
        rng = random.Random(self.seed)
        names = list(joint_names)
        planned = []
        actions: dict[int, list[Callable[[SimMaster], None]]] = {}
        for spec in self.specs:
            if spec.joint is None:
                j = rng.randrange(len(names))
            elif spec.joint in names:
                j = names.index(spec.joint)
            else:
                raise FaultSpecError(
                    f"fault spec {spec.text!r}: no joint {spec.joint!r}; the joints are {', '.join(names)}"
                )
            start = round(spec.at_t / step_t)
            end = None if spec.cycles is None else start + spec.cycles
            code = rng.choice(DRIVE_FAULT_CODES) if spec.kind is FaultKind.DRIVE_FAULT else None
            sign = rng.choice((-1.0, 1.0))
            planned.append(PlannedFault(spec.kind, j, names[j], start, end, code, spec.text))
            on, off = _hooks(spec.kind, j, code, sign)
            actions.setdefault(start, []).append(on)
            if end is not None and off is not None:
                actions.setdefault(end, []).append(off)
        self.planned = tuple(planned)
        self._actions = actions
        return self.planned

    def apply(self, cycle: int, master: SimMaster) -> None:
        """Start and end the faults due in motion cycle `cycle`."""
        todo = self._actions.get(cycle)
        if todo:
            for act in todo:
                act(master)


def _hooks(
    kind: FaultKind, j: int, code: int | None, sign: float
) -> tuple[Callable[[SimMaster], None], Callable[[SimMaster], None] | None]:
    if kind is FaultKind.FRAME_LOSS:
        return (lambda m: m.corrupt_link(j, True)), (lambda m: m.corrupt_link(j, False))
    if kind is FaultKind.WKC:
        return (lambda m: m.drop_out_of_op(j)), (lambda m: m.rejoin_op(j))
    if kind is FaultKind.DRIVE_FAULT:
        return (lambda m: m.raise_drive_fault(j, code)), None  # type: ignore[arg-type]
    return (
        (lambda m: m.push_axis(j, sign * LOAD_FACTOR * m.slaves[j].servo.accel_limit)),
        (lambda m: m.push_axis(j, 0.0)),
    )
