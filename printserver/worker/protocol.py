"""The small message protocol between the server and a printer's worker process.

The server never reaches into the worker: it only sends commands and receives telemetry, all of
them the frozen dataclasses below (picklable, so any multiprocessing transport carries them).
Progress frames may be dropped (oldest first) when the server is slow; every other message is
delivered in order.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from printserver.motion.run_state import RunState


class JobOutcome(str, Enum):
    """How a job left the worker; the values are the contract's job state names."""

    COMPLETED = "completed"
    STOPPED = "stopped"  # stopped by a position limit or a bus fault: motion ended early
    CANCELED = "canceled"
    ABORTED = "aborted"  # the worker could not run it (refused document, internal error)


# --- server to worker ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class StartJob:
    job_id: str
    document: bytes | str | dict[str, Any]  # a job document the server has validated: its JSON, or decoded
    # The door's plan of it (printserver.worker.plans), run when it fits where the machine stands;
    # None, or a plan that does not fit: the worker plans the document itself
    plan: str | None = None


@dataclass(frozen=True, slots=True)
class PauseJob:
    job_id: str


@dataclass(frozen=True, slots=True)
class ResumeJob:
    job_id: str


@dataclass(frozen=True, slots=True)
class CancelJob:
    job_id: str


@dataclass(frozen=True, slots=True)
class SetOverride:
    feed: float  # operator feed override, 0 to 2


@dataclass(frozen=True, slots=True)
class EmergencyStop:
    pass


@dataclass(frozen=True, slots=True)
class ResetBus:
    """Clear drive faults and re-enable the drives (after an emergency stop or a bus fault)."""


@dataclass(frozen=True, slots=True)
class Ping:
    seq: int


@dataclass(frozen=True, slots=True)
class Shutdown:
    pass


# --- worker to server ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Ready:
    printer: str
    pid: int
    joints: tuple[float, ...]  # machine position, joint units (deg / mm)
    position: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Pong:
    seq: int
    stats: dict[str, Any] = field(default_factory=dict)  # cycles, overruns, lateness_us


@dataclass(frozen=True, slots=True)
class Progress:
    job_id: str
    state: RunState
    progress: float  # 0..1 of the path length
    s: float  # mm travelled
    speed: float  # TCF speed, mm/s
    set_speed: float  # the set speed the S-curve is steering to, mm/s
    override_operator: float
    override_limiter: float
    joints: tuple[float, ...]  # commanded, deg / mm
    position: tuple[float, float, float]
    t: float  # seconds of motion since the job started


@dataclass(frozen=True, slots=True)
class JobStarted:
    job_id: str


@dataclass(frozen=True, slots=True)
class JobPaused:
    job_id: str
    reason: str | None = None  # a program stop's message; None: the operator's pause


@dataclass(frozen=True, slots=True)
class JobResumed:
    job_id: str


@dataclass(frozen=True, slots=True)
class JobEnded:
    job_id: str
    outcome: JobOutcome
    reason: str | None
    report: dict[str, Any]


@dataclass(frozen=True, slots=True)
class Standing:
    """Where the machine stands at rest, once it came to rest somewhere new: after a job, after a
    bus reset (the drives are re-enabled where they stand). The spooler's door plans from it."""

    joints: tuple[float, ...]  # joint units (deg / mm)
    position: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Event:
    """Limiter pulses, position-limit stops, bus state changes, faults."""

    kind: str  # e.g. "limiter", "position-limit", "bus", "fault", "estop"
    message: str
    job_id: str | None = None
    data: dict[str, Any] = field(default_factory=dict)


ServerCommand = StartJob | PauseJob | ResumeJob | CancelJob | SetOverride | EmergencyStop | ResetBus | Ping | Shutdown
WorkerMessage = Ready | Pong | Progress | JobStarted | JobPaused | JobResumed | JobEnded | Standing | Event
