"""`printserver simulate JOB --realtime`: the job runs through a real worker process at real speed.

The same supervisor the server uses spawns the worker, the job goes in as a StartJob, and the
worker's final report comes back with the loop's timing of that job added by the worker
(`"timing": {"cycles", "overruns", "lateness_us": {"p50", "p99", "max"}, ...}`).
"""

from __future__ import annotations

import threading
from typing import Any

from printserver.config import PrinterConfig
from printserver.worker import protocol as P
from printserver.worker.process import WorkerOptions
from printserver.worker.supervisor import WorkerHandle


class RealtimeRunError(RuntimeError):
    """The worker process failed (died, or could not start) before the job ended."""


def run_realtime(
    printer: PrinterConfig,
    document: dict[str, Any],
    *,
    limiter: bool | None = None,
    inject: tuple[str, ...] = (),
    seed: int = 0,
    job_id: str = "simulate",
) -> P.JobEnded:
    """Run one job document on a fresh worker of `printer`; returns the worker's JobEnded."""
    done = threading.Event()
    ended: list[P.JobEnded] = []
    exit_code: list[int | None] = []

    def on_message(msg: P.WorkerMessage) -> None:
        if isinstance(msg, P.JobPaused) and msg.job_id == job_id and msg.reason is not None:
            # A program stop: a simulation has no operator to wait for, it goes on at once.
            handle.send(P.ResumeJob(job_id))
        if isinstance(msg, P.JobEnded) and msg.job_id == job_id:
            ended.append(msg)
            done.set()

    def on_exit(code: int | None) -> None:
        exit_code.append(code)
        done.set()

    handle = WorkerHandle(
        printer, on_message, on_exit, options=WorkerOptions(limiter=limiter, inject=tuple(inject), seed=seed)
    )
    handle.restart_on_exit = False
    handle.start()  # WorkerStartError: the worker could not build the machine of this printer
    try:
        handle.send(P.StartJob(job_id, document))
        done.wait()
        if not ended:
            raise RealtimeRunError(
                f"the worker of printer {printer.name} exited with code "
                f"{exit_code[0] if exit_code else None} before the job ended"
            )
        return ended[0]
    finally:
        handle.stop()
