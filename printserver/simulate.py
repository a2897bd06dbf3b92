"""The dry run of contract section 3, as a library: `printserver simulate` (printserver.cli) and the
spooler's dry runs (printserver.dry_runs) call it.

The whole motion pipeline (printserver.motion.job_run) runs as fast as it can, with no real-time
pacing. The run goes through the worker's machine (printserver.worker.machine), so the simulated
drive bus takes part: the report gains each joint's drive-reported position and peak following
error, the trace a `<joint>_actual` column per joint, and injected faults (`KIND[:JOINT]@SECONDS`)
stop the motion as they would on the machine. A program stop (a `pause` move) does not wait: a
dry run has no operator, it resumes at once.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from printserver.config import PrinterConfig
from printserver.jobdoc import JobDoc
from printserver.motion.feed_plan import FeedPlan, start_joints
from printserver.motion.run_state import RunState, StopKind, StopReason
from printserver.worker.machine import JobEnd, Machine
from printserver.worker.trace import trace_header, trace_row

PROGRESS_STEPS = 2000  # steps between progress calls of a dry run (2 s of motion at 1 ms)


class Recorder:
    """Per-step columns for the trace and the plot (kept only when one of them is asked for)."""

    def __init__(self, names: list[str]):
        self.names = names
        self.q_actual: list[tuple[float, ...]] = []
        self.t: list[float] = []
        self.s: list[float] = []
        self.speed: list[float] = []
        self.set_speed: list[float] = []
        self.override: list[float] = []
        self.q: list[list[float]] = []

    def add(self, smp, q_actual: tuple[float, ...]) -> None:
        self.t.append(smp.t)
        self.s.append(smp.s)
        self.speed.append(smp.speed)
        self.set_speed.append(smp.set_speed)
        self.override.append(smp.override_operator * smp.override_limiter)
        self.q.append(smp.joints.tolist())
        self.q_actual.append(q_actual)

    def write_csv(self, path: str | Path) -> None:
        with open(path, "w", newline="") as f:
            f.write(trace_header(self.names))
            for k in range(len(self.t)):
                f.write(trace_row(self.t[k], self.s[k], self.speed[k], self.override[k], self.q[k], self.q_actual[k]))


def run_job(
    printer: PrinterConfig,
    job: JobDoc,
    *,
    limiter: bool | None = None,
    recorder: Recorder | None = None,
    max_time_t: float | None = None,
    inject: tuple[str, ...] = (),
    plan: FeedPlan | None = None,
    on_progress: Callable[[float], None] | None = None,
) -> JobEnd:
    """Run a parsed job to its end on the machine with its bus (JobError propagates when it is
    refused, FaultSpecError for a bad `inject` spec); `plan`: the job's feed plan when the caller
    made it already (then `limiter` is the plan's). `on_progress(fraction)` is called every
    PROGRESS_STEPS steps; whatever it raises ends the run (a validation nobody waits for)."""
    injector = None
    if inject:
        from printserver.drivers.bus.faults import FaultInjector

        injector = FaultInjector(list(inject))
    # a dry run starts where its plan does (a server's door plans from where the machine will
    # stand), else where the job says, else at home (contract 2.4)
    here = plan.start_joints if plan is not None else start_joints(printer, job)
    machine = Machine(printer, injector=injector, joints=here)
    run = machine.begin(machine.plan(job, limiter=limiter) if plan is None else machine.planned(plan))
    limit = max_time_t
    while True:
        st = machine.step()
        if recorder is not None and st.sample is not None:
            recorder.add(st.sample, st.feedback.q_actual)
        if st.ended is not None:
            return st.ended
        if run.pause_reason is not None and st.sample is not None and st.sample.state is RunState.PAUSED:
            # A program stop: a dry run has no operator to wait for, it goes on at once.
            run.resume()
        if on_progress is not None and run.steps % PROGRESS_STEPS == 0:
            on_progress(run.progress)
        if limit is not None and run.t >= limit:
            run.halt(StopReason(StopKind.HALTED, f"dry run exceeded {limit:g} s"))


def dry_run(
    printer: PrinterConfig,
    job: JobDoc,
    *,
    limiter: bool | None = None,
    trace_path: str | Path | None = None,
    plan: FeedPlan | None = None,
    on_progress: Callable[[float], None] | None = None,
) -> dict[str, Any]:
    """The simulate report of one job (the spooler's dry runs and validations); JobError when refused."""
    rec = Recorder([j.name for j in printer.joints]) if trace_path is not None else None
    end = run_job(printer, job, limiter=limiter, recorder=rec, plan=plan, on_progress=on_progress)
    if rec is not None:
        rec.write_csv(trace_path)
    return end.report
