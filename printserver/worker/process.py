"""The worker process of one printer: the fixed-period loop around the machine, commands in,
telemetry out.

Per cycle the loop waits for its deadline, takes the commands that have arrived (a zero-timeout
poll of the pipe), makes one full machine step and queues telemetry. While no job is on the
machine it sleeps on the pipe instead, up to IDLE_BATCH_T (a command wakes it at once), and then
makes the machine steps that fell due in one `Machine.hold`: the drives still see every cycle's
process data, an idle printer costs no wake-up per cycle, and drives at rest cost no work per
cycle either (the bus counts the cycles that repeat the last one exactly). It never waits for the
server: messages go into in-memory queues that a sender thread drains into the pipe. Progress
frames sit in a bounded queue that drops its oldest frame when full; every other message sits in
an ordered queue that is never dropped from; a sequence number keeps the two merged in order.

The server is gone when the pipe reaches EOF, when the kernel says so (SIGHUP, asked for with
PR_SET_PDEATHSIG: `printserver.worker.children`), when the parent process changes, or when no
command (pings included) has come for `heartbeat_timeout_t`; the worker then brings a running job
to a controlled stop (cancel) and exits. SIGTERM and SIGINT do the same (the job ends aborted, saying
so); the worker runs in its own process group, so that a signal to the server's group (Ctrl-C,
`timeout`) reaches only the server, which then stops its workers in order.
"""

from __future__ import annotations

import gc
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from printserver.config import PrinterConfig
from printserver.motion.run_state import RunState
from printserver.worker import children
from printserver.worker import protocol as P
from printserver.worker.loop import (
    LoopStats,
    PeriodicTimer,
    RealtimeSetup,
    beside_the_loop,
    setup_realtime,
)

# s: while nothing moves the loop wakes this often, or at once for a command (the supervisor's
# pings come every 0.5 s); what waits for a wake-up is the housekeeping (a signal, a parent gone
# without EOF, the heartbeat timeout of seconds) and drives settling after a job (a few hundred
# cycles to compute then, a few milliseconds)
IDLE_BATCH_T = 0.2
# The kernel's signal when the server dies (children.detach): a hang-up, handled as the pipe's EOF.
SERVER_DIED = signal.SIGHUP


@dataclass(frozen=True, slots=True)
class WorkerOptions:
    progress_hz: float = 50.0  # progress frame rate while a job runs
    heartbeat_timeout_t: float = 10.0  # no command for this long: the server is gone
    realtime: bool = True  # ask for SCHED_FIFO (falls back quietly)
    cpu: int | None = None  # CPU to pin to; None: the last allowed one
    spin_t: float = 100e-6  # spin this long before each deadline
    progress_queue: int = 64  # progress frames kept while the server is slow
    limiter: bool | None = None  # None: as the printer says; False: without the limiter
    inject: tuple[str, ...] = ()  # bus fault specs KIND[:JOINT]@SECONDS (simulate --inject)
    seed: int = 0  # seed of the fault injector
    stop_timeout_t: float = 30.0  # bound on the controlled stop when the server is gone
    lock_dir: str | None = None  # where NAME.lock makes this the printer's only worker
    lock_wait_t: float = 30.0  # s to wait for a worker still stopping to let go of it
    trace_dir: str | None = None  # where each job's trace goes, JOB.csv (contract 3.4); None: no trace

    def __post_init__(self) -> None:
        if not (0.0 < self.progress_hz <= 10_000.0):
            raise ValueError(f"progress_hz must be within (0, 10000], got {self.progress_hz}")
        if not (self.heartbeat_timeout_t > 0.0):
            raise ValueError(f"heartbeat_timeout_t must be positive, got {self.heartbeat_timeout_t}")
        if self.progress_queue < 1:
            raise ValueError(f"progress_queue must be at least 1, got {self.progress_queue}")


class Outbox:
    """Telemetry queues between the loop and the pipe; only the sender thread touches the pipe."""

    def __init__(
        self, conn: Connection, progress_limit: int, spare_cpus: set[int] | frozenset[int] = frozenset()
    ) -> None:
        self._conn = conn
        self._progress: deque[tuple[int, Any]] = deque(maxlen=progress_limit)
        self._ordered: deque[tuple[int, Any]] = deque()
        self._seq = 0
        self._wake = threading.Event()
        self._closing = False
        self.dropped = 0
        self.broken = False
        self._spare_cpus = set(spare_cpus)
        self._thread = threading.Thread(target=self._run, name="worker-sender", daemon=True)
        self._thread.start()

    def progress(self, msg: P.Progress) -> None:
        if len(self._progress) == self._progress.maxlen:
            self.dropped += 1
        self._seq += 1
        self._progress.append((self._seq, msg))
        self._wake.set()

    def put(self, msg: Any) -> None:
        self._seq += 1
        self._ordered.append((self._seq, msg))
        self._wake.set()

    def close(self, timeout: float = 2.0) -> None:
        """Flush what is queued (within `timeout`) and stop the sender."""
        self._closing = True
        self._wake.set()
        self._thread.join(timeout)

    def _run(self) -> None:
        beside_the_loop(self._spare_cpus)
        progress, ordered, send = self._progress, self._ordered, self._conn.send
        while True:
            self._wake.wait(0.2)
            self._wake.clear()
            try:
                while True:
                    p = progress.popleft() if progress else None
                    while ordered and (p is None or ordered[0][0] < p[0]):
                        send(ordered.popleft()[1])
                    if p is None:
                        break
                    send(p[1])
            except (OSError, EOFError, ValueError):
                self.broken = True
                return
            if self._closing:
                return


class Worker:
    def __init__(
        self,
        printer: PrinterConfig,
        conn: Connection,
        options: WorkerOptions,
        rt: RealtimeSetup,
        signals: list[int],
        spare_cpus: set[int] | frozenset[int] = frozenset(),
    ) -> None:
        """`spare_cpus`: where the threads beside the loop run (the CPUs it is not pinned to)."""
        from printserver.worker.machine import Machine

        self.printer = printer
        self.conn = conn
        self.opt = options
        self.rt = rt
        self.machine = Machine(printer, injector=self._injector())
        self.timer = PeriodicTimer(printer.step_t, spin_t=options.spin_t)
        # idle, the loop only holds the drives: it sleeps to its deadlines without spinning, so
        # a server of several printers does not burn a CPU fraction per idle printer
        self._spin_ns = self.timer.spin_ns
        self.timer.spin_ns = 0
        self.stats = LoopStats()
        self.job_stats: LoopStats | None = None
        self.job_id: str | None = None
        self.trace: Any = None  # the running job's TraceFile
        self.spare_cpus = set(spare_cpus)
        self.outbox = Outbox(conn, options.progress_queue, self.spare_cpus)
        self.decimate = max(1, round(1.0 / (options.progress_hz * printer.step_t)))
        self._since_progress = 0
        self._paused_sent = False
        self._server_gone = False
        self._planning: str | None = None  # job id being planned in the planning thread
        self._plan_requests: list[type] = []  # pause / cancel / estop that came in while it planned
        self._planned: deque[tuple[str, Any, Any, str | None]] = deque()
        self._collecting = True  # the cyclic collector was on when planning began
        self._last_cmd = time.monotonic()
        self._exit_deadline: float | None = None
        self._exit_why: str | None = None  # why a job stopped for the exit ends aborted
        self.signals = signals  # SIGTERM / SIGINT received (worker_main's handler)

    # --- telemetry helpers --------------------------------------------------------------------

    def stats_dict(self) -> dict[str, Any]:
        d = self.stats.snapshot()
        d["realtime"] = self.rt.as_dict()
        d["progress_dropped"] = self.outbox.dropped
        if self.job_stats is not None:
            d["job"] = self.job_stats.snapshot()
        return d

    def _send(self, msg: Any) -> None:
        if not self._server_gone:
            self.outbox.put(msg)

    def _event(self, kind: str, message: str, data: dict | None = None) -> None:
        self._send(P.Event(kind, message, self.job_id, data or {}))

    def _standing(self) -> None:
        self._send(P.Standing(self.machine.joints, self.machine.position))

    # --- commands -----------------------------------------------------------------------------

    def _idle(self) -> bool:
        """No job on the machine, none being planned, no stop under way: the bus only holds."""
        return (
            self.job_id is None
            and self._planning is None
            and not self._planned
            and self._exit_deadline is None
            and not self.signals
            and not self._server_gone
        )

    def _poll(self) -> None:
        conn = self.conn
        try:
            while conn.poll(0):
                self._handle(conn.recv())
                self._last_cmd = time.monotonic()
        except (EOFError, OSError):
            self._server_lost("the server closed the pipe")

    def _handle(self, cmd: Any) -> None:
        m = self.machine
        if isinstance(cmd, P.Ping):
            self._send(P.Pong(cmd.seq, self.stats_dict()))
        elif isinstance(cmd, P.StartJob):
            self._start(cmd)
        elif isinstance(cmd, (P.PauseJob, P.ResumeJob, P.CancelJob)):
            if cmd.job_id == self._planning and self.job_id is None:
                self._plan_requests.append(type(cmd))
            elif cmd.job_id != self.job_id:
                self._event("command", f"{type(cmd).__name__} ignored: job {cmd.job_id} is not running")
            elif isinstance(cmd, P.PauseJob):
                m.pause()
            elif isinstance(cmd, P.ResumeJob):
                m.resume()
                self._paused_sent = False
                self._send(P.JobResumed(cmd.job_id))
            else:
                m.cancel()
        elif isinstance(cmd, P.SetOverride):
            try:
                m.set_override(float(cmd.feed))
            except (ValueError, TypeError) as e:
                self._event("command", f"override refused: {e}")
        elif isinstance(cmd, P.EmergencyStop):
            if self._planning is not None and self.job_id is None:
                # the spooler has the job processing already: it must end as an estopped job does
                self._plan_requests.append(P.EmergencyStop)
            m.estop()
            self._event("estop", "emergency stop: quick stop on the drive bus")
        elif isinstance(cmd, P.ResetBus):
            from printserver.drivers.bus.drive_bus import BusError

            try:
                m.reset_bus()
            except BusError as e:
                self._event("bus", f"bus reset failed: {e}")
            self._standing()
        elif isinstance(cmd, P.Shutdown):
            self._stop_job_and_exit()
        else:
            self._event("command", f"unknown command {type(cmd).__name__} ignored")

    def _start(self, cmd: P.StartJob) -> None:
        busy = self.job_id or self._planning
        if busy is not None:
            self._send(
                P.JobEnded(cmd.job_id, P.JobOutcome.ABORTED, f"printer {self.printer.name} is busy with job {busy}", {})
            )
            return
        # planning a long job takes far longer than a period: it runs beside the loop, which
        # keeps cycling the bus and answering (estop included) meanwhile
        self._planning = cmd.job_id
        # The cyclic collector waits until `_begin`: a big job's planning makes objects by the
        # hundred thousand, which it would walk again and again as they pile up (in whichever
        # thread allocates next, the loop's too), and a full pass over them when re-enabled.
        self._collecting = gc.isenabled()
        gc.disable()
        self._plan_requests = []
        threading.Thread(target=self._plan, args=(cmd,), name="worker-planner", daemon=True).start()

    def _injector(self) -> Any:
        if not self.opt.inject:
            return None
        from printserver.drivers.bus.faults import FaultInjector

        return FaultInjector(list(self.opt.inject), seed=self.opt.seed)

    def _plan(self, cmd: P.StartJob) -> None:
        """The planning thread: the door's plan when it fits where the machine stands, else parse
        and plan the document; hand the run to the loop."""
        from printserver.jobdoc import parse_job
        from printserver.worker.machine import Machine

        machine = self.machine
        beside_the_loop(self.spare_cpus)
        try:
            if self.opt.inject:
                # injected faults are timed in the job's motion time, as in the dry run: the job
                # gets a machine whose bus (and injector) starts with it, where the old one stands
                machine = Machine(self.printer, injector=self._injector(), joints=machine.joints)
            plan = self._door_plan(cmd, machine.joints)
            if plan is not None:
                planned = machine.planned(plan)
            else:
                job = parse_job(cmd.document, max_moves=self.printer.spool.max_moves)
                planned = machine.plan(job, limiter=self.opt.limiter)
            # The override as it is, here: on a big job its zones take milliseconds to rescale,
            # which the loop's `begin` then need not (unless it changes meanwhile).
            planned.run.set_override(self.machine.override)
            self._planned.append((cmd.job_id, machine, planned, None))
        except ValueError as e:  # JobError, UnreachableError, FaultSpecError are ValueErrors
            self._planned.append((cmd.job_id, machine, None, str(e)))
        except Exception as e:
            self._planned.append((cmd.job_id, machine, None, f"planning failed: {type(e).__name__}: {e}"))

    def _door_plan(self, cmd: P.StartJob, here: tuple[float, ...]) -> Any:
        """The door's plan of the job (`plans.usable` from `here`), else None. A worker told to
        run without the limiter (a comparison run) plans for itself: the door plans as the
        printer says."""
        from printserver.worker import plans

        if cmd.plan is None or self.opt.limiter is not None:
            return None
        found = plans.read_plan(cmd.plan, self.printer)
        if found is None or not plans.usable(found[0].start_joints, found[1], here):
            return None
        return found[0]

    def _begin(self) -> None:
        """In the loop: begin the job the planning thread has planned (or say why not)."""
        from printserver.worker.machine import MachineError

        job_id, machine, planned, error = self._planned.popleft()
        self._planning = None
        # What the planning made is long-lived (the job's run): freezing it keeps the collector,
        # enabled again, from ever walking it (a pass over a big job costs milliseconds of cycles).
        gc.freeze()
        if self._collecting:
            gc.enable()
        requests, self._plan_requests = self._plan_requests, []
        if error is None and P.EmergencyStop in requests:
            from printserver.worker.machine import ESTOP_REASON

            self._send(P.JobEnded(job_id, P.JobOutcome.STOPPED, f"{ESTOP_REASON} before it started", {}))
            return
        if error is None and P.CancelJob in requests:
            self._send(P.JobEnded(job_id, P.JobOutcome.CANCELED, "canceled before it started", {}))
            return
        if error is None and machine is not self.machine:
            if machine.joints != self.machine.joints:
                error = "the machine moved after the job was planned; submit it again"
            machine.set_override(self.machine.override)
        if error is None:
            try:
                machine.begin(planned)
                self.machine = machine
            except MachineError as e:
                error = str(e)
        if error is not None:
            self._send(P.JobEnded(job_id, P.JobOutcome.ABORTED, error, {}))
            return
        self.job_id = job_id
        self.job_stats = LoopStats()
        self.timer.spin_ns = self._spin_ns
        self._since_progress = self.decimate  # first frame on the first step
        self._paused_sent = False
        self._send(P.JobStarted(job_id))
        self._open_trace(job_id)
        for r in requests:
            if r is P.PauseJob:
                self.machine.pause()
            elif r is P.ResumeJob:
                self.machine.resume()

    def _open_trace(self, job_id: str) -> None:
        if self.opt.trace_dir is None:
            return
        from pathlib import Path

        from printserver.worker.trace import TraceFile

        try:
            self.trace = TraceFile(Path(self.opt.trace_dir) / f"{job_id}.csv", [j.name for j in self.printer.joints])
        except OSError as e:
            self._event("trace", f"no trace of job {job_id}: {e}")

    def _trace_step(self, st: Any) -> None:
        s = st.sample
        try:
            # A hold at standstill adds no rows: an operator's pause may last hours.
            if s is not None and s.state is not RunState.PAUSED:
                self.trace.add(s, st.feedback.q_actual)
            if st.ended is not None:
                self.trace.close()
                self.trace = None
        except OSError as e:  # a full disk must not stop the motion: the job goes on without its trace
            self._event("trace", f"the trace of job {self.job_id} was dropped: {e}")
            self.trace = None

    def _server_lost(self, why: str) -> None:
        if not self._server_gone:
            self._server_gone = True
            print(f"worker {self.printer.name}: {why}; stopping", file=sys.stderr)
            self._stop_job_and_exit(why)

    def _signaled(self, signum: int) -> None:
        why = f"the worker got {signal.Signals(signum).name}"
        self._event("signal", f"{why}: a controlled stop, then it exits")
        self._stop_job_and_exit(f"{why} during the job (controlled stop)")

    def _stop_job_and_exit(self, why: str | None = None) -> None:
        if self.job_id is not None:
            self.machine.cancel()
            self._exit_why = self._exit_why or why
        if self._exit_deadline is None:
            self._exit_deadline = time.monotonic() + self.opt.stop_timeout_t

    # --- the loop -----------------------------------------------------------------------------

    def _progress(self, s: Any, progress: float) -> None:
        self.outbox.progress(
            P.Progress(
                self.job_id or "",
                s.state,
                float(progress),
                float(s.s),
                float(s.speed),
                float(s.set_speed),
                float(s.override_operator),
                float(s.override_limiter),
                tuple(s.joints.tolist()),
                tuple(s.position.tolist()),
                float(s.t),
            )
        )

    def _after_step(self, st: Any) -> None:
        for ev in st.events:
            self._event(ev.kind, ev.message, ev.data)
        if self.trace is not None:
            self._trace_step(st)
        s = st.sample
        if s is not None and not self._server_gone:
            self._since_progress += 1
            holds = not self._paused_sent and s.state is RunState.PAUSED
            # The step that reaches standstill is always reported, ahead of JobPaused, so the
            # spooler stores where the job holds rather than a frame from a few steps before.
            if self._since_progress >= self.decimate or st.ended is not None or holds:
                self._since_progress = 0
                self._progress(s, st.progress)
            if holds:
                self._paused_sent = True
                run = self.machine.run
                self._send(P.JobPaused(self.job_id or "", run.pause_reason if run is not None else None))
        if st.ended is not None:
            end = st.ended
            report = dict(end.report)
            if self.job_stats is not None:
                report["timing"] = self.job_stats.snapshot() | {"realtime": self.rt.as_dict()}
            outcome, reason = P.JobOutcome(end.outcome.name.lower()), end.reason
            if outcome is P.JobOutcome.CANCELED and self._exit_why is not None:
                # stopped because the worker is going away, not by the operator
                outcome, reason = P.JobOutcome.ABORTED, self._exit_why
            self._send(P.JobEnded(self.job_id or "", outcome, reason, report))
            self._standing()
            self.job_id = None
            self.job_stats = None
            self.timer.spin_ns = 0
            gc.unfreeze()
            gc.collect()
            gc.freeze()
            # the collection ran outside any cycle's budget; pace on from a fresh deadline
            self.timer.rebase()

    def run(self) -> int:
        m = self.machine
        self._send(P.Ready(self.printer.name, os.getpid(), tuple(m.joints), m.position))
        gc.freeze()
        timer, stats, period = self.timer, self.stats, self.timer.period_ns
        housekeeping = 0
        while True:
            if self._idle():
                # Nothing moves: sleep on the pipe (a command wakes the loop at once), then run
                # the bus cycles that fell due meanwhile back to back, so the drives still get
                # their process data and count their watchdogs in cycles, without a wake-up each.
                due_ns = timer.next_deadline_ns
                try:
                    self.conn.poll(IDLE_BATCH_T)
                except (EOFError, OSError):
                    pass  # the _poll below finds out
                n = max(1, (time.monotonic_ns() - due_ns) // period + 1)
                stats.cycles += n
                self._after_step(self.machine.hold(n))
                timer.rebase()
            else:
                late = timer.wait()
                stats.record(late, period)
                if self.job_stats is not None:
                    self.job_stats.record(late, period)
                n = 1
                self._after_step(self.machine.step())
            if not self._server_gone:
                self._poll()
            if self._planned:
                self._begin()
            housekeeping += n
            if housekeeping >= 100:
                housekeeping = 0
                if self._exit_deadline is None:
                    if self.signals and self.signals[0] == SERVER_DIED and not children.server_alive():
                        self._server_lost(f"the server died ({SERVER_DIED.name})")
                    elif self.signals:
                        self._signaled(self.signals[0])
                    elif not children.server_alive():
                        self._server_lost("the parent process is gone")
                    elif time.monotonic() - self._last_cmd > self.opt.heartbeat_timeout_t:
                        self._server_lost("no heartbeat from the server")
            if self._exit_deadline is not None and (self.job_id is None or time.monotonic() > self._exit_deadline):
                break
        if self.job_id is not None:  # the controlled stop did not finish in time
            self.machine.estop()
        if not self._server_gone:
            self.outbox.close()
        return 128 + self.signals[0] if self.signals else 0  # as a shell reports a signal


def hold_printer(name: str, lock_dir: str, wait_t: float) -> str | None:
    """Take the printer's lock, `lock_dir/NAME.lock`, for the life of this process (the kernel
    lets go of it when the process ends, however it ends): two processes never drive one bus, even
    when a restarted server starts a worker while the last one is still stopping. Waits up to
    `wait_t` for such a worker; None when held, else why not."""
    import fcntl

    path = os.path.join(lock_dir, f"{name}.lock")
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    end = time.monotonic() + wait_t
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if time.monotonic() > end:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "another process"
                os.close(fd)
                return f"printer {name} is driven by another worker (pid {holder} holds {path}); stop it first"
            time.sleep(0.05)
    os.ftruncate(fd, 0)
    os.pwrite(fd, str(os.getpid()).encode(), 0)
    return None  # fd stays open, unclosed: the lock lives as long as this process


def worker_main(printer_data: dict[str, Any], conn: Connection, options: WorkerOptions) -> None:
    """Process entry point (multiprocessing spawn target)."""
    signals: list[int] = []
    for sig in (signal.SIGTERM, signal.SIGINT, SERVER_DIED):
        # Noted here, acted on by the loop: a controlled stop needs the loop to keep cycling.
        signal.signal(sig, lambda signum, _frame: signals.append(signum))
    # The handlers first: the server's death may signal us the moment we ask for it.
    children.detach(SERVER_DIED)
    printer = PrinterConfig.model_validate(printer_data)
    if options.lock_dir is not None:
        busy = hold_printer(printer.name, options.lock_dir, options.lock_wait_t)
        if busy is not None:
            conn.send(P.Event("fault", f"worker of printer {printer.name} cannot start: {busy}"))
            conn.close()
            sys.exit(1)
    allowed = os.sched_getaffinity(0)  # before the loop's thread is pinned to one of them
    rt = setup_realtime(want_fifo=options.realtime, cpu=options.cpu)
    # a thread holding the GIL (the planner, the sender) gives it up after this long when the
    # loop wants it back; Python's default of 5 ms would be five periods
    sys.setswitchinterval(0.0005)
    try:
        worker = Worker(printer, conn, options, rt, signals, allowed - set(rt.cpus))
    except Exception as e:  # a printer or bus the machine cannot be built from: say why, then go
        conn.send(P.Event("fault", f"worker of printer {printer.name} cannot start: {type(e).__name__}: {e}"))
        conn.close()
        sys.exit(1)
    try:
        code = worker.run()
    except Exception as e:  # the motion core failed: say so, then let the supervisor restart us
        worker.machine.estop()
        msg = f"worker error: {type(e).__name__}: {e}"
        worker._event("fault", msg)
        if worker.job_id is not None:
            worker._send(P.JobEnded(worker.job_id, P.JobOutcome.ABORTED, msg, {}))
        worker.outbox.close()
        raise
    conn.close()
    sys.exit(code)
