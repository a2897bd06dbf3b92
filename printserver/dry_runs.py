"""The dry runs of accepted jobs and of validations, in helper processes off the request path.

The web process never runs a dry run itself: `DryRuns` hands each one to a helper process
(started on first use, started again when it died, but at most every `HELPER_RESPAWN_T`), which
calls the dry-run library (`printserver.simulate.dry_run`) on the door's feed plan (its file,
`printserver.worker.plans`, read there and removed when the dry run is done: a job is planned
once, and the plan never passes through the server's process) and sends back its progress while
it runs and then the report, or why there is none; a dry run can be stopped on the way.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from printserver.config import PrinterConfig
from printserver.contract import checked_report
from printserver.errors import Refused, refused
from printserver.helpers import Outgoing
from printserver.jobdoc import JobDoc, JobError, parse_job
from printserver.worker import children, plans

if TYPE_CHECKING:
    from printserver.motion.feed_plan import FeedPlan

HELPER_RESPAWN_T = 5.0  # s: the dry-run helper is started again at most this often
HELPER_NICE = 10  # the dry-run helper's niceness above the server's
PROGRESS_SEND_T = 0.25  # s between progress messages of one dry run
STOPPED = "stopped"  # the error of a dry run that was stopped
REFUSED_PREFIX = "the dry run refused the job: "

DoneCallback = Callable[[Any, dict[str, Any] | None, str | None], None]
ProgressCallback = Callable[[Any, float], None]


def dry_run_report(
    cfg: PrinterConfig,
    doc: JobDoc,
    plan: FeedPlan | None = None,
    *,
    on_progress: Callable[[float], None] | None = None,
) -> dict[str, Any]:
    """The dry run's report of one job (on `plan` when the door made it), checked against the
    contract's; Refused when the job cannot run. `on_progress` as `printserver.simulate.dry_run`'s."""
    # Imported on first use: the motion pipeline is heavy, and reading the queue needs none of it.
    from printserver.simulate import dry_run

    try:
        return checked_report(dry_run(cfg, doc, plan=plan, on_progress=on_progress))
    except JobError as e:
        raise refused(e) from None


class DryRuns:
    """Dry runs, one after the other in one helper process: of accepted jobs (keyed by job id), or
    of validations (keyed by their id: another `DryRuns`, so that neither waits for the other).
    `on_done(key, report, error)` gets each result on a reader thread (or at once, with an error,
    when the helper cannot be started), `on_progress(key, fraction)` the progress of the one
    under way; `stop(key)` ends a dry run early."""

    def __init__(
        self, on_done: DoneCallback, on_progress: ProgressCallback | None = None, *, respawn_t: float = HELPER_RESPAWN_T
    ) -> None:
        self._on_done = on_done
        self._on_progress = on_progress
        self._respawn_t = respawn_t
        self._helper: DryRunHelper | None = None
        self._lock = threading.Lock()
        self._files: dict[Any, str] = {}  # the plan file of each dry run not yet done

    def submit(self, key: Any, cfg: PrinterConfig, document: str, plan_file: str | None = None) -> None:
        """Dry-run a job document on `cfg`: on the door's plan of it in `plan_file` when there is
        one (removed when the dry run is done; a job found in the store at start has none, nor
        has a file that cannot be read: the helper plans it)."""
        with self._lock:
            if plan_file is not None:
                self._files[key] = plan_file
            if self._helper is None or not self._helper.alive:
                # A helper that keeps dying is started again at most every few seconds, not per job.
                if self._helper is not None and time.monotonic() - self._helper.started_t < self._respawn_t:
                    helper = None
                else:
                    helper = self._helper = DryRunHelper(self._done, self._on_progress)
            else:
                helper = self._helper
        if helper is None:
            self._done(key, None, "the dry run could not run: its helper process is down")
        else:
            helper.submit(key, cfg, document, plan_file)

    def _done(self, key: Any, report: dict[str, Any] | None, error: str | None) -> None:
        with self._lock:
            plan_file = self._files.pop(key, None)
        plans.remove(plan_file)
        self._on_done(key, report, error)

    def stop(self, key: Any) -> None:
        with self._lock:
            helper = self._helper
        if helper is not None:
            helper.stop(key)

    def close(self, timeout: float = 2.0) -> None:
        """End the helper once the dry run under way has stopped; killed after `timeout` (0: at
        once, which fails what was open)."""
        with self._lock:
            helper, self._helper = self._helper, None
        if helper is not None:
            helper.close(timeout)


class DryRunHelper:
    """One helper process that dry-runs documents, one after the other.

    Its own pipe rather than a process pool: the helper holds only its end, so when the server
    dies (even by SIGKILL) the helper reads EOF and exits instead of lingering (and the kernel
    kills it when it is not reading: `printserver.worker.children`). A sender thread
    feeds the pipe (a big document never blocks a request), a reader thread hands each result to
    `on_done(key, report, error)` and, about every PROGRESS_SEND_T while one runs, its progress
    to `on_progress(key, fraction)`; `stop(key)` ends that dry run early (or drops it from the
    queue): its `on_done` then has the error STOPPED. If the helper dies, what it had not finished
    is reported as an error.
    """

    def __init__(self, on_done: DoneCallback, on_progress: ProgressCallback | None = None) -> None:
        ctx = mp.get_context("spawn")
        self.started_t = time.monotonic()
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(target=_helper_main, args=(child,), name="dry-run", daemon=True)
        children.start(self._proc)
        child.close()
        self._on_done = on_done
        self._on_progress = on_progress
        self._out = Outgoing(self._conn, "dry-run-send")
        self._open: set[Any] = set()
        self._open_lock = threading.Lock()
        self._ended = False  # its reader has reported what was open: a later dry run fails at once
        threading.Thread(target=self._recv_loop, name="dry-run-recv", daemon=True).start()

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def submit(self, key: Any, cfg: PrinterConfig, document: str, plan_file: str | None = None) -> None:
        with self._open_lock:
            ended = self._ended
            if not ended:
                self._open.add(key)
        if ended:
            self._on_done(key, None, self._died())
            return
        self._out.put(("run", key, cfg.model_dump(mode="python"), document, plan_file))

    def stop(self, key: Any) -> None:
        self._out.put(("stop", key))

    def close(self, timeout: float = 2.0) -> None:
        self._out.put(None)
        self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.kill()

    def _recv_loop(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                break
            if msg[0] == "progress":
                if self._on_progress is not None:
                    self._on_progress(msg[1], msg[2])
                continue
            _, key, report, error = msg
            with self._open_lock:
                self._open.discard(key)
            self._on_done(key, report, error)
        self._out.close()
        self._proc.join(5.0)
        with self._open_lock:
            left, self._open, self._ended = sorted(self._open), set(), True
        for key in left:
            self._on_done(key, None, self._died())

    def _died(self) -> str:
        return f"the dry run could not run: its helper process ended (exit code {self._proc.exitcode})"


class _Stop(Exception):
    """The dry run under way was asked to stop (or the server went away)."""


def _helper_main(conn) -> None:
    """The helper process: dry-run each task it is sent (`_run_one`) until EOF.
    Errors travel as text: a JobError does not survive pickling."""
    # Dry runs are background work: on a machine with few cores the request path (the next
    # submission's parse, plan and commit) goes first, the helper takes what is left.
    os.nice(HELPER_NICE)
    # Killed outright when the server dies, even mid-run: a dry run holds no machine.
    children.detach(signal.SIGKILL)
    backlog: list[tuple] = []  # tasks read while a dry run was under way
    stopped: set[Any] = set()  # keys asked to stop before their turn
    ended = False

    def read() -> None:
        """Take in what the server sent: new tasks, stops, EOF."""
        nonlocal ended
        msg = conn.recv()
        if msg is None:
            ended = True
        elif msg[0] == "stop":
            stopped.add(msg[1])
        else:
            backlog.append(msg)

    while not ended:
        try:
            if not backlog:
                if not conn.poll(1.0):
                    if not children.server_alive():
                        return
                    continue
                read()
                continue
        except (EOFError, OSError):
            return
        task = backlog.pop(0)
        key = task[1]
        if key in stopped:
            stopped.discard(key)
            report, error = None, STOPPED
        else:
            report, error = _run_one(conn, task, read, stopped, lambda: ended)
        try:
            conn.send(("done", key, report, error))
        except (OSError, ValueError):
            return


def _run_one(
    conn, task: tuple, read: Callable[[], None], stopped: set, ended: Callable[[], bool]
) -> tuple[dict[str, Any] | None, str | None]:
    """One task: ("run", key, printer data, document, plan file or None): the door's plan in that
    file, else the document planned here."""
    key = task[1]
    sent_t = 0.0

    def on_progress(fraction: float) -> None:
        nonlocal sent_t
        while conn.poll(0):
            read()
        if key in stopped or ended():
            stopped.discard(key)
            raise _Stop
        now = time.monotonic()
        if now - sent_t >= PROGRESS_SEND_T:
            sent_t = now
            conn.send(("progress", key, fraction))

    try:
        _, _, printer_data, document, plan_file = task
        cfg = PrinterConfig.model_validate(printer_data)
        found = plans.read_plan(plan_file, cfg) if plan_file is not None else None
        if found is not None:
            plan = found[0]
            return dry_run_report(cfg, plan.job, plan, on_progress=on_progress), None
        return dry_run_report(cfg, parse_job(document), on_progress=on_progress), None
    except _Stop:
        return None, STOPPED
    except (EOFError, OSError):
        return None, STOPPED
    except Refused as e:
        return None, f"{REFUSED_PREFIX}{e.detail}"
    except Exception as e:  # a fault in the pipeline must not take later dry runs down
        return None, f"the dry run failed: {type(e).__name__}: {e}"
