"""One printer's machine: the job run (profile, path, limiter, kinematics) and the drive bus,
stepped together, one full step per call.

Pure: no clock, no I/O. The same object runs inside the real-time worker (one step per period),
inside the dry run (as fast as it goes) and in the tests, so all of them drive the same bus.

- Between jobs the bus keeps cycling, holding the last commanded position.
- A bus fault halts the run with the fault's own message as the stop reason (it names the joint);
  an emergency stop quick-stops the drives and halts the run with "emergency stop". Either way
  the drives brake by themselves and ignore further targets, so the job ends stopped once the run
  has come to rest and the drives report standstill (or `SETTLE_T` later, when lost frames keep
  the drives' state unknown).
- `reset_bus()` re-enables the drives where they actually stand, and the machine holds that
  position from then on, so nothing jumps and the next job starts from there.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from printserver.config import PrinterConfig
from printserver.drivers.bus.drive_bus import BusConfig, BusFeedback, BusState, DriveBus
from printserver.drivers.bus.faults import FaultInjector
from printserver.drivers.registry import make_driver
from printserver.jobdoc import JobDoc
from printserver.motion.feed_plan import FeedPlan, plan_job, stands_at
from printserver.motion.job_run import JobRun, StepSample
from printserver.motion.run_state import RunOutcome, StopKind, StopReason

ESTOP_REASON = "emergency stop"
SETTLE_T = 2.0  # s of bus cycles a stopped job waits at most for the drives' standstill


@dataclass(frozen=True, slots=True)
class MachineEvent:
    kind: str  # "limiter", "position-limit", "bus", "fault"
    message: str
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class JobEnd:
    outcome: RunOutcome  # COMPLETED, STOPPED or CANCELED
    reason: str | None
    report: dict[str, Any]
    stop: StopReason | None = None


@dataclass(slots=True)
class MachineStep:
    """What one full step produced. `sample` is None while no job runs."""

    sample: StepSample | None
    feedback: BusFeedback
    events: tuple[MachineEvent, ...]
    progress: float = 0.0  # 0..1 of the path length
    ended: JobEnd | None = None  # on the step the job ended


_NO_EVENTS: tuple[MachineEvent, ...] = ()


class MachineError(RuntimeError):
    """A command the machine cannot carry out now; the message says why."""


@dataclass(frozen=True, slots=True)
class PlannedRun:
    run: JobRun
    planned_at: tuple[float, ...]  # where the machine stood when it was planned
    start_joints: tuple[float, ...]  # where the run begins


def _same(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return all(abs(x - y) <= 1e-9 for x, y in zip(a, b))


class Machine:
    """The composed machine of one printer; `step()` is the whole per-period work."""

    def __init__(
        self, printer: PrinterConfig, *, injector: FaultInjector | None = None, joints: Sequence[float] | None = None
    ) -> None:
        """`joints`: where the drives stand at power-up (deg / mm); default the printer's home."""
        self.printer = printer
        self.driver = make_driver(printer)
        self.driver.load_kernels()
        self.joint_names = tuple(j.name for j in printer.joints)
        self.bus = DriveBus(self.joint_names, printer.step_t, BusConfig.from_mapping(printer.bus), injector=injector)
        self._hold: Any = np.array(printer.printer.home if joints is None else joints, dtype=float)
        if self._hold.shape != (len(self.joint_names),) or not np.all(np.isfinite(self._hold)):
            raise MachineError(
                f"machine start joints {self._hold.tolist()} must be {len(self.joint_names)} finite values"
            )
        self.bus.bring_up(self._hold)
        self._bus_state = self.bus.state
        self._fault: str | None = None
        self.override = 1.0
        self.run: JobRun | None = None
        self._limiting = False
        self._engaged: list[float] = [0.0, 1.0]  # s where the limiter engaged, its lowest override since
        self._halted = False
        self._settle = 0
        self._settle_max = max(1, round(SETTLE_T / printer.step_t))
        self.last_feedback: BusFeedback | None = None

    # --- queries ------------------------------------------------------------------------------

    @property
    def joints(self) -> tuple[float, ...]:
        """The commanded joint position (deg / mm) the machine is at or holding."""
        return tuple(float(x) for x in self._hold)

    @property
    def position(self) -> tuple[float, float, float]:
        p = self.driver.forward(self._hold)
        return (float(p.xyz[0]), float(p.xyz[1]), float(p.xyz[2]))

    @property
    def busy(self) -> bool:
        return self.run is not None

    # --- commands -----------------------------------------------------------------------------

    def start(self, job: JobDoc, *, limiter: bool | None = None) -> JobRun:
        """Plan a job from where the machine is and begin it; see `plan` and `begin`."""
        return self.begin(self.plan(job, limiter=limiter))

    def plan(self, job: JobDoc, *, limiter: bool | None = None) -> PlannedRun:
        """The job's run from the machine's current position, not yet begun (a `start.joints`
        elsewhere is a JobError). Planning touches no state of the machine, so it may run beside
        the stepping (the worker does it in a thread). What JobRun refuses (JobError,
        UnreachableError) propagates."""
        return self.planned(plan_job(self.printer, job, self.driver, here=self.joints, limiter=limiter))

    def planned(self, plan: FeedPlan) -> PlannedRun:
        """The run of a plan made elsewhere (the dry run's caller planned it once)."""
        return PlannedRun(JobRun(plan, self.driver), self.joints, plan.start_joints)

    def begin(self, planned: PlannedRun) -> JobRun:
        """Begin a planned run. MachineError when a job runs, the bus is not operational, or the
        run would not start where the machine stands (the drives would be asked to jump)."""
        if self.run is not None:
            raise MachineError("a job is already running on this machine")
        if self.bus.state is not BusState.OPERATIONAL:
            raise MachineError(f"the drive bus is {self.bus.state.value}; reset the bus first")
        here = self.joints
        if not _same(planned.planned_at, here):
            raise MachineError("the machine moved after the job was planned; submit it again")
        if not stands_at(planned.start_joints, here):
            raise MachineError(
                f"the job's start.joints {list(planned.start_joints)} are not where the "
                f"machine stands ({[round(x, 4) for x in here]}); drop start to begin here"
            )
        run = planned.run
        run.set_override(self.override)
        self.run = run
        self._limiting = False
        self._halted = False
        self._settle = 0
        self.bus.restart_peak()
        return run

    def set_override(self, feed: float) -> None:
        if not (isinstance(feed, (int, float)) and 0.0 <= feed <= 2.0):
            raise ValueError(f"the operator's feed override must be a number from 0 to 2, got {feed!r}")
        self.override = float(feed)
        if self.run is not None:
            self.run.set_override(self.override)

    def pause(self) -> None:
        if self.run is not None:
            self.run.pause()

    def resume(self) -> None:
        if self.run is not None:
            self.run.resume()

    def cancel(self) -> None:
        if self.run is not None:
            self.run.cancel()

    def estop(self) -> None:
        """Quick stop on the bus; a running job halts and ends stopped."""
        self.bus.quick_stop()
        self._halt(StopReason(StopKind.HALTED, ESTOP_REASON))

    def reset_bus(self) -> None:
        """Clear faults and re-enable the drives; the machine then holds where they stand.
        BusError (from the bus) when it cannot."""
        self.bus.reset()
        if self.last_feedback is not None:
            self._hold = np.array(self.last_feedback.q_actual, dtype=float)

    def _halt(self, reason: StopReason) -> None:
        if self.run is not None and not self._halted:
            self._halted = True
            self.run.halt(reason)

    # --- the full step ------------------------------------------------------------------------

    def step(self) -> MachineStep:
        run = self.run
        if run is None:
            fb = self.bus.cycle(self._hold)
            self.last_feedback = fb
            return MachineStep(None, fb, self._bus_events(fb))

        sample = run.step()
        self._hold = sample.joints
        fb = self.bus.cycle(sample.joints)
        self.last_feedback = fb
        events = self._bus_events(fb)
        if fb.fault is not None:
            self._halt(StopReason(StopKind.HALTED, fb.fault.message, fb.fault.joint_name))
        o = sample.override_limiter
        limiting = o < 1.0 - 1e-9
        if limiting and not self._limiting:
            self._engaged = [sample.s, o]
        elif limiting and o < self._engaged[1]:
            self._engaged[1] = o
        # One event per engagement, when it ends: then it can say how far the feed came down,
        # which is what tells a real slow-down from a touch of the limiter.
        if self._limiting and (not limiting or run.outcome is not RunOutcome.RUNNING):
            s0, low = self._engaged
            events = events + (
                MachineEvent(
                    "limiter",
                    f"joint motion limiter: feed down to {100 * low:.0f} % from s = {s0:.1f} to {sample.s:.1f} mm",
                    {"override": low, "s": s0, "s_end": sample.s},
                ),
            )
            limiting = False
        self._limiting = limiting
        if run.outcome is RunOutcome.RUNNING:
            return MachineStep(sample, fb, events, run.progress)
        if fb.state is not BusState.OPERATIONAL and not fb.at_rest and self._settle < self._settle_max:
            self._settle += 1
            return MachineStep(sample, fb, events, run.progress)
        stop = run.stop
        if run.outcome is RunOutcome.STOPPED and stop is not None and stop.kind is StopKind.POSITION_LIMIT:
            events = events + (MachineEvent("position-limit", str(stop), {"s": sample.s, "joint": stop.joint}),)
        return MachineStep(sample, fb, events, run.progress, self._finish(fb))

    def hold(self, k: int) -> MachineStep:
        """k steps with no job on the machine, at once: the bus, its drives and the events (each
        with its own cycle) of k calls of `step()`, and the last step's feedback."""
        if self.run is not None:
            raise MachineError("hold: a job is running; step it")
        if k < 1:
            raise ValueError(f"hold: k must be at least 1, got {k}")
        events: list[MachineEvent] = []
        while k > 0:
            n, fb = self.bus.cycles(self._hold, k)
            k -= n
            events += self._bus_events(fb)
        self.last_feedback = fb
        return MachineStep(None, fb, tuple(events))

    def _bus_events(self, fb: BusFeedback) -> tuple[MachineEvent, ...]:
        state = fb.state
        fault = None if fb.fault is None else fb.fault.message
        if state is self._bus_state and fault == self._fault:
            return _NO_EVENTS
        out = []
        if state is not self._bus_state:
            out.append(
                MachineEvent(
                    "bus",
                    f"bus {self._bus_state.value} -> {state.value}",
                    {"from": self._bus_state.value, "to": state.value, "cycle": fb.cycle},
                )
            )
            self._bus_state = state
        if fault is not None and fault != self._fault:
            f = fb.fault
            out.append(
                MachineEvent(
                    "fault", fault, {"kind": f.kind.value, "joint": f.joint_name, "code": f.code, "cycle": f.cycle}
                )
            )
        self._fault = fault
        return tuple(out)

    def _finish(self, fb: BusFeedback) -> JobEnd:
        """End the current job; its report gains the drives' view of every joint."""
        run = self.run
        assert run is not None
        report = run.report()
        peak = self.bus.peak_following_error
        for j, entry in enumerate(report["joints"]):
            entry["actual"] = round(float(fb.q_actual[j]), 6)
            entry["peak_following_error"] = round(peak[j], 6)
        report["bus"] = {"state": fb.state.value, "fault": None if fb.fault is None else fb.fault.message}
        self.run = None
        return JobEnd(run.outcome, run.stop_reason, report, run.stop)
