"""What a run reports about itself: its state while it moves, its outcome, and why it stopped.

Defined here, in the motion core, because `JobRun` produces them; the worker's protocol and the
spooler carry them on. A stop's reason is typed (`StopKind`, the joint, a detail) so that callers
branch on the kind, never on the text; `str()` gives the text the report and the contract show.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class RunState(str, Enum):
    """The state of the job on the machine, as progress frames report it."""

    PROCESSING = "processing"
    PAUSED = "paused"  # feed hold reached standstill; the contract shows it as `stopped`
    STOPPING = "stopping"  # a pause, cancel or limit stop is decelerating


class RunOutcome(str, Enum):
    RUNNING = "running"
    COMPLETED = "completed"
    STOPPED = "stopped"
    CANCELED = "canceled"


class StopKind(str, Enum):
    UNREACHABLE = "unreachable"  # a pose between targets the mechanism cannot reach
    SINGULAR = "singular"  # a stretch no reasonable speed gets through (paper section 5)
    POSITION_LIMIT = "position limit"  # the path would take a joint beyond its (soft) range
    REORIENTATION = "reorientation"  # a turn at rest at a pole the other joints cannot follow
    STALLED = "stalled"  # no progress for STALL_T
    HALTED = "halted"  # from outside the motion: estop, bus fault, a time limit
    CANCELED = "canceled"


@dataclass(frozen=True, slots=True)
class StopReason:
    kind: StopKind
    detail: str  # the whole sentence, naming the move and joint where there is one
    joint: str | None = None

    def __str__(self) -> str:
        return self.detail

    @classmethod
    def position_limit(cls, joint: str) -> StopReason:
        return cls(StopKind.POSITION_LIMIT, f"position limit {joint}", joint)
