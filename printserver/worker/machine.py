"""One printer's machine: the job run (profile, path, limiter, kinematics) and the drive bus, stepped
together, one full step per call.

Pure: no clock, no I/O. The same object runs inside the real-time worker (one step per period),
inside the dry run (as fast as it goes) and in the tests, so every one of them sees the same bus.

- Between jobs the bus keeps cycling, holding the last commanded position.
- A bus fault halts the run (a controlled stop on the path) with the fault's own reason, which
  names the joint.
- Emergency stop: the drives quick-stop by themselves (CiA 402 quick stop), so the trajectory is
  abandoned at once and the job ends stopped; after `reset_bus()` the machine holds where the
  drives actually came to rest, so nothing jumps when they are re-enabled.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from drivers.bus.drive_bus import BusConfig, BusFeedback, DriveBus
from drivers.registry import make_driver
from printserver.config import PrinterConfig
from printserver.jobdoc import JobDoc
from printserver.motion.job_run import JobRun, RunOutcome, StepSample

ESTOP_REASON = "emergency stop"


@dataclass(frozen=True, slots=True)
class MachineEvent:
    kind: str          # "limiter", "position-limit", "bus", "fault", "estop"
    message: str
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class JobEnd:
    outcome: RunOutcome        # COMPLETED, STOPPED or CANCELED
    reason: str | None
    report: dict[str, Any]


@dataclass(slots=True)
class MachineStep:
    """What one full step produced. `sample` is None while no job runs."""

    sample: StepSample | None
    feedback: BusFeedback
    events: tuple[MachineEvent, ...]
    progress: float = 0.0           # 0..1 of the path length
    ended: JobEnd | None = None     # on the step the job ended


_NO_EVENTS: tuple[MachineEvent, ...] = ()


class Machine:
    """The composed machine of one printer; `step()` is the whole per-period work."""

    def __init__(self, printer: PrinterConfig, *, injector: Any = None) -> None:
        self.printer = printer
        self.driver = make_driver(printer)
        self.joint_names = tuple(j.name for j in printer.joints)
        self.bus = DriveBus(list(self.joint_names), printer.step_t, BusConfig.from_dict(printer.bus),
                            injector=injector)
        self._hold = tuple(float(x) for x in printer.printer.home)
        self.bus.bring_up(list(self._hold))
        self._bus_state = self.bus.state
        self._fault: str | None = None
        self.override = 1.0
        self.run: JobRun | None = None
        self._estopped = False
        self._limiting = False
        self._stop_reason: str | None = None
        self._peak_fe = [0.0] * len(self.joint_names)
        self.last_feedback: BusFeedback | None = None

    # --- queries ------------------------------------------------------------------------------

    @property
    def joints(self) -> tuple[float, ...]:
        """The commanded joint position (deg / mm) the machine is at or holding."""
        return self._hold

    @property
    def position(self) -> tuple[float, float, float]:
        p = self.driver.forward(self._hold)
        return (float(p.xyz[0]), float(p.xyz[1]), float(p.xyz[2]))

    @property
    def busy(self) -> bool:
        return self.run is not None

    # --- commands -----------------------------------------------------------------------------

    def start(self, job: JobDoc, *, limiter: Any = None) -> JobRun:
        """Begin a job from where the machine is. Raises RuntimeError when one is running or the
        bus is not operational; whatever JobRun refuses (JobError, ValueError) propagates."""
        if self.run is not None:
            raise RuntimeError("a job is already running on this machine")
        if self.bus.fault is not None or self._estopped:
            raise RuntimeError(f"the drive bus is not operational ({self.bus.state.value}); reset it first")
        run = JobRun(self.printer, job, driver=self.driver, limiter=limiter, start_joints=list(self._hold))
        run.set_override(self.override)
        self.run = run
        self._limiting = False
        self._stop_reason = None
        self._peak_fe = [0.0] * len(self.joint_names)
        return run

    def set_override(self, feed: float) -> None:
        if not (0.0 <= feed <= 2.0):
            raise ValueError(f"feed override must be within 0 and 2, got {feed}")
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
        """Quick stop on the bus; the job, if any, ends stopped on the next step."""
        self.bus.quick_stop()
        self._estopped = True

    def reset_bus(self) -> None:
        self.bus.reset()
        self._estopped = False
        if self.last_feedback is not None:
            self._hold = tuple(float(x) for x in self.last_feedback.q_actual)

    # --- the full step ------------------------------------------------------------------------

    def step(self) -> MachineStep:
        run = self.run
        if run is None or self._estopped:
            fb = self.bus.cycle(list(self._hold))
            self.last_feedback = fb
            events = self._bus_events(fb)
            if run is None:
                return MachineStep(None, fb, events)
            return MachineStep(None, fb, events, run.progress, self._finish(ESTOP_REASON))

        sample = run.step()
        self._hold = tuple(sample.joints)
        fb = self.bus.cycle(list(self._hold))
        self.last_feedback = fb
        fe = fb.following_error
        peak = self._peak_fe
        for i in range(len(peak)):
            e = abs(fe[i])
            if e > peak[i]:
                peak[i] = e
        events = self._bus_events(fb)
        if fb.fault is not None and run.outcome is RunOutcome.RUNNING and self._stop_reason is None:
            self._stop_reason = str(fb.fault)
            run.halt(self._stop_reason)
        limiting = sample.override_limiter < 1.0 - 1e-9
        if limiting != self._limiting:
            self._limiting = limiting
            if limiting:
                events = events + (MachineEvent("limiter", "joint motion limiter engaged",
                                                {"override": sample.override_limiter, "s": sample.s}),)
        if run.outcome is not RunOutcome.RUNNING:
            reason = run.stop_reason
            if run.outcome is RunOutcome.STOPPED and reason and "position limit" in reason:
                events = events + (MachineEvent("position-limit", reason, {"s": sample.s}),)
            return MachineStep(sample, fb, events, run.progress, self._finish(None))
        return MachineStep(sample, fb, events, run.progress)

    def _bus_events(self, fb: BusFeedback) -> tuple[MachineEvent, ...]:
        state = self.bus.state
        fault = None if fb.fault is None else str(fb.fault)
        if state == self._bus_state and fault == self._fault:
            return _NO_EVENTS
        out = []
        if state != self._bus_state:
            out.append(MachineEvent("bus", f"bus {self._bus_state.value} -> {state.value}",
                                    {"from": self._bus_state.value, "to": state.value, "cycle": fb.cycle}))
            self._bus_state = state
        if fault is not None and fault != self._fault:
            out.append(MachineEvent("fault", fault, {"cycle": fb.cycle}))
        self._fault = fault
        return tuple(out)

    def _finish(self, estop_reason: str | None) -> JobEnd:
        """End the current job and build its report, with the bus's view of every joint."""
        run = self.run
        assert run is not None
        report = run.report()
        outcome = run.outcome
        if estop_reason is not None:
            outcome = RunOutcome.STOPPED
            report["completed"] = False
            report["stop_reason"] = estop_reason
        elif self._stop_reason is not None:
            report["stop_reason"] = self._stop_reason
        q_act = self.last_feedback.q_actual if self.last_feedback is not None else self._hold
        for j, entry in enumerate(report.get("joints", [])):
            entry["peak_following_error"] = round(self._peak_fe[j], 6)
            entry["actual"] = round(float(q_act[j]), 6)
        report["bus"] = {"state": self.bus.state.value,
                         "peak_following_error": round(max(self._peak_fe, default=0.0), 6)}
        self.run = None
        return JobEnd(outcome, report.get("stop_reason"), report)
