"""The wire contract, defined once: the job states and their lifecycle, the resources (job,
printer, report, history), the websocket frames and messages, and the job document's schema.

Every layer uses these: the store keeps `JobState`, the spooler returns the resources and
publishes the frames (validated models, not dicts), the routers serve them and OpenAPI describes
them, frames included. The Python client keeps its own copy of `JobState` (it ships alone);
a test holds the two equal.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    GetPydanticSchema,
    SerializerFunctionWrapHandler,
    TypeAdapter,
    model_serializer,
)

from printserver.config import CartesianLimits, GcodeConfig

# --- job states and their lifecycle -------------------------------------------------------------


class JobState(str, Enum):
    """The contract's job states, IPP's names."""

    PENDING = "pending"
    HELD = "held"
    PROCESSING = "processing"
    STOPPED = "stopped"  # paused, or stopped by a limit or a fault while the operator decides
    COMPLETED = "completed"
    CANCELED = "canceled"
    ABORTED = "aborted"

    @property
    def ended(self) -> bool:
        return self in ENDED_STATES


ENDED_STATES = frozenset({JobState.COMPLETED, JobState.CANCELED, JobState.ABORTED})
# On the machine (or was, when the server died): these are what a restart has to deal with.
ACTIVE_STATES = frozenset({JobState.PROCESSING, JobState.STOPPED})
# What a submission makes: held when the document or the request says so.
INITIAL_STATES = frozenset({JobState.PENDING, JobState.HELD})


class Trigger(str, Enum):
    """What moves a job from one state to the next."""

    # The operator's job operations (`POST /jobs/{id}/{op}`). On a job its worker holds, the
    # spooler asks the worker and the state changes when the worker's report comes back.
    HOLD = "hold"
    RELEASE = "release"
    CANCEL = "cancel"
    PAUSE = "pause"
    RESUME = "resume"
    # The spooler: the printer is free and running, its next pending job goes to the machine.
    START = "start"
    # What happened to the job on the machine: the worker's reports, the operator's emergency
    # stop (STOPPED), a worker that died or a server that stopped or restarted (ABORTED).
    PAUSED = "paused"
    RESUMED = "resumed"
    COMPLETED = "completed"
    CANCELED = "canceled"
    STOPPED = "stopped"
    ABORTED = "aborted"


@dataclass(frozen=True, slots=True)
class Transition:
    source: JobState
    trigger: Trigger
    target: JobState


S = JobState
T = Trigger
# Every state change a job can make. A report from the machine may overtake the operator's
# emergency stop (the job completed as the stop came in), so the machine's reports are legal from
# both states on the machine.
TRANSITIONS: tuple[Transition, ...] = (
    Transition(S.PENDING, T.HOLD, S.HELD),
    Transition(S.HELD, T.RELEASE, S.PENDING),
    Transition(S.PENDING, T.CANCEL, S.CANCELED),
    Transition(S.HELD, T.CANCEL, S.CANCELED),
    Transition(S.PROCESSING, T.CANCEL, S.CANCELED),
    Transition(S.STOPPED, T.CANCEL, S.CANCELED),
    Transition(S.PROCESSING, T.PAUSE, S.STOPPED),
    Transition(S.STOPPED, T.RESUME, S.PROCESSING),
    Transition(S.PENDING, T.START, S.PROCESSING),
    *(
        Transition(src, trig, dst)
        for src in (S.PROCESSING, S.STOPPED)
        for trig, dst in (
            (T.PAUSED, S.STOPPED),
            (T.RESUMED, S.PROCESSING),
            (T.COMPLETED, S.COMPLETED),
            (T.CANCELED, S.CANCELED),
            (T.STOPPED, S.STOPPED),
            (T.ABORTED, S.ABORTED),
        )
    ),
)
del S, T

_NEXT: dict[tuple[JobState, Trigger], JobState] = {(t.source, t.trigger): t.target for t in TRANSITIONS}


def next_state(state: JobState, trigger: Trigger) -> JobState | None:
    """The state `trigger` takes a job in `state` to; None when it is not allowed there."""
    return _NEXT.get((state, trigger))


# --- the resources ------------------------------------------------------------------------------


class _Resource(BaseModel):
    # JSON has no NaN: a resource holding one could not be sent.
    model_config = ConfigDict(allow_inf_nan=False)


class _Stored(_Resource):
    """A part of the report: sent as it was made, so an extension field the run did not fill in
    (the bus of a run without one, the timing of a dry run) is left out rather than sent as null."""

    model_config = ConfigDict(extra="allow")

    @model_serializer(mode="wrap")
    def _as_made(self, handler: SerializerFunctionWrapHandler):  # no return type: the schema stays the model's
        data = handler(self)
        return {k: v for k, v in data.items() if k in self.model_fields_set or k in (self.model_extra or {})}


class Violations(_Resource):
    position: int
    velocity: int
    acceleration: int


class JointReport(_Stored):
    """One joint in the report: commanded extremes and peaks against its limits (deg or mm)."""

    name: str
    min: float
    max: float
    peak_velocity: float
    peak_acceleration: float
    lower: float | None
    upper: float | None
    velocity: float
    acceleration: float
    actual: float | None = Field(None, description="the drive-reported position at the end")
    peak_following_error: float | None = None


class LimiterReport(_Stored):
    pulses: int
    enabled: bool | None = None
    mode: str | None = None
    soft_buffer: float | None = None


class Report(_Stored):
    """The simulate report (contract section 3); after `limiter` our extensions. A job's report
    comes from its dry run, and from its run on the machine once it has ended."""

    completed: bool
    stop_reason: str | None = Field(description="the cause and the joint, e.g. `position limit j1`")
    duration_s: float = Field(description="s of motion")
    distance_mm: float = Field(description="path length travelled, mm")
    violations: Violations
    joints: list[JointReport]
    limiter: LimiterReport
    outcome: str | None = None
    printer: str | None = None
    steps: int | None = None
    path_length_mm: float | None = None
    bus: dict[str, Any] | None = Field(None, description="the drive bus at the end: state, fault")
    timing: dict[str, Any] | None = Field(None, description="the real-time loop's timing (`--realtime`)")


def checked_report(report: dict[str, Any]) -> dict[str, Any]:
    """`report` itself, once it has been found to be a `Report` (ValidationError when not). Reports
    are checked where they come in (from the dry-run helper, from a worker) and then kept as they
    came: a job resource carries the checked dict, so listing jobs builds no report models."""
    Report.model_validate(report)
    return report


# The job resource's report: a checked report dict, described as a `Report` in the schemas.
StoredReport = Annotated[
    dict[str, Any],
    GetPydanticSchema(get_pydantic_json_schema=lambda _schema, handler: handler(Report.__pydantic_core_schema__)),
]


class Job(_Resource):
    """The contract's job resource (times are ISO 8601, UTC)."""

    id: int
    name: str
    printer: str
    state: JobState
    state_reason: str | None
    priority: int = Field(ge=1, le=100)
    progress: float = Field(ge=0.0, le=1.0)
    submitted_at: str
    started_at: str | None
    ended_at: str | None
    report: StoredReport | None = Field(description="the simulate report (section 3.3), or null")


class Joint(_Resource):
    name: str
    lower: float | None
    upper: float | None
    velocity: float
    acceleration: float
    unit: Literal["deg", "mm"] | None = Field(
        None,
        description="deg for a revolute joint, mm for a prismatic one (its limits, speeds and "
        "positions); null when the printer's driver cannot be built from its configuration",
    )


class Override(_Resource):
    operator: float


class WorkerInfo(_Resource):
    running: bool
    pid: int | None
    stats: dict[str, Any]


PrinterState = Literal["idle", "processing", "stopped"]


class Printer(_Resource):
    """The contract's printer resource; `cartesian`, `gcode`, the joints' `unit`, `job`, `queued`
    and `worker` are our extensions."""

    name: str
    driver: str
    state: PrinterState
    state_reason: str | None
    joints: list[Joint]
    # Not required, so that documents written before these extensions still validate; the
    # server always sends them.
    cartesian: CartesianLimits | None = Field(None, description="limits of the tool control frame (TCF)")
    gcode: GcodeConfig | None = Field(None, description="how the printer's G-code programs are converted")
    home: list[float]
    position: list[float] | None
    override: Override
    job: int | None = Field(description="the job on the machine (processing or stopped)")
    queued: int = Field(description="pending jobs waiting for this printer")
    worker: WorkerInfo


class HistoryEntry(_Resource):
    id: int
    at: str
    printer: str
    job: int | None
    kind: str = Field(description="'state' for a state change, else the event kind")
    state: JobState | None
    message: str
    data: dict[str, Any] | None


class OverrideIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    feed: float = Field(ge=0.0, le=2.0, allow_inf_nan=False, description="operator feed override, 0 to 2")


class Error(BaseModel):
    """Every refusal: `detail` says why; 409 answers add the current `state`, 422 on documents
    add `where` and `errors`, a refused dry run adds its `report`."""

    model_config = ConfigDict(extra="allow")

    detail: str


# The job document of contract section 2, loosely: the server checks it itself (printserver.jobdoc)
# so that every problem is named by its place in the document.
JOB_DOCUMENT_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["name", "feed", "moves"],
    "properties": {
        "name": {"type": "string"},
        "printer": {"type": "string"},
        "feed": {"type": "number", "exclusiveMinimum": 0},
        "start": {"type": "object", "properties": {"joints": {"type": "array", "items": {"type": "number"}}}},
        "moves": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["type"],
                "properties": {"type": {"type": "string", "enum": ["line", "arc", "nurbs", "dwell"]}},
            },
        },
        "priority": {"type": "integer", "minimum": 1, "maximum": 100},
        "hold": {"type": "boolean"},
    },
}


# --- the monitor's routes: a job's path preview, G-code conversion ----------------------------


class JobPath(BaseModel):
    job: int
    printer: str
    length_d: float = Field(description="path length, mm")
    points: list[list[float]] = Field(description="[x, y, z] mm along the path, in order")
    s: list[float] = Field(description="path length at each point, mm")
    rapids: list[list[float]] = Field(
        default_factory=list,
        description="[s_begin, s_end] mm of every stretch that is a rapid: a line or curve at the "
        "printer's feed_max, which is how G-code's G0 and its corner's blend arrive (5.1, 5.3)",
    )


class ValidationState(str, Enum):
    """Where a validation (IPP's Validate-Job as a resource) stands."""

    QUEUED = "queued"  # waiting for the dry run ahead of it
    RUNNING = "running"
    DONE = "done"  # the dry run ended: `report` says whether the job completed
    REFUSED = "refused"  # the job cannot run (`detail` names the place and the reason)
    FAILED = "failed"  # the dry run itself failed (`detail`)
    CANCELED = "canceled"  # DELETE /validations/{id}, or the client of ?validate=true left
    ABANDONED = "abandoned"  # nobody asked about it for VALIDATION_IDLE_T s: stopped

    @property
    def ended(self) -> bool:
        return self not in (ValidationState.QUEUED, ValidationState.RUNNING)


class Validation(_Resource):
    """A job document's dry run that a client follows (`POST /validations`)."""

    id: str
    name: str
    printer: str
    state: ValidationState
    progress: float = Field(ge=0.0, le=1.0, description="of the path's length")
    report: StoredReport | None = Field(None, description="the simulate report, once done")
    detail: str | None = Field(None, description="why it was refused, failed or stopped")
    created_at: str
    ended_at: str | None = None


class Diagnostic(BaseModel):
    line: int
    text: str
    message: str
    severity: str = Field(description="info | warning | error")


class Converted(BaseModel):
    job: dict[str, Any] = Field(description="the job document (contract section 2)")
    diagnostics: list[Diagnostic]


# --- the websocket: what a client watches, the frames, what a client sends ---------------------

RATE_MIN, RATE_MAX = 0.1, 1000.0


class Subscription(BaseModel):
    """What a client watches; null means everything."""

    model_config = ConfigDict(extra="forbid")

    printer: list[str] | None = None
    job: int | None = Field(None, ge=1)
    rate: float | None = Field(
        None, ge=RATE_MIN, le=RATE_MAX, allow_inf_nan=False, description="progress frames per second and printer"
    )


class OverrideFrame(_Resource):
    operator: float
    limiter: float


class ProgressFrame(_Resource):
    type: Literal["progress"] = "progress"
    job: int
    printer: str
    state: JobState = Field(description="the job's state; `stopped` while paused")
    progress: float = Field(ge=0.0, le=1.0)
    s: float = Field(description="path length travelled, mm")
    speed: float = Field(description="TCF speed, mm/s")
    set_speed: float = Field(description="the set speed the S-curve steers to, mm/s")
    override: OverrideFrame
    joints: list[float] = Field(description="commanded joint positions, deg / mm")
    t: float | None = Field(None, description="s of motion since the job started")
    position: list[float] | None = Field(None, description="TCF [x, y, z], mm")
    joint_v: list[float] | None = Field(None, description="joint speeds, deg/s / mm/s")
    joint_a: list[float] | None = Field(None, description="joint accelerations, deg/s^2 / mm/s^2")


class JobFrame(_Resource):
    type: Literal["job"] = "job"
    job: Job


class PrinterFrame(_Resource):
    type: Literal["printer"] = "printer"
    printer: str
    resource: Printer


class EventFrame(_Resource):
    type: Literal["event"] = "event"
    printer: str
    job: int | None
    kind: str = Field(description="limiter, position-limit, bus, fault, estop, dry-run, ...")
    message: str
    data: dict[str, Any] | None


class SnapshotFrame(_Resource):
    type: Literal["snapshot"] = "snapshot"
    printers: list[Printer]
    jobs: list[Job] = Field(description="the jobs not yet ended")
    subscription: Subscription
    resync: bool = Field(False, description="true when frames were skipped because the client was slow")


class ValidationFrame(_Resource):
    type: Literal["validation"] = "validation"
    printer: str
    validation: Validation


class ErrorFrame(_Resource):
    type: Literal["error"] = "error"
    detail: str


Frame = Annotated[
    ProgressFrame | JobFrame | PrinterFrame | EventFrame | SnapshotFrame | ValidationFrame | ErrorFrame,
    Field(discriminator="type"),
]
FRAME: TypeAdapter[Frame] = TypeAdapter(Frame)


class SubscribeMessage(Subscription):
    type: Literal["subscribe"]
    printer: list[str] | str | None = None  # type: ignore[assignment]  # one name is allowed


class AuthMessage(BaseModel):
    model_config = ConfigDict(extra="forbid")

    type: Literal["auth"]
    token: str


ClientMessage = Annotated[SubscribeMessage | AuthMessage, Field(discriminator="type")]
CLIENT_MESSAGE: TypeAdapter[ClientMessage] = TypeAdapter(ClientMessage)
