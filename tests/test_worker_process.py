"""Real worker processes started by the supervisor: jobs, commands, telemetry, crashes.

One worker of the cartesian demo printer serves most tests (spawning one costs about a second);
jobs are short square paths at moderate feed, so each runs for about a second of real time.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from printserver.config import demo_printer
from printserver.worker import protocol as P
from printserver.worker.process import WorkerOptions, worker_main
from printserver.worker.supervisor import _CTX, WorkerHandle, WorkerStartError

from live import wait_for

FEED = 100.0
ACCEL = 3000.0  # cartesian demo printer's S-curve acceleration


def square(side: float = 40.0, feed: float = FEED) -> dict:
    """A closed square from the cartesian printer's home [0, 0, 0]."""
    pts = [[side, 0.0, 0.0], [side, side, 0.0], [0.0, side, 0.0], [0.0, 0.0, 0.0]]
    return {"name": "square", "printer": "cartesian", "feed": feed, "moves": [{"type": "line", "to": p} for p in pts]}


class Inbox:
    """Everything the worker said, with waits on conditions over it."""

    def __init__(self) -> None:
        self.msgs: list = []
        self.exits: list = []
        self.cv = threading.Condition()

    def on_message(self, msg) -> None:
        with self.cv:
            self.msgs.append(msg)
            self.cv.notify_all()

    def on_exit(self, code) -> None:
        with self.cv:
            self.exits.append(code)
            self.cv.notify_all()

    def wait(self, pred, timeout: float = 20.0):
        with self.cv:
            ok = self.cv.wait_for(lambda: pred(self), timeout)
        assert ok, f"condition not met within {timeout} s; last messages: {self.msgs[-5:]}"
        return ok

    def of(self, cls, job_id: str | None = None) -> list:
        with self.cv:
            return [m for m in self.msgs if isinstance(m, cls) and (job_id is None or m.job_id == job_id)]

    def ended(self, job_id: str) -> P.JobEnded:
        self.wait(lambda ib: ib.of(P.JobEnded, job_id))
        return self.of(P.JobEnded, job_id)[0]


@pytest.fixture(scope="module")
def worker():
    ib = Inbox()
    h = WorkerHandle(demo_printer("cartesian"), ib.on_message, ib.on_exit, options=WorkerOptions(progress_hz=50.0))
    h.start()
    yield h, ib
    h.stop()


def test_job_runs_to_completion_with_decimated_progress(worker):
    h, ib = worker
    assert h.alive and h.pid is not None
    h.send(P.StartJob("run1", square()))
    end = ib.ended("run1")
    assert end.outcome is P.JobOutcome.COMPLETED, end
    assert end.reason is None
    frames = ib.of(P.Progress, "run1")
    assert ib.of(P.JobStarted, "run1")
    # 50 Hz of motion time at Ts = 1 ms: one frame every 20 steps, plus the final one
    duration = end.report["duration_s"]
    expected = duration * 50.0
    assert expected * 0.9 - 2 <= len(frames) <= expected + 2, (len(frames), duration)
    ts = [f.t for f in frames]
    assert ts == sorted(ts)
    gaps = [b - a for a, b in zip(ts, ts[1:-1])]
    assert all(abs(g - 0.02) < 1e-6 for g in gaps), gaps[:5]
    assert frames[-1].progress == pytest.approx(1.0, abs=1e-6)
    assert end.report["distance_mm"] == pytest.approx(160.0, rel=1e-3)
    # the bus's view is in the report, and the loop's timing of this job
    for j in end.report["joints"]:
        assert "peak_following_error" in j and j["peak_following_error"] >= 0.0
    timing = end.report["timing"]
    assert timing["cycles"] >= round(duration / 0.001) - 1
    lat = timing["lateness_us"]
    assert 0.0 <= lat["p50"] <= lat["p99"] <= lat["max"]


def test_pause_stops_on_the_path_and_resume_continues_from_there(worker):
    h, ib = worker
    h.send(P.StartJob("pause1", square()))
    ib.wait(lambda ib: len(ib.of(P.Progress, "pause1")) >= 15)  # about 0.3 s into the job
    h.send(P.PauseJob("pause1"))
    ib.wait(lambda ib: ib.of(P.JobPaused, "pause1"))
    n_at_pause = len(ib.of(P.Progress, "pause1"))
    ib.wait(lambda ib: len(ib.of(P.Progress, "pause1")) >= n_at_pause + 10)  # 0.2 s of the hold, seen
    held = [f for f in ib.of(P.Progress, "pause1")[n_at_pause - 1 :]]
    assert all(f.state is P.RunState.PAUSED for f in held[1:])
    s_hold = held[-1].s
    assert all(f.s == pytest.approx(s_hold, abs=1e-9) and f.speed == pytest.approx(0.0, abs=1e-6) for f in held[1:])
    # the hold happened on the path: the machine stands on the square's edge
    x, y, _ = held[-1].position
    assert min(abs(x), abs(y), abs(x - 40.0), abs(y - 40.0)) < 1e-3
    h.send(P.ResumeJob("pause1"))
    end = ib.ended("pause1")
    assert end.outcome is P.JobOutcome.COMPLETED
    after = [f for f in ib.of(P.Progress, "pause1") if f.s > s_hold + 1e-9]
    assert after, "no progress after resume"
    assert ib.of(P.JobResumed, "pause1")
    # continued from exactly the hold point: s grows from s_hold, never jumps back or ahead
    assert after[0].s - s_hold < FEED * 0.02 + 1e-6
    assert end.report["distance_mm"] == pytest.approx(160.0, rel=1e-3)


def test_cancel_ends_canceled_after_a_controlled_stop(worker):
    h, ib = worker
    h.send(P.StartJob("cancel1", square(side=100.0, feed=200.0)))
    ib.wait(lambda ib: any(f.speed > 150.0 for f in ib.of(P.Progress, "cancel1")))
    h.send(P.CancelJob("cancel1"))
    end = ib.ended("cancel1")
    assert end.outcome is P.JobOutcome.CANCELED
    frames = ib.of(P.Progress, "cancel1")
    assert frames[-1].speed == pytest.approx(0.0, abs=1e-3)
    assert frames[-1].progress < 1.0
    # a controlled stop: the speed falls no faster than the S-curve's acceleration allows
    for a, b in zip(frames, frames[1:]):
        assert a.speed - b.speed <= ACCEL * (b.t - a.t) * 1.05 + 1e-6


def test_override_changes_the_speed_smoothly(worker):
    h, ib = worker
    h.send(P.StartJob("ovr1", square(side=100.0, feed=200.0)))
    ib.wait(lambda ib: sum(f.speed > 199.0 for f in ib.of(P.Progress, "ovr1")) >= 3)
    h.send(P.SetOverride(0.5))
    ib.wait(
        lambda ib: any(f.override_operator == 0.5 and abs(f.speed - 100.0) < 1.0 for f in ib.of(P.Progress, "ovr1"))
    )
    h.send(P.SetOverride(1.0))
    end = ib.ended("ovr1")
    assert end.outcome is P.JobOutcome.COMPLETED
    frames = ib.of(P.Progress, "ovr1")
    for a, b in zip(frames, frames[1:]):
        assert abs(b.speed - a.speed) <= ACCEL * (b.t - a.t) * 1.05 + 1e-6, (a, b)


def test_estop_quick_stops_and_bus_reset_brings_the_machine_back(worker):
    h, ib = worker
    h.send(P.StartJob("estop1", square(side=100.0, feed=200.0)))
    ib.wait(lambda ib: len(ib.of(P.Progress, "estop1")) >= 10)
    h.send(P.EmergencyStop())
    end = ib.ended("estop1")
    assert end.outcome is P.JobOutcome.STOPPED
    assert "emergency stop" in end.reason
    assert any(e.kind == "estop" for e in ib.of(P.Event))
    assert any(e.kind == "bus" and e.data.get("to") == "quick stop" for e in ib.of(P.Event))
    assert end.report["bus"]["state"] == "quick stop"
    # a new job is refused until the bus is reset
    h.send(P.StartJob("estop2", square(side=10.0)))
    refused = ib.ended("estop2")
    assert refused.outcome is P.JobOutcome.ABORTED and "reset" in refused.reason
    # Where the job left the machine, and where it stands once the drives are re-enabled where
    # they came to rest: the spooler's door plans the next job from there.
    standing = len(ib.of(P.Standing))
    assert ib.of(P.Standing)[-1].joints == ib.of(P.Progress, "estop1")[-1].joints
    h.send(P.ResetBus())
    ib.wait(lambda ib: len(ib.of(P.Standing)) > standing)
    # The job ends once every drive reports standstill (under 0.01 mm/s), and the position loop
    # may still creep a count or two (1e-4 mm each) before the reset.
    assert ib.of(P.Standing)[-1].joints == pytest.approx([j["actual"] for j in end.report["joints"]], abs=3e-4)
    # the machine holds where the drives came to rest: a job from there runs through
    h.send(
        P.StartJob(
            "estop3",
            {"name": "back", "printer": "cartesian", "feed": 200.0, "moves": [{"type": "line", "to": [0.0, 0.0, 0.0]}]},
        )
    )
    assert ib.ended("estop3").outcome is P.JobOutcome.COMPLETED


def test_stats_are_sane(worker):
    h, ib = worker
    n = len(ib.of(P.Pong))
    # The first test of the module on its xdist worker may find this worker just started: wait
    # for a second of cycles rather than assume earlier tests gave it one.
    ib.wait(lambda ib: len(ib.of(P.Pong)) > n + 1 and ib.of(P.Pong)[-1].stats["cycles"] > 1000, timeout=30.0)
    st = ib.of(P.Pong)[-1].stats
    assert st == h.last_stats
    assert 0 <= st["overruns"] <= st["cycles"]
    lat = st["lateness_us"]
    assert 0.0 <= lat["p50"] <= lat["p99"] <= lat["max"]
    assert st["realtime"]["scheduler"] in ("SCHED_FIFO", "SCHED_OTHER")


def test_a_busy_printer_refuses_a_second_job_and_bad_documents_are_aborted(worker):
    h, ib = worker
    h.send(P.StartJob("busy1", square(side=20.0)))
    h.send(P.StartJob("busy2", square()))
    h.send(P.StartJob("bad1", {"name": "x", "moves": [{"type": "spline"}]}))
    second = ib.ended("busy2")
    assert second.outcome is P.JobOutcome.ABORTED and "busy" in second.reason
    bad = ib.ended("bad1")
    assert bad.outcome is P.JobOutcome.ABORTED and bad.reason
    assert ib.ended("busy1").outcome is P.JobOutcome.COMPLETED
    h.send(P.SetOverride(float("nan")))
    ib.wait(lambda ib: any(e.kind == "command" and "override" in e.message for e in ib.of(P.Event)))


def test_sigkill_is_seen_and_a_fresh_worker_comes_up():
    ib = Inbox()
    h = WorkerHandle(demo_printer("two-link"), ib.on_message, ib.on_exit)
    h.start()
    try:
        first = h.pid
        os.kill(first, signal.SIGKILL)
        ib.wait(lambda ib: ib.exits, timeout=5.0)
        assert ib.exits == [-signal.SIGKILL]
        ib.wait(lambda ib: len(ib.of(P.Ready)) == 2 and h.alive, timeout=30.0)
        assert h.pid != first and ib.of(P.Ready)[-1].pid == h.pid
    finally:
        h.stop()
    assert not h.alive


def test_closing_the_server_side_stops_the_job_and_the_worker_exits():
    parent, child = _CTX.Pipe(duplex=True)
    proc = _CTX.Process(
        target=worker_main, args=(demo_printer("cartesian").model_dump(), child, WorkerOptions()), daemon=True
    )
    proc.start()
    child.close()
    try:
        assert parent.poll(30.0)
        assert isinstance(parent.recv(), P.Ready)
        parent.send(P.StartJob("orphan", square(side=200.0, feed=20.0)))  # 40 s of motion
        while True:
            msg = parent.recv()
            if isinstance(msg, P.Progress) and msg.speed > 10.0:
                break
        parent.close()
        # a controlled stop from 20 mm/s takes milliseconds; the worker must be gone long before
        # the 40 s job could have completed
        proc.join(15.0)
        assert proc.exitcode == 0
    finally:
        if proc.is_alive():
            proc.kill()
            proc.join()


def test_a_worker_that_cannot_build_its_machine_fails_start_with_the_reason():
    bad = demo_printer("cartesian").model_copy(update={"bus": {"watchdog_cyclez": 5}})
    ib = Inbox()
    h = WorkerHandle(bad, ib.on_message, ib.on_exit)
    before = set(threading.enumerate())
    with pytest.raises(WorkerStartError, match="watchdog_cyclez"):
        h.start()
    assert not h.alive
    ib.wait(lambda ib: ib.exits == [1], timeout=10.0)
    # Only a generation's reader thread can respawn a worker, after on_exit: once this handle's
    # readers have ended, what follows the death is decided; a respawn would start a new one.
    wait_for(
        lambda: not [t for t in set(threading.enumerate()) - before if t.name.endswith("-reader")],
        10.0,
        "the reader to decide",
    )
    assert ib.exits == [1] and h.pid is None and h.restarts == 0  # died before Ready: no respawn loop


def test_a_host_stall_delays_cycles_but_changes_nothing_of_the_motion(worker):
    from printserver.jobdoc import parse_job
    from printserver.worker.machine import Machine

    h, ib = worker
    doc = square(side=30.0)
    h.send(P.StartJob("stall1", doc))
    ib.wait(lambda ib: len(ib.of(P.Progress, "stall1")) >= 10)
    os.kill(h.pid, signal.SIGSTOP)  # the VM loses the CPU for 150 ms
    time.sleep(0.15)
    os.kill(h.pid, signal.SIGCONT)
    end = ib.ended("stall1")
    assert end.outcome is P.JobOutcome.COMPLETED, end.reason
    assert end.report["timing"]["overruns"] >= 1
    assert end.report["bus"] == {"state": "operational", "fault": None}
    # the same job on an unpaced machine in this process: identical motion and bus response
    m = Machine(demo_printer("cartesian"))
    m.start(parse_job(doc))
    while (st := m.step()).ended is None:
        pass
    ref = st.ended.report
    for key in ("duration_s", "distance_mm", "violations", "joints"):
        assert end.report[key] == ref[key], key


def test_cancel_right_after_start_ends_canceled_without_motion(worker):
    h, ib = worker
    h.send(P.StartJob("early1", square(side=50.0)))
    h.send(P.CancelJob("early1"))  # arrives while the job is planned (or just begun)
    end = ib.ended("early1")
    assert end.outcome is P.JobOutcome.CANCELED
    frames = ib.of(P.Progress, "early1")
    assert all(f.speed < 5.0 for f in frames)
    # the machine is still where it was: a job from there runs through
    h.send(P.StartJob("early2", square(side=10.0)))
    assert ib.ended("early2").outcome is P.JobOutcome.COMPLETED


def test_estop_while_a_job_is_planned_ends_it_stopped_not_aborted(worker):
    """The spooler shows a job processing from the moment it hands it over; an estop that comes
    while the worker still plans it (a long job takes a while) must leave it stopped with the
    estop's reason, as for a job already moving, and the bus quick-stopped until a reset."""
    h, ib = worker
    moves = [{"type": "line", "to": [float(10 + i % 2), float(i % 7), 0.0]} for i in range(8000)]
    h.send(P.StartJob("plan-estop", {"name": "long", "printer": "cartesian", "feed": FEED, "moves": moves}))
    h.send(P.EmergencyStop())
    end = ib.ended("plan-estop")
    assert end.outcome is P.JobOutcome.STOPPED and end.reason.startswith("emergency stop")
    assert not ib.of(P.Progress, "plan-estop")
    h.send(P.ResetBus())
    h.send(P.StartJob("plan-estop2", square(side=10.0)))
    assert ib.ended("plan-estop2").outcome is P.JobOutcome.COMPLETED


def test_a_hung_worker_misses_its_heartbeat_and_is_replaced():
    ib = Inbox()
    h = WorkerHandle(demo_printer("two-link"), ib.on_message, ib.on_exit, ping_interval_t=0.1, heartbeat_timeout_t=1.0)
    h.start()
    try:
        first = h.pid
        os.kill(first, signal.SIGSTOP)  # alive, pipe open, but answering nothing
        ib.wait(lambda ib: ib.exits, timeout=10.0)
        assert ib.exits == [-signal.SIGKILL]
        ib.wait(lambda ib: len(ib.of(P.Ready)) == 2 and h.alive, timeout=30.0)
        assert h.pid != first
    finally:
        h.stop()


def test_the_worker_runs_the_doors_plan_where_it_fits_and_plans_again_where_not(worker, tmp_path):
    """The door's plan file (printserver.worker.plans) is run when it begins where the machine
    stands, for this printer's configuration; else (made from elsewhere, for another
    configuration, gone) the worker plans the document from where it stands. The door's plans
    here leave the limiter out: a report with it on is a plan the worker made."""
    from printserver.drivers.registry import make_driver
    from printserver.jobdoc import parse_job
    from printserver.motion.feed_plan import plan_job
    from printserver.worker import plans

    h, ib = worker
    cfg = demo_printer("cartesian")
    last = ib.of(P.Standing) or ib.of(P.Ready)
    here = list(last[-1].joints)
    doc = square(side=10.0)
    slower = cfg.model_copy(update={"cartesian": cfg.cartesian.model_copy(update={"feed_max": 150.0})})
    fixed = doc | {"start": {"joints": [x + 5e-4 for x in here]}}  # within the contract's 1e-3 mm
    cases = {
        "fits": (cfg, doc, here, True),
        "moved": (cfg, doc, [here[0] + 1.0, *here[1:]], False),
        "other-config": (slower, doc, here, False),
        "own-start": (cfg, fixed, here, True),
        "gone": (cfg, doc, here, False),
    }
    for name, (printer, document, start, used) in cases.items():
        path = tmp_path / f"{name}.plan"
        plans.write_plan(path, plan_job(printer, parse_job(document), make_driver(printer), here=start, limiter=False))
        if name == "gone":
            path.unlink()
        h.send(P.StartJob(name, document, str(path)))
        end = ib.ended(name)
        assert end.outcome is P.JobOutcome.COMPLETED, (name, end)
        assert end.report["limiter"]["enabled"] is not used, name
        assert end.report["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}, name
