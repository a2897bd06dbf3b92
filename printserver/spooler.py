"""The print spooler's service layer: every operation on jobs and printers, defined once.

The HTTP routers (and the websocket) only translate to and from these calls. The spooler owns the
queue policy of every printer and talks to each printer's worker process through its
`WorkerHandle`; the durable state lives in the `Store`, and every change is committed there before
the call returns, so what a client was told survives a crash.

Queue policy, per printer, like a print spooler (IPP names):
- pending jobs run by priority (1..100, higher first), then in submission order; `held` jobs wait
  until released;
- one job at a time is on the machine (`processing`, or `stopped` while paused or after a fault);
- a paused printer starts no new job; `[spool] confirm_between_jobs` pauses it after every job,
  so the next one waits for the operator's `resume`;
- a job stopped by a fault (a position limit, a bus fault, an emergency stop) stays `stopped` and
  the printer pauses until the operator cancels the job and resumes the printer: after a fault or
  a crash, nothing moves by itself.

At the door (a pool of helper processes, `printserver.helpers.Door`, so that no document holds the
server's interpreter) a job is parsed and planned (path, reachability: what refuses it) from where
the machine will stand when it starts (`_start_poses`: where it stands, or where the last job
queued ahead leaves it). The door's plan is kept for the job, a file of `DIR/plans`
(printserver.worker.plans: it never passes through this process), which its worker runs when it
begins where the machine really stands, or else plans the job again from there. A path
that takes a joint past its position limit is refused, queued held or accepted as the printer's
`[spool] position_limits` says (printserver.position_limits). Its full dry run then runs, on the
door's plan, in another helper process (`printserver.dry_runs`) and adds its report, and a warning
when the motion would stop early, unless the printer refuses such jobs (`[spool]
refuse_position_stops`): then the door waits for it. Every state change follows the lifecycle
table of the contract (`printserver.contract.TRANSITIONS`).

Worker callbacks arrive on reader threads and HTTP calls on request threads: one re-entrant lock
serialises every state change. Frames for live clients go through the `Broker`
(`printserver.broker`), which hands them to asyncio subscribers on the server's event loop.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from printserver.broker import Broker, PrinterChanged
from printserver.config import ConfigError, PrinterConfig
from printserver.contract import (
    EventFrame,
    HistoryEntry,
    Job,
    JobFrame,
    JobState,
    Joint,
    Override,
    OverrideFrame,
    Printer,
    ProgressFrame,
    SnapshotFrame,
    Subscription,
    Trigger,
    Validation,
    WorkerInfo,
    checked_report,
    next_state,
)
from printserver.dry_runs import DryRuns, dry_run_report
from printserver.errors import Conflict, NotFound, Refused, refused
from printserver.helpers import Door
from printserver.jobdoc import JobDoc, JobError, motion_time_floor, parse_job
from printserver.motion.run_state import RunState
from printserver.position_limits import first_crossing
from printserver.store import JobRow, PrinterRow, Store
from printserver.validations import Validations
from printserver.worker import plans
from printserver.worker import protocol as wp

if TYPE_CHECKING:
    from printserver.motion.feed_plan import FeedPlan

PROGRESS_PERSIST_T = 0.5  # s between progress writes while a job runs ...
PROGRESS_PERSIST_STEP = 0.01  # ... or this much progress, whichever comes first
DOOR_HELPERS = 2  # helper processes checking submitted documents ...
DOOR_TIMEOUT_T = 30.0  # ... s each check may take (the bound on any job within max_moves)
DOOR_WAITING = 8  # ... requests that may wait for one beyond those (then 503)
DOOR_MEMORY = 1 << 30  # ... bytes of address space each helper may use
# bytes of door plans kept in DIR/plans (a 100 000-move job's is 50 to 70 MB): past it a job's
# plan is not kept, and its dry run and its worker plan it themselves
PLAN_DIR_BYTES = 4 << 30
RESTART_REASON = "the server stopped while the job was on the machine"
LOGGED_EVENTS = frozenset({"fault", "estop", "position-limit", "signal", "dry-run"})
SHUTDOWN_REASON = "the server was shut down while the job was on the machine"
log = logging.getLogger(__name__)


# --- resources ---------------------------------------------------------------------------------


def iso(t: float | None) -> str | None:
    if t is None:
        return None
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def job_resource(job: JobRow) -> Job:
    """The contract's job resource of a stored job."""
    return Job(
        id=job.id,
        name=job.name,
        printer=job.printer,
        state=job.state,
        state_reason=job.state_reason,
        priority=job.priority,
        progress=job.progress,
        submitted_at=iso(job.submitted_at),
        started_at=iso(job.started_at),
        ended_at=iso(job.ended_at),
        report=job.report,
    )


class JobOp(Enum):
    """What the spooler has asked the worker to do with the job on the machine."""

    NONE = "none"
    PAUSING = "pausing"
    RESUMING = "resuming"
    CANCELING = "canceling"


@dataclass(slots=True)
class _Printer:
    config: PrinterConfig
    row: PrinterRow
    worker: Any = None
    ready: bool = False
    exit_reason: str | None = None
    position: tuple[float, float, float] | None = None
    joints: tuple[float, ...] | None = None  # where the machine stands, as its worker last said
    job: int | None = None  # the job on the machine (processing or stopped)
    in_worker: bool = False  # the worker still holds it (running or paused)
    op: JobOp = JobOp.NONE
    needs_reset: bool = False  # after an emergency stop: ResetBus before the next motion
    persisted_t: float = 0.0
    persisted_progress: float = 0.0
    progress: float = 0.0
    units: tuple[str | None, ...] | None = None  # per joint "deg" | "mm", from the driver, once


WorkerFactory = Callable[[PrinterConfig, Callable[[Any], None], Callable[..., None]], Any]


class Spooler:
    """The queues of several printers. `start()` brings up the workers; `stop()` ends them."""

    def __init__(
        self,
        printers: list[PrinterConfig],
        store: Store,
        *,
        worker_factory: WorkerFactory | None = None,
        clock: Callable[[], float] = time.time,
        door: Door | None = None,
        default_printer: str | None = None,
        log_path: str | os.PathLike | None = None,
    ) -> None:
        if not printers:
            raise ValueError("a spooler needs at least one printer")
        names = [p.name for p in printers]
        if len(set(names)) != len(names):
            raise ValueError(f"printer names must be unique, got {names}")
        if default_printer is not None and default_printer not in names:
            raise ValueError(f"the default printer {default_printer!r} is not one of {', '.join(names)}")
        self.store = store
        self.broker = Broker()
        # The server's log: one JSON line per job state change and per fault (GET /log), for
        # whoever reads a log rather than the API. Its own logger, not the logging module's tree:
        # two servers in one process (the tests) keep two logs.
        self.log_path = log_path
        self._log_sink = logging.Logger("printserver.jobs")
        if log_path is not None:
            handler = logging.FileHandler(log_path, encoding="utf-8", delay=True)
            handler.setFormatter(logging.Formatter("%(message)s"))
            self._log_sink.addHandler(handler)
        # Where a job that names no printer goes: the one printer, or the configured default;
        # with several and no default such a job is refused (never silently the first).
        self.default_printer = default_printer or (names[0] if len(names) == 1 else None)
        self._clock = clock
        self._lock = threading.RLock()
        self._stopping = False
        self._shutting_down = False  # told to stop (a signal), not stopped yet
        self._dry_runs = DryRuns(self._dry_run_done)  # the dry runs of accepted jobs
        self.door = door or door_pool(DOOR_HELPERS, DOOR_TIMEOUT_T)  # the checks of submitted documents
        self.validations = Validations(self.broker, iso=iso, clock=clock)
        self._worker_factory = worker_factory
        self._printers = {p.name: _Printer(p, store.get_printer(p.name)) for p in printers}
        # Where each job not yet ended leaves the machine, by the door's plan: where the next job
        # submitted to its printer starts. Jobs found in the spool at start have none.
        self._ends: dict[int, tuple[float, ...]] = {}
        # The door's plan of each job not yet ended, DIR/plans/JOB.plan, which its worker runs
        # (printserver.worker.plans); the server only names, links and removes the files.
        self.plan_dir = store.path.parent / "plans"
        self.plan_dir.mkdir(exist_ok=True)
        self.recovered = store.abort_interrupted(at=clock(), reason=RESTART_REASON)
        for p in self._printers.values():
            p.row = store.get_printer(p.config.name)

    # --- lifecycle ------------------------------------------------------------------------------

    def start(self) -> None:
        """Spawn every printer's worker, each on its own thread: the server answers at once, and
        a printer shows `worker starting` until its worker says Ready."""
        self._stopping = self._shutting_down = False
        # What was planned before this start (a restart, a crash) is planned again.
        plans.clear(self.plan_dir)
        self.door.start()
        # Jobs accepted just before a crash may still lack their dry run.
        for job in self.store.list_jobs(states=[JobState.PENDING, JobState.HELD]):
            if job.report is None and job.printer in self._printers:
                doc = self.store.get_document(job.id)
                if doc is not None:
                    self._dry_runs.submit(job.id, self._printers[job.printer].config, doc)
        if self._worker_factory is None:
            return
        for name, p in self._printers.items():
            p.worker = self._worker_factory(
                p.config, lambda m, n=name: self.on_message(n, m), lambda code, n=name: self.on_exit(n, code)
            )
            threading.Thread(target=self._start_worker, args=(p,), name=f"start-{name}", daemon=True).start()

    def _start_worker(self, p: _Printer) -> None:
        try:
            p.worker.start()
        except Exception as e:  # WorkerStartError, or a spawn that failed outright
            with self._lock:
                p.exit_reason = f"the worker did not start: {e}"

    def begin_shutdown(self) -> None:
        """The server has been told to stop (SIGTERM, Ctrl-C) and `stop()` follows: from now on no
        worker is restarted. A signal to a whole process group or cgroup may reach a worker
        before the server; its exit must not bring up a new one. The door's checks and the dry
        runs in flight end at once (503 for their requests, `?validate=true` included): the
        graceful shutdown waits for every open request, and a check or a dry run may take far
        longer than it. Safe in a signal handler: what takes locks runs on a thread of its own
        (the interrupted code may hold them: the start-up holds the dry runs' while it spawns)."""
        self._shutting_down = True
        for p in self._printers.values():
            if p.worker is not None:
                p.worker.restart_on_exit = False
        threading.Thread(target=self._end_checks, name="shutdown", daemon=True).start()

    def _end_checks(self) -> None:
        self.door.close()
        self._dry_runs.close(0.0)  # the next start runs them again
        self.validations.close(0.0)

    def stop(self) -> None:
        """Shut down: a job on a machine is aborted (the worker brings it to a controlled stop) and
        its printer stays stopped, exactly as after a crash, so that nothing moves by itself after
        the next start."""
        with self._lock:
            self._stopping = True
            for p in self._printers.values():
                if p.job is not None:
                    job = self._move(
                        self._row(p.job), Trigger.ABORTED, state_reason=SHUTDOWN_REASON, progress=p.progress
                    )
                    self._save_printer(
                        p,
                        paused=True,
                        reason=f"job {job.id} was interrupted ({SHUTDOWN_REASON}); resume the printer to go on",
                    )
                    p.job, p.in_worker, p.op = None, False, JobOp.NONE
        workers = [p.worker for p in self._printers.values() if p.worker is not None]
        for w in workers:  # every controlled stop at once: the shutdown waits for the longest
            w.restart_on_exit = False
            w.shut_down()
        self._dry_runs.close()
        self.door.close()
        self.validations.close()
        for w in workers:
            w.stop()

    # --- jobs -----------------------------------------------------------------------------------

    def printer_config(self, name: str | None) -> PrinterConfig:
        """The named printer's configuration; without a name, the default printer's (Refused
        when the server has several printers and no default)."""
        return _printer_config({n: p.config for n, p in self._printers.items()}, self.default_printer, name)

    def _door_request(self, raw: bytes | str | dict, printer: str | None, hold: bool | None = None) -> DoorRequest:
        configs = [p.config.model_dump(mode="python") for p in self._printers.values()]
        return DoorRequest(configs, self.default_printer, raw, printer, self._start_poses(), hold, str(self.plan_dir))

    def _start_poses(self) -> dict[str, tuple[tuple[float, ...] | None, bool]]:
        """Per printer, where its machine will stand when a job submitted now starts (None: not
        known, home is taken), and whether that is known rather than guessed (contract 2.4).
        Behind the jobs queued, it is where the last of them leaves the machine, a guess: they
        may yet be canceled, stopped or overtaken, and the worker plans a job again whose plan
        does not begin where the machine stands. With none ahead it is where the machine stands, unless its worker has
        not said so since it started or an emergency stop's reset will move it (and `door_check`
        takes it as a guess for a held job: the machine may have moved by its release)."""
        out = {}
        with self._lock:
            for name, p in self._printers.items():
                last = self.store.last_pending(name)
                ahead = last.id if last is not None else p.job
                if ahead is not None:
                    out[name] = (self._ends.get(ahead, p.joints), False)
                else:
                    out[name] = (p.joints, p.joints is not None and p.ready and not p.needs_reset)
        return out

    def start_validation(self, raw: bytes | str | dict, *, printer: str | None = None) -> Validation:
        """IPP Validate-Job as a resource: the door's checks at once, in a helper process as for a
        submission (Refused as for one), then the dry run of the door's plan in the background
        (printserver.validations)."""
        checked = self.door.run("printserver.spooler:door_check", self._door_request(raw, printer))
        cfg = self._printers[checked["printer"]].config
        return self.validations.start(checked["name"], cfg, _document_text(raw), checked["plan_file"])

    def submit(self, raw: bytes | str | dict, **options: Any) -> Job:
        """`accept(raw, **options)`'s job."""
        return self.accept(raw, **options)[0]

    def accept(
        self,
        raw: bytes | str | dict,
        *,
        printer: str | None = None,
        priority: int | None = None,
        hold: bool | None = None,
        key: str | None = None,
    ) -> tuple[Job, bool]:
        """Check a document and queue it; the job is committed before this returns. The job, and
        whether it is new: a document submitted again with the idempotency key of a stored job
        (`key`, the Idempotency-Key header, or the document's own `key`) returns that job.

        The checks run at the door, a helper process (`door_submit`), so that no document, however
        big, holds the server's interpreter. A printer that refuses jobs stopping at a position
        limit needs the whole dry run before it can answer. Otherwise the door only plans the job
        (which refuses unreachable targets) and the dry run runs afterwards in another helper
        process: its report and, when the motion would stop early, a warning are added to the job
        while it has not ended. So a long job's dry run (minutes of motion) never holds the client.
        """
        # The document is kept as the client sent it; the printer it runs on is the job's column.
        document = _document_text(raw)
        if key is not None:
            # A retry of a stored submission costs no check at the door.
            replay = self._keyed(key, document)
            if replay is not None:
                return replay, False
        checked = self.door.run("printserver.spooler:door_submit", self._door_request(raw, printer, hold))
        door_file = checked["plan_file"]  # removed below unless a job or its dry run takes it
        try:
            if key is not None and checked["key"] is not None and checked["key"] != key:
                raise Refused(
                    f"key: the document's key {checked['key']!r} is not its Idempotency-Key header {key!r}",
                    where="key",
                )
            key = key or checked["key"]
            report, reason = checked["report"], checked["reason"]
            held = reason is not None or checked["hold"]
            with self._lock:
                if key is not None and (replay := self._keyed(key, document)) is not None:
                    return replay, False
                job = self.store.insert_job(
                    name=checked["name"],
                    printer=checked["printer"],
                    priority=checked["priority"] if priority is None else priority,
                    state=JobState.HELD if held else JobState.PENDING,
                    state_reason=reason,
                    document=document,
                    report=report,
                    at=self._clock(),
                    key=key,
                )
                self._ends[job.id] = checked["end"]
                # The job's own name for the plan, before its worker may be told to start it; the
                # door's name stays for the dry run that follows, which removes it when done.
                self._keep_plan(job.id, door_file, share=report is None)
                if report is not None:
                    door_file = None
                self._job_changed(job)
                self._log_job(job, "submitted", job.submitted_at)
                started = self._kick(self._printers[job.printer])
                if started is not None and started.id == job.id:
                    job = started
            if report is None:
                self._dry_runs.submit(job.id, self._printers[job.printer].config, document, door_file)
                door_file = None
        finally:
            plans.remove(door_file)
        return job_resource(job), True

    def _plan_file(self, job_id: int) -> Path:
        return self.plan_dir / f"{job_id}{plans.SUFFIX}"

    def _keep_plan(self, job_id: int, door_file: str | None, *, share: bool) -> None:
        """The door's plan file becomes the job's (a second name for it when `share`). Without it
        (the door kept none, a full disk, a file system without links) the worker plans the job
        itself."""
        if door_file is None:
            log.warning("job %s: the door kept no plan of it; its worker will plan it again", job_id)
            return
        try:
            if share:
                os.link(door_file, self._plan_file(job_id))
            else:
                os.replace(door_file, self._plan_file(job_id))
        except OSError as e:
            log.warning("job %s: its plan is not kept (%s); its worker will plan it again", job_id, e)

    def _keyed(self, key: str, document: str) -> Job | None:
        """The stored job of an idempotency key; Conflict when it was given another document."""
        job = self.store.job_by_key(key)
        if job is None:
            return None
        if self.store.get_document(job.id) != document:
            raise Conflict(
                f"key: {key!r} is the idempotency key of job {job.id}, submitted with another "
                "document; use a new key for a new job",
                job=job.id,
            )
        return job_resource(job)

    def _dry_run_done(self, job_id: int, report: dict[str, Any] | None, error: str | None) -> None:
        with self._lock:
            job = self.store.get_job(job_id)
            # A helper killed by the signal that stops the server is no warning: the next start
            # runs the dry run again. A job with a report has one from its run (a dry run is made
            # only for jobs without one): a dry run that ends after the run, as one stopped early
            # by an e-stop can, must not put its prediction over what happened.
            if job is None or job.state.ended or job.report is not None or self._stopping or self._shutting_down:
                return
            fields: dict[str, Any] = {}
            if report is not None:
                fields["report"] = report
            warning = error and f"warning: {error}"
            if report is not None and not report.get("completed", False):
                warning = f"warning: the dry run stops before the end: {report.get('stop_reason')}"
            if warning and job.state in (JobState.PENDING, JobState.HELD) and job.state_reason is None:
                fields["state_reason"] = warning
            # The warning's history row goes in first: whoever sees the report also finds its event.
            if warning:
                self.store.add_event(
                    at=self._clock(), printer=job.printer, kind="dry-run", message=warning, job_id=job_id
                )
                self._log("dry-run", at=self._clock(), printer=job.printer, job=job_id, message=warning)
            if fields:
                self._job_changed(self.store.update_job(job_id, at=self._clock(), **fields))

    def _row(self, job_id: int) -> JobRow:
        job = self.store.get_job(job_id)
        if job is None:
            raise NotFound(f"no job {job_id}")
        return job

    def get_job(self, job_id: int) -> Job:
        return job_resource(self._row(job_id))

    def job_document(self, job_id: int) -> dict[str, Any]:
        self._row(job_id)
        return json.loads(self.store.get_document(job_id) or "null")

    def job_history(self, job_id: int) -> list[HistoryEntry]:
        """The job's state changes and events, oldest first."""
        self._row(job_id)
        return [
            HistoryEntry(
                id=h.id,
                at=iso(h.at),
                printer=h.printer,
                job=h.job_id,
                kind=h.kind,
                state=h.state,
                message=h.message,
                data=h.data,
            )
            for h in self.store.history(job_id=job_id)
        ]

    def list_jobs(
        self,
        *,
        state: list[JobState] | None = None,
        printer: str | None = None,
        limit: int | None = None,
        offset: int = 0,
    ) -> list[Job]:
        if printer is not None and printer not in self._printers:
            raise NotFound(f"no printer named {printer!r}")
        return [
            job_resource(j)
            for j in self.store.list_jobs(states=state or (), printer=printer, limit=limit, offset=offset)
        ]

    def delete_job(self, job_id: int) -> None:
        with self._lock:
            job = self._row(job_id)
            if not job.state.ended:
                raise self._conflict(job, "delete")
            self.store.delete_job(job_id)

    @staticmethod
    def _conflict(job: JobRow, op: str, why: str | None = None) -> Conflict:
        text = f"job {job.id} is {job.state.value}" + (f" ({job.state_reason})" if job.state_reason else "")
        return Conflict(
            f"{text}: cannot {op}" + (f"; {why}" if why else ""), state=job.state.value, state_reason=job.state_reason
        )

    def _on_machine(self, job: JobRow) -> _Printer | None:
        p = self._printers.get(job.printer)
        return p if p is not None and p.job == job.id else None

    def _allow(self, job: JobRow, op: Trigger, why: str) -> None:
        """Conflict unless the lifecycle allows the operator's `op` from the job's state."""
        if next_state(job.state, op) is None:
            raise self._conflict(job, op.value, why)

    def hold(self, job_id: int) -> Job:
        with self._lock:
            job = self._row(job_id)
            self._allow(job, Trigger.HOLD, "only a pending job can be held")
            return job_resource(self._move(job, Trigger.HOLD, state_reason="held by the operator"))

    def release(self, job_id: int) -> Job:
        with self._lock:
            job = self._row(job_id)
            self._allow(job, Trigger.RELEASE, "only a held job can be released")
            job = self._move(job, Trigger.RELEASE, state_reason=None, message="released by the operator")
            p = self._printers.get(job.printer)  # None: a job for a printer this server does not serve
            if p is not None:
                self._kick(p)
            return self.get_job(job_id)

    def pause(self, job_id: int) -> Job:
        with self._lock:
            job = self._row(job_id)
            why = "only a processing job can be paused"
            self._allow(job, Trigger.PAUSE, why)
            p = self._on_machine(job)
            if p is None or not p.in_worker or p.op is not JobOp.NONE:
                raise self._conflict(job, "pause", why)
            p.op = JobOp.PAUSING
            self._send(p, wp.PauseJob(str(job.id)))
            return job_resource(self._note(job, "pausing: feed hold decelerating"))

    def resume(self, job_id: int) -> Job:
        with self._lock:
            job = self._row(job_id)
            why = "only a paused job can be resumed"
            self._allow(job, Trigger.RESUME, why)
            p = self._on_machine(job)
            if p is None or p.op is not JobOp.NONE:
                raise self._conflict(job, "resume", why)
            if not p.in_worker:
                raise self._conflict(job, "resume", "its motion has ended; cancel it, then resume the printer")
            p.op = JobOp.RESUMING
            self._send(p, wp.ResumeJob(str(job.id)))
            return job_resource(self._note(job, "resuming"))

    def cancel(self, job_id: int) -> Job:
        with self._lock:
            job = self._row(job_id)
            self._allow(job, Trigger.CANCEL, "it has ended")
            p = self._on_machine(job)
            if p is not None and p.in_worker:
                if p.op is not JobOp.CANCELING:
                    p.op = JobOp.CANCELING
                    self._send(p, wp.CancelJob(str(job.id)))
                return job_resource(self._note(job, "canceling"))
            job = self._move(job, Trigger.CANCEL, state_reason="canceled by the operator")
            if p is not None:
                self._leave_machine(p)
            return job_resource(job)

    # --- printers -------------------------------------------------------------------------------

    def printer_names(self) -> list[str]:
        return list(self._printers)

    def _printer(self, name: str) -> _Printer:
        p = self._printers.get(name)
        if p is None:
            raise NotFound(f"no printer named {name!r}; the printers are {', '.join(self._printers)}")
        return p

    def queue(self, name: str) -> list[Job]:
        """The printer's pending jobs in the order they will run."""
        self._printer(name)
        return [job_resource(j) for j in self.store.queue(name)]

    def _units(self, name: str) -> tuple[str | None, ...]:
        """The printer's joint units, from its driver, once."""
        p = self._printers[name]
        if p.units is None:
            p.units = _joint_units(p.config)
        return p.units

    def printer_view(self, name: str) -> Printer:
        """The contract's printer resource."""
        with self._lock:
            p = self._printer(name)
            job = self.store.get_job(p.job) if p.job is not None else None
            if job is not None and job.state is JobState.PROCESSING:
                state = "processing"
                reason = f"job {job.id}" + (f": {job.state_reason}" if job.state_reason else "")
                if p.row.paused:
                    reason += f"; {p.row.reason}"
            elif job is not None or p.row.paused:
                state = "stopped"
                reason = p.row.reason if p.row.paused else f"job {job.id} is stopped: {job.state_reason}"
            else:
                state, reason = "idle", None
            if p.worker is not None and not p.ready:
                reason = "; ".join(x for x in (reason, p.exit_reason or "worker starting") if x)
            cfg = p.config
            units = self._units(name)
            return Printer(
                name=name,
                driver=cfg.printer.driver,
                state=state,
                state_reason=reason,
                joints=[
                    Joint(
                        name=j.name,
                        lower=j.lower,
                        upper=j.upper,
                        velocity=j.velocity,
                        acceleration=j.acceleration,
                        unit=unit,
                    )
                    for j, unit in zip(cfg.joints, units)
                ],
                cartesian=cfg.cartesian,
                gcode=cfg.gcode,
                home=list(cfg.printer.home),
                position=None if p.position is None else list(p.position),
                override=Override(operator=p.row.override),
                job=p.job,
                queued=len(self.store.queue(name)),
                worker=self._worker_info(p),
            )

    @staticmethod
    def _worker_info(p: _Printer) -> WorkerInfo:
        w = p.worker
        if w is None:
            return WorkerInfo(running=False, pid=None, stats={})
        return WorkerInfo(running=bool(w.alive), pid=w.pid, stats=dict(w.last_stats or {}))

    def _save_printer(self, p: _Printer, **changes: Any) -> None:
        row = PrinterRow(
            **{
                **{"name": p.row.name, "paused": p.row.paused, "reason": p.row.reason, "override": p.row.override},
                **changes,
            }
        )
        self.store.save_printer(row)
        p.row = row
        self.broker.publish(PrinterChanged(p.row.name))

    def pause_printer(self, name: str) -> Printer:
        with self._lock:
            p = self._printer(name)
            if not p.row.paused:
                self._save_printer(p, paused=True, reason="paused by the operator")
            return self.printer_view(name)

    def resume_printer(self, name: str) -> Printer:
        with self._lock:
            p = self._printer(name)
            if p.job is not None and not p.in_worker:
                job = self._row(p.job)
                raise Conflict(
                    f"printer {name} holds job {job.id}, stopped ({job.state_reason}): cancel that job first",
                    state="stopped",
                    state_reason=job.state_reason,
                )
            if p.needs_reset:
                self._send(p, wp.ResetBus())
                p.needs_reset = False
            if p.row.paused:
                self._save_printer(p, paused=False, reason=None)
            self._kick(p)
            return self.printer_view(name)

    def set_override(self, name: str, feed: float) -> Printer:
        with self._lock:
            p = self._printer(name)
            if not (0.0 <= feed <= 2.0):
                raise Refused(f"feed: {feed} is outside 0 to 2", where="feed")
            self._save_printer(p, override=float(feed))
            self._send(p, wp.SetOverride(float(feed)))
            return self.printer_view(name)

    def estop(self, name: str) -> Printer:
        with self._lock:
            p = self._printer(name)
            self._send(p, wp.EmergencyStop())
            p.needs_reset = True
            self._save_printer(p, paused=True, reason="emergency stop: resume the printer to re-enable the drives")
            self.store.add_event(at=self._clock(), printer=name, kind="estop", message="emergency stop", job_id=p.job)
            self._log("estop", at=self._clock(), printer=name, job=p.job, message="emergency stop")
            if p.job is not None:
                job = self._row(p.job)
                if job.state is JobState.PROCESSING:
                    self._move(job, Trigger.STOPPED, state_reason="emergency stop")
            return self.printer_view(name)

    # --- worker messages ------------------------------------------------------------------------

    def _send(self, p: _Printer, cmd: Any) -> None:
        if p.worker is None:
            return
        try:
            p.worker.send(cmd)
        except Exception as e:  # a dead pipe: on_exit follows and aborts what was on the machine
            p.exit_reason = f"worker unreachable: {e}"

    def _kick(self, p: _Printer) -> JobRow | None:
        """Start the next job when the printer is free, running and its worker is ready; the job
        started, if any."""
        if p.job is not None or p.row.paused or not p.ready or p.worker is None:
            return None
        job = self.store.next_pending(p.config.name)
        if job is None:
            return None
        # As stored, the client's text, in UTF-8: a big job's document is no object per move on
        # either side of the pipe (the worker decodes it only when it must plan the job itself),
        # and bytes are only copied where the worker's loop takes its commands in.
        document = (self.store.get_document(job.id) or "{}").encode()
        now = self._clock()
        job = self._move(job, Trigger.START, started_at=now, message="started")
        p.job, p.in_worker, p.op = job.id, True, JobOp.NONE
        p.progress = p.persisted_progress = 0.0
        p.persisted_t = now
        self._send(p, wp.StartJob(str(job.id), document, str(self._plan_file(job.id))))
        return job

    def on_message(self, name: str, msg: Any) -> None:
        with self._lock:
            if self._stopping:
                return
            p = self._printers[name]
            if isinstance(msg, wp.Ready):
                p.ready, p.exit_reason = True, None
                p.joints, p.position = tuple(msg.joints), tuple(msg.position)
                self._send(p, wp.SetOverride(p.row.override))
                self._kick(p)
                return
            if isinstance(msg, wp.Event):
                if msg.kind == "signal":
                    p.ready = False  # it stops and exits: no new job until the next Ready
                job_id = _job_id(msg.job_id)
                self.store.add_event(
                    at=self._clock(),
                    printer=name,
                    kind=msg.kind,
                    message=msg.message,
                    job_id=job_id if job_id is not None and self.store.get_job(job_id) else None,
                    data=msg.data or None,
                )
                self.broker.publish(
                    EventFrame(printer=name, job=job_id, kind=msg.kind, message=msg.message, data=msg.data)
                )
                if msg.kind in LOGGED_EVENTS:
                    self._log(msg.kind, at=self._clock(), printer=name, job=job_id, message=msg.message, data=msg.data)
                return
            if isinstance(msg, wp.Standing):
                p.joints, p.position = tuple(msg.joints), tuple(msg.position)
                return
            if isinstance(msg, wp.Pong):
                return
            job_id = _job_id(getattr(msg, "job_id", None))
            if job_id is None or job_id != p.job:
                return  # a late frame of a job the spooler has already finished with
            job = self._row(job_id)
            if isinstance(msg, wp.Progress):
                self._progress(p, job, msg)
            elif isinstance(msg, wp.JobPaused):
                p.op = JobOp.NONE
                # The resource says where the job holds, not the last throttled progress write.
                why = f"paused: {msg.reason}; resume it to go on" if msg.reason else "paused by the operator"
                self._move(job, Trigger.PAUSED, state_reason=why, progress=p.progress)
            elif isinstance(msg, wp.JobResumed):
                p.op = JobOp.NONE
                self._move(job, Trigger.RESUMED, state_reason=None, message="resumed", progress=p.progress)
            elif isinstance(msg, wp.JobEnded):
                self._ended(p, job, msg)

    def _progress(self, p: _Printer, job: JobRow, msg: wp.Progress) -> None:
        p.joints, p.position = tuple(msg.joints), tuple(msg.position)
        p.progress = max(0.0, min(1.0, float(msg.progress)))
        now = self._clock()
        if now - p.persisted_t >= PROGRESS_PERSIST_T or p.progress - p.persisted_progress >= PROGRESS_PERSIST_STEP:
            self.store.set_progress(job.id, p.progress)
            p.persisted_t, p.persisted_progress = now, p.progress
        state = JobState.STOPPED if msg.state is RunState.PAUSED else job.state
        self.broker.publish(
            ProgressFrame(
                job=job.id,
                printer=job.printer,
                state=state,
                progress=p.progress,
                s=msg.s,
                speed=msg.speed,
                set_speed=msg.set_speed,
                override=OverrideFrame(operator=msg.override_operator, limiter=msg.override_limiter),
                joints=list(msg.joints),
                t=msg.t,
                position=list(msg.position),
            )
        )

    def _ended(self, p: _Printer, job: JobRow, msg: wp.JobEnded) -> None:
        report = self._worker_report(job, msg.report) or job.report
        if msg.outcome is wp.JobOutcome.COMPLETED:
            self._move(job, Trigger.COMPLETED, state_reason=msg.reason, progress=1.0, report=report)
        elif msg.outcome is wp.JobOutcome.CANCELED or p.op is JobOp.CANCELING:
            self._move(
                job, Trigger.CANCELED, state_reason="canceled by the operator", progress=p.progress, report=report
            )
        elif msg.outcome is wp.JobOutcome.ABORTED:
            self._move(
                job,
                Trigger.ABORTED,
                state_reason=msg.reason or "the worker could not run the job",
                progress=p.progress,
                report=report,
            )
        else:
            # Stopped by a limit or a fault: the job stays on the printer until the operator decides.
            why = msg.reason or "the motion stopped"
            self._move(job, Trigger.STOPPED, state_reason=why, progress=p.progress, report=report)
            # The bus may be faulted (an emergency stop ends the job this way too): reset it on resume.
            p.in_worker, p.op, p.needs_reset = False, JobOp.NONE, True
            self._save_printer(
                p, paused=True, reason=f"job {job.id} stopped ({why}): cancel it, then resume the printer"
            )
            return
        self._leave_machine(p)

    def _worker_report(self, job: JobRow, report: dict[str, Any]) -> dict[str, Any] | None:
        """The worker's report of the job's run, checked; None (the dry run's stays) when there is
        none or it is not a report, which the job's history then says."""
        if not report:
            return None
        try:
            return checked_report(report)
        except ValidationError as e:
            self.store.add_event(
                at=self._clock(),
                printer=job.printer,
                kind="fault",
                job_id=job.id,
                message=f"the worker's report is not a report ({e.error_count()} problems): {e}"[:500],
            )
            return None

    def on_exit(self, name: str, code: int | None) -> None:
        """The worker process ended; the supervisor restarts it and its Ready starts the next job."""
        with self._lock:
            if self._stopping:
                return
            p = self._printers[name]
            p.ready = False
            died = f"the worker process died (exit code {code})"
            self._log("fault", at=self._clock(), printer=name, job=p.job, message=died)
            p.exit_reason = f"{died}; restarting it" if not self._shutting_down else died
            if p.job is not None and p.in_worker:
                self._move(
                    self._row(p.job), Trigger.ABORTED, state_reason=f"{died} during the job", progress=p.progress
                )
                self._leave_machine(p, confirm=False)

    # --- transitions ----------------------------------------------------------------------------

    def _move(self, job: JobRow, trigger: Trigger, *, message: str | None = None, **fields: Any) -> JobRow:
        """The job's state change by `trigger`, by the lifecycle table, stored with `fields`."""
        state = next_state(job.state, trigger)
        if state is None:
            raise RuntimeError(f"job {job.id}: {trigger.value} is not a transition from {job.state.value}")
        now = self._clock()
        if state.ended:
            fields["ended_at"] = now
            self._ends.pop(job.id, None)
            plans.remove(self._plan_file(job.id))
        job = self.store.update_job(job.id, at=now, state=state, message=message, **fields)
        self._job_changed(job)
        self._log_job(job, trigger.value, now)
        return job

    def _note(self, job: JobRow, reason: str) -> JobRow:
        """A new reason, the state unchanged: an operation the worker has been asked to carry out."""
        job = self.store.update_job(job.id, at=self._clock(), state=job.state, state_reason=reason)
        self._job_changed(job)
        return job

    def _leave_machine(self, p: _Printer, confirm: bool = True) -> None:
        p.job, p.in_worker, p.op = None, False, JobOp.NONE
        if confirm and p.config.spool.confirm_between_jobs and not p.row.paused:
            self._save_printer(
                p,
                paused=True,
                reason="waiting for the operator's go before the next job "
                "([spool] confirm_between_jobs): resume the printer",
            )
        self._kick(p)

    def _log(self, event: str, *, at: float, **fields: Any) -> None:
        self._log_sink.info(json.dumps({"at": iso(at), "event": event, **fields}, default=str))

    def _log_job(self, job: JobRow, trigger: str, at: float) -> None:
        """A job's state change (`trigger`: "submitted", or the lifecycle's) as a line of the log."""
        self._log(
            "job",
            at=at,
            job=job.id,
            name=job.name,
            printer=job.printer,
            trigger=trigger,
            state=job.state.value,
            reason=job.state_reason,
        )

    def _job_changed(self, job: JobRow) -> None:
        self.broker.publish(JobFrame(job=job_resource(job)))

    # --- live clients ---------------------------------------------------------------------------

    def snapshot(self) -> SnapshotFrame:
        """Everything a newly connected live client needs: printers and the jobs not yet ended."""
        with self._lock:
            active = [s for s in JobState if not s.ended]
            return SnapshotFrame(
                printers=[self.printer_view(n) for n in self._printers],
                jobs=[job_resource(j) for j in self.store.list_jobs(states=active)],
                subscription=Subscription(),
            )


def _joint_units(cfg: PrinterConfig) -> tuple[str | None, ...]:
    """Per joint, "deg" when the driver's joint is revolute, "mm" when prismatic; None each when the
    driver cannot be built from the printer's configuration (its worker says why)."""
    from printserver.drivers.registry import make_driver

    try:
        revolute = make_driver(cfg).revolute
    except ConfigError:
        return (None,) * len(cfg.joints)
    return tuple("deg" if r else "mm" for r in revolute)


# --- at the door: these run in a helper process (printserver.helpers.Door) ---------------------


def door_pool(size: int, timeout_t: float) -> Door:
    return Door(
        size,
        timeout_t=timeout_t,
        max_waiting=DOOR_WAITING,
        memory_bytes=DOOR_MEMORY,
        warm="printserver.spooler:door_warm",
    )


def _printer_config(configs: dict[str, PrinterConfig], default: str | None, name: str | None) -> PrinterConfig:
    """The named printer's configuration, else the default's; Refused naming the printers."""
    name = default if name is None else name
    if name is None:
        raise Refused(
            f"printer: the job names no printer and this server has several ({', '.join(configs)})"
            ' and no default: give the job a "printer" field or ?printer=NAME',
            where="printer",
        )
    cfg = configs.get(name)
    if cfg is None:
        raise Refused(f"printer: no printer named {name!r}; the printers are {', '.join(configs)}", where="printer")
    return cfg


def _door_parse(
    printers: list[dict[str, Any]], default: str | None, raw: bytes | str | dict, printer: str | None
) -> tuple[JobDoc, PrinterConfig]:
    """The document and the printer it goes to; Refused naming the place of every problem."""
    configs = {c.name: c for c in (PrinterConfig.model_validate(p) for p in printers)}
    if printer is not None:
        max_moves = _printer_config(configs, default, printer).spool.max_moves
    else:
        max_moves = max(c.spool.max_moves for c in configs.values())
    try:
        doc = parse_job(raw, max_moves=max_moves)
    except JobError as e:
        raise refused(e) from None
    cfg = _printer_config(configs, default, printer or doc.printer)
    if len(doc.moves) > cfg.spool.max_moves:
        raise Refused(
            f"moves: {len(doc.moves)} moves, more than the {cfg.spool.max_moves} "
            f"printer {cfg.name} accepts ([spool] max_moves)",
            where="moves",
        )
    floor_t = motion_time_floor(doc, cfg.cartesian.feed_max)
    if floor_t > cfg.spool.max_motion_t:
        raise Refused(
            f"moves: the motion takes at least {floor_t:.6g} s at these feeds, more than the "
            f"{cfg.spool.max_motion_t:g} s printer {cfg.name} accepts ([spool] max_motion_t)",
            where="moves",
        )
    return doc, cfg


def door_warm(nice: int) -> None:
    """A new door helper plans a first job before any request (imports, driver plugins, caches:
    seconds on a loaded host), then yields to the server process by `nice`. `?validate=true`'s
    dry run imports the rest on first use."""
    import os

    from printserver.config import demo_printer

    _plan(
        demo_printer("cartesian"),
        parse_job('{"name": "warm", "feed": 10, "moves": [{"type": "line", "to": [1, 0, 0]}]}'),
    )
    os.nice(nice)


def door_gcode(
    text: str,
    name: str,
    printer: str,
    feed_max_v: float,
    rotary: bool,
    tolerance_d: float,
    accel_a: float | None = None,
    jerk_j: float | None = None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """A G-code program converted to a job document, and the converter's diagnostics; `accel_a`
    and `jerk_j` are the printer's path limits (G0 corners are blended where that costs no time)."""
    from gcode import convert
    from gcode.lexer import GcodeError

    try:
        result = convert(
            text,
            name=name,
            printer=printer,
            feed_max=feed_max_v,
            rotary=rotary,
            tolerance=tolerance_d,
            accel_a=accel_a,
            jerk_j=jerk_j,
        )
    except GcodeError as e:
        raise Refused(f"line {e.line}: {e.message}: {e.text.strip()!r}", where=f"line {e.line}") from None
    except RecursionError:
        raise Refused("body: the program is nested too deeply", where="body") from None
    return result.job, [
        {"line": d.line, "text": d.text, "message": d.message, "severity": d.severity.value} for d in result.diagnostics
    ]


@dataclass(frozen=True)
class DoorRequest:
    """What the door checks, as it crosses to its helper: the printers' configurations (as
    dicts), the default printer, the document as the client sent it, the printer the request
    names, where each printer's machine will stand (`Spooler._start_poses`: the pose, and whether
    it is known rather than guessed; a printer missing plans from home), the request's hold, and
    the directory the plan is kept in (None: the plan comes back in the answer)."""

    printers: list[dict[str, Any]]
    default: str | None
    raw: bytes | str | dict
    printer: str | None = None
    poses: dict[str, tuple[Sequence[float] | None, bool]] = field(default_factory=dict)
    hold: bool | None = None
    plan_dir: str | None = None


def door_check(req: DoorRequest) -> dict[str, Any]:
    """What every job passes before it is queued or validated: the document, its printer, the
    plan from where the machine will stand (Refused when it cannot run) and the position-limit
    rule. The job's name, printer, priority, whether it is held (the document's `hold`, unless the
    request's `hold` says otherwise) and key, the plan (or the file it is kept in, `_kept`), where
    it leaves the machine and, for a printer that holds such jobs, the reason to hold it."""
    return _kept(_check(req), req.plan_dir)


def _check(req: DoorRequest) -> dict[str, Any]:
    doc, cfg = _door_parse(req.printers, req.default, req.raw, req.printer)
    held = doc.hold if req.hold is None else req.hold
    here, known = req.poses.get(cfg.name, (None, False))
    plan = _plan(cfg, doc, here, known and not held)
    out = {
        "name": doc.name,
        "printer": cfg.name,
        "priority": doc.priority,
        "hold": held,
        "key": doc.key,
        "plan": plan,
        "end": plan.end_joints,
        "reason": None,
    }
    crossing = first_crossing(cfg, plan.path, plan.probe_s, plan.probe_q, _joint_units(cfg))
    if crossing is None or cfg.spool.position_limits == "run":
        return out
    rule = f'[spool] position_limits = "{cfg.spool.position_limits}"'
    if cfg.spool.position_limits == "refuse":
        raise Refused(
            f"{crossing.message} (printer {cfg.name} refuses such jobs: {rule})",
            where=crossing.where,
            limit=crossing.as_json(),
        )
    return out | {"reason": f"held: {crossing.message} ({rule}); release it to run it anyway"}


def _kept(checked: dict[str, Any], plan_dir: str | None) -> dict[str, Any]:
    """The door's answer with its plan in a file of `plan_dir` (printserver.worker.plans), not in
    the answer: the plan never crosses the server's interpreter. Without `plan_dir`, as it is.
    A plan that cannot be kept (the directory past PLAN_DIR_BYTES, or not writable) is no refusal:
    `plan_file` is None and what runs the job plans it itself (the spool's database decides
    whether the job can be stored at all)."""
    if plan_dir is None:
        return checked
    path = Path(plan_dir) / f"door-{secrets.token_hex(8)}{plans.SUFFIX}"
    try:
        if plans.total_bytes(plan_dir) < PLAN_DIR_BYTES:
            plans.write_plan(path, checked["plan"])
            return checked | {"plan": None, "plan_file": str(path)}
    except OSError:
        pass
    return checked | {"plan": None, "plan_file": None}


def door_submit(req: DoorRequest) -> dict[str, Any]:
    """`door_check`'s answer and, when the printer refuses jobs that stop early, the dry run's
    report on the door's plan (None otherwise: the dry run follows the job's acceptance)."""
    checked = _check(req)
    plan, report = checked["plan"], None
    if plan.printer.spool.refuse_position_stops:
        report = dry_run_report(plan.printer, plan.job, plan)
        if not report.get("completed", False):
            raise Refused(
                f"the dry run stops before the end: {report.get('stop_reason')} (printer "
                f"{plan.printer.name} refuses such jobs: [spool] refuse_position_stops)",
                report=report,
            )
    return _kept(checked | {"report": report}, req.plan_dir)


def _plan(cfg: PrinterConfig, doc: Any, here: Sequence[float] | None = None, here_known: bool = True) -> FeedPlan:
    """Plan the job as the worker will (path, reachability, feed plan), from `here` (else home);
    Refused when it cannot run."""
    from printserver.drivers.registry import make_driver
    from printserver.motion.feed_plan import plan_job

    try:
        return plan_job(cfg, doc, make_driver(cfg), here=here, here_known=here_known)
    except JobError as e:
        raise refused(e) from None


def _document_text(raw: bytes | str | dict) -> str:
    """The document as it is stored: as the client sent it."""
    if isinstance(raw, (bytes, bytearray)):
        try:
            return raw.decode()
        except UnicodeDecodeError as e:
            raise Refused(f"(document): not UTF-8 text: {e.reason} at byte {e.start}", where="(document)") from None
    return raw if isinstance(raw, str) else json.dumps(raw, separators=(",", ":"))


def _job_id(text: str | None) -> int | None:
    try:
        return int(text) if text is not None else None
    except ValueError:
        return None
