"""The dry runs of accepted jobs, in a helper process off the request path.

The web process never runs an accepted job's dry run itself: `DryRuns` hands each one to a helper
process (`printserver.helpers.Helper`; started on first use, started again when it died, but at
most every `HELPER_RESPAWN_T`), which calls the dry-run library (`printserver.simulate.dry_run`)
and sends back the report, or why there is none. The helper is niced: on a machine with few cores
the request path goes first, the dry runs take what is left.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from typing import TYPE_CHECKING, Any

from printserver.config import PrinterConfig
from printserver.contract import checked_report
from printserver.errors import Refused, refused
from printserver.helpers import Helper
from printserver.jobdoc import JobDoc, JobError, parse_job

if TYPE_CHECKING:
    from printserver.motion.feed_plan import FeedPlan

HELPER_RESPAWN_T = 5.0  # s: the dry-run helper is started again at most this often
HELPER_NICE = 10  # the dry-run helper's niceness above the server's

DoneCallback = Callable[[int, dict[str, Any] | None, str | None], None]


def dry_run_report(cfg: PrinterConfig, doc: JobDoc, plan: FeedPlan | None = None) -> dict[str, Any]:
    """The dry run's report of one job (on `plan` when the door made it), checked against the
    contract's; Refused when the job cannot run."""
    # Imported on first use: the motion pipeline is heavy, and reading the queue needs none of it.
    from printserver.simulate import dry_run

    try:
        return checked_report(dry_run(cfg, doc, plan=plan))
    except JobError as e:
        raise refused(e) from None


class DryRuns:
    """Dry runs of accepted jobs, one after the other; `on_done(job_id, report, error)` gets each
    result on a reader thread (or at once, with an error, when the helper cannot be started)."""

    def __init__(self, on_done: DoneCallback, *, respawn_t: float = HELPER_RESPAWN_T) -> None:
        self._on_done = on_done
        self._respawn_t = respawn_t
        self._helper: Helper | None = None
        self._lock = threading.Lock()

    def submit(self, job_id: int, cfg: PrinterConfig, document: str) -> None:
        with self._lock:
            if self._helper is None or not self._helper.alive:
                # A helper that keeps dying is started again at most every few seconds, not per job.
                if self._helper is not None and time.monotonic() - self._helper.started_t < self._respawn_t:
                    helper = None
                else:
                    helper = self._helper = Helper("dry-run", nice=HELPER_NICE)
            else:
                helper = self._helper
        if helper is None:
            self._on_done(job_id, None, "the dry run could not run: its helper process is down")
            return
        fut = helper.call("printserver.dry_runs:helper_dry_run", cfg.model_dump(mode="python"), document)
        fut.add_done_callback(lambda f: self._done(job_id, f))

    def _done(self, job_id: int, fut: Future) -> None:
        try:
            report, error = fut.result()
        except Exception as e:  # HelperDied: what it had not finished has no report
            report, error = None, f"the dry run could not run: {e}"
        self._on_done(job_id, report, error)

    def close(self) -> None:
        with self._lock:
            helper, self._helper = self._helper, None
        if helper is not None:
            helper.close()


def helper_dry_run(printer_data: dict[str, Any], document: str) -> tuple[dict[str, Any] | None, str | None]:
    """In the helper process: the report of one accepted job, or why there is none."""
    try:
        return dry_run_report(PrinterConfig.model_validate(printer_data), parse_job(document)), None
    except Refused as e:
        return None, f"the dry run refused the job: {e.detail}"
    except Exception as e:  # a fault in the pipeline must not take later jobs' dry runs down
        return None, f"the dry run failed: {type(e).__name__}: {e}"
