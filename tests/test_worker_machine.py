"""The composed machine (job run + drive bus), in this process: pure, so stepped as fast as it goes."""

from __future__ import annotations

import numpy as np
import pytest

from printserver.config import demo_printer
from printserver.drivers.bus.drive_bus import BusState
from printserver.drivers.bus.faults import FaultInjector
from printserver.jobdoc import JobError, parse_job
from printserver.motion.job_run import RunOutcome
from printserver.worker.machine import ESTOP_REASON, Machine, MachineError


def lines(points, feed=150.0, **extra):
    return parse_job(
        {
            "name": "t",
            "printer": "cartesian",
            "feed": feed,
            "moves": [{"type": "line", "to": list(p)} for p in points],
            **extra,
        }
    )


def run_to_end(m: Machine, max_steps: int = 200_000):
    steps = []
    for _ in range(max_steps):
        st = m.step()
        steps.append(st)
        if st.ended is not None:
            return st.ended, steps
    raise AssertionError("job did not end")


def test_random_jobs_track_on_the_bus_and_report_the_drives_view():
    rng = np.random.default_rng(11)
    p = demo_printer("cartesian")
    m = Machine(p)
    for trial in range(6):
        pts = [tuple(np.round(rng.uniform([0, 0, 0], [120, 120, 40]), 3)) for _ in range(3)]
        m.start(lines(pts, feed=float(rng.uniform(50, 300))))
        end, steps = run_to_end(m)
        assert end.outcome is RunOutcome.COMPLETED, (trial, end.reason)
        peak = [0.0, 0.0, 0.0]
        for st in steps:
            assert st.feedback.fault is None and st.feedback.state is BusState.OPERATIONAL
            for i, e in enumerate(st.feedback.following_error):
                peak[i] = max(peak[i], abs(e))
                # the drives follow: the actual position trails the command by at most the
                # following error plus one step of travel (the drive's demand lags one cycle)
                step_d = p.joints[i].velocity * p.step_t
                assert abs(st.feedback.q_actual[i] - st.sample.joints[i]) <= abs(e) + step_d + 1e-4
        for i, j in enumerate(end.report["joints"]):
            assert j["peak_following_error"] == pytest.approx(peak[i], abs=1e-6)
            assert j["actual"] == pytest.approx(steps[-1].feedback.q_actual[i], abs=1e-6)
        # the next job starts where this one ended
        assert m.joints == pytest.approx(tuple(steps[-1].sample.joints.tolist()))


def test_a_bus_fault_halts_the_run_with_the_faults_reason():
    p = demo_printer("cartesian")
    m = Machine(p, injector=FaultInjector(["drive-fault:y@0.2"], seed=3))
    m.start(lines([(100, 0, 0), (100, 100, 0)]))
    end, steps = run_to_end(m)
    assert end.outcome is RunOutcome.STOPPED
    assert "on y" in end.reason and "drive fault" in end.reason
    assert end.report["stop_reason"] == end.reason
    assert end.report["distance_mm"] < 200.0
    assert end.report["bus"]["state"] == "fault"
    kinds = [e.kind for st in steps for e in st.events]
    assert kinds.count("fault") == 1 and "bus" in kinds
    assert [e for st in steps for e in st.events if e.kind == "fault"][0].data["joint"] == "y"
    with pytest.raises(MachineError, match="reset"):
        m.start(lines([(0, 0, 0)]))


def test_same_faults_same_seed_same_run():
    p = demo_printer("cartesian")
    reports = []
    for _ in range(2):
        m = Machine(p, injector=FaultInjector(["following-error@0.15"], seed=5))
        m.start(lines([(80, 0, 0), (80, 80, 0)]))
        reports.append(run_to_end(m)[0].report)
    assert reports[0] == reports[1]
    assert reports[0]["completed"] is False


def test_estop_quick_stops_and_reset_holds_where_the_drives_stand():
    p = demo_printer("cartesian")
    m = Machine(p)
    m.start(lines([(200, 0, 0)], feed=300.0))
    for _ in range(300):
        m.step()
    m.estop()
    end, steps = run_to_end(m)
    assert end.outcome is RunOutcome.STOPPED and end.reason == ESTOP_REASON
    assert steps[-1].feedback.at_rest
    assert m.bus.state is BusState.QUICK_STOP
    with pytest.raises(MachineError, match="reset the bus"):
        m.start(lines([(0, 0, 0)]))
    rest = steps[-1].feedback.q_actual
    m.reset_bus()
    assert m.bus.state is BusState.OPERATIONAL
    assert m.joints == pytest.approx(rest)
    st = m.step()  # idle: holds there, no jump, no fault
    assert st.feedback.fault is None and st.feedback.q_actual == pytest.approx(rest, abs=1e-3)
    m.start(lines([(0, 0, 0)]))
    assert run_to_end(m)[0].outcome is RunOutcome.COMPLETED


def test_a_job_that_starts_elsewhere_is_refused_not_jumped_to():
    p = demo_printer("cartesian")
    m = Machine(p)
    job = lines([(10, 0, 0)], start={"joints": [5.0, 0.0, 0.0]})
    with pytest.raises(JobError, match=r"start.joints: \[5.0, 0.0, 0.0\] is not where the machine stands"):
        m.start(job)
    assert not m.busy
    # a dry-run machine placed at the job's start runs it
    m2 = Machine(p, joints=[5.0, 0.0, 0.0])
    m2.start(job)
    assert run_to_end(m2)[0].outcome is RunOutcome.COMPLETED


def test_bad_start_joints_and_override_are_refused_clearly():
    p = demo_printer("cartesian")
    with pytest.raises(MachineError, match="3 finite values"):
        Machine(p, joints=[0.0, float("nan"), 0.0])
    m = Machine(p)
    for bad in (-0.1, 2.5, float("nan")):
        with pytest.raises(ValueError, match="0 to 2"):
            m.set_override(bad)


@pytest.mark.parametrize("case", ["after a job", "estop after a job", "drive fault at rest"])
def test_holding_k_steps_at_once_is_k_steps(case):
    def machine():
        injector = FaultInjector(["drive-fault:x@1.5"], seed=2) if case == "drive fault at rest" else None
        m = Machine(demo_printer("cartesian"), injector=injector)
        m.start(lines([(20, 10, 5)], feed=300.0))
        if case == "estop after a job":
            for _ in range(200):
                m.step()
            m.estop()
        run_to_end(m)
        return m

    single, held = machine(), machine()
    k = 8000
    steps = [single.step() for _ in range(k)]
    sizes = [1, 7, 50, 50, 300] + [50] * 150
    blocks = [held.hold(n) for n in sizes + [k - sum(sizes)]]
    assert held.last_feedback == single.last_feedback == steps[-1].feedback == blocks[-1].feedback
    # the same events, each with the cycle it happened in
    assert [(e.kind, e.message, e.data) for b in blocks for e in b.events] == [
        (e.kind, e.message, e.data) for s in steps for e in s.events
    ]
    assert held.bus._master.state_key()[1:] == single.bus._master.state_key()[1:]  # process image on
    assert held.bus._master.cycle == single.bus._master.cycle
    if case == "drive fault at rest":
        assert [e.kind for b in blocks for e in b.events] == ["bus", "fault"]
    with pytest.raises(ValueError, match="at least 1"):
        held.hold(0)
    if case == "after a job":
        held.start(lines([(0, 0, 0)]))
        with pytest.raises(MachineError, match="job is running"):
            held.hold(10)
