"""The per-step pipeline: holds, cancel, faults, overrides, dwells, refusals, the report."""

import math

import numpy as np
import pytest

from printserver.config import demo_printer
from printserver.jobdoc import JobError, parse_job
from printserver.motion.job_run import JobRun, RunOutcome
from printserver.worker.protocol import RunState

CART = demo_printer("cartesian")


def square(feed=200.0, side=60.0, **extra):
    pts = [[side, 0.0, 0.0], [side, side, 0.0], [0.0, side, 0.0], [0.0, 0.0, 0.0]]
    return parse_job({"name": "sq", "feed": feed, "moves": [{"type": "line", "to": p} for p in pts], **extra})


def finish(r, limit_t=30.0, each=None):
    while r.outcome is RunOutcome.RUNNING:
        smp = r.step()
        if each is not None:
            each(r, smp)
        assert r.t < limit_t
    return r


def test_completes_a_square_with_the_contract_report():
    r = finish(JobRun(CART, square()))
    rep = r.report()
    assert r.outcome is RunOutcome.COMPLETED and rep["completed"] and rep["stop_reason"] is None
    assert rep["distance_mm"] == pytest.approx(240.0)
    assert rep["duration_s"] == pytest.approx(r.steps * CART.step_t)
    assert set(rep["violations"]) == {"position", "velocity", "acceleration"}
    names = [j["name"] for j in rep["joints"]]
    assert names == ["x", "y", "z"]
    x = rep["joints"][0]
    assert x["min"] == pytest.approx(0.0, abs=1e-9) and x["max"] == pytest.approx(60.0)
    assert 0.0 < x["peak_velocity"] <= 200.0 * 1.001
    assert x["lower"] == -150.0 and x["velocity"] == 500.0
    assert r.progress == 1.0


def test_peaks_are_finite_differences_of_the_commanded_positions():
    qs = []
    r = finish(JobRun(CART, square()), each=lambda r, s: qs.append(s.joints.copy()))
    q = np.vstack([np.zeros(3), np.zeros(3), np.array(qs)])  # at rest before the first step
    v = np.diff(q, axis=0) / CART.step_t
    a = np.diff(v, axis=0) / CART.step_t
    rep = r.report()
    assert [j["peak_velocity"] for j in rep["joints"]] == pytest.approx(np.abs(v).max(axis=0).tolist(), rel=1e-6)
    assert [j["peak_acceleration"] for j in rep["joints"]] == pytest.approx(np.abs(a).max(axis=0).tolist(), rel=1e-6)


def test_feed_hold_stops_smoothly_and_resumes_where_it_stopped():
    ref = finish(JobRun(CART, square()))
    r = JobRun(CART, square())
    for _ in range(300):
        r.step()
    r.pause()
    states = []
    for _ in range(400):
        smp = r.step()
        states.append(smp.state)
    assert smp.speed == 0.0 and smp.state is RunState.PAUSED and r.outcome is RunOutcome.RUNNING
    assert RunState.STOPPING in states
    held_at = smp.s
    for _ in range(200):
        assert r.step().s == held_at                    # nothing moves while paused
    r.resume()
    finish(r)
    rep = r.report()
    assert rep["completed"] and rep["distance_mm"] == pytest.approx(240.0)
    assert rep["violations"] == ref.report()["violations"]
    assert r.t > ref.t


def test_cancel_and_halt_end_with_a_controlled_stop():
    for act, outcome, reason in (("cancel", RunOutcome.CANCELED, "canceled"),
                                 ("halt", RunOutcome.STOPPED, "drive fault y")):
        r = JobRun(CART, square())
        for _ in range(200):
            r.step()
        v_before = r.last.speed
        assert v_before > 50.0
        r.cancel() if act == "cancel" else r.halt("drive fault y")
        speeds = []
        finish(r, each=lambda r, s: speeds.append(s.speed))
        assert r.outcome is outcome and r.stop_reason == reason
        assert speeds[-1] == 0.0 and len(speeds) > 10      # a ramp, not a step
        assert np.abs(np.diff(speeds)).max() <= CART.cartesian.accel * CART.step_t * 1.001
        assert r.progress < 1.0


def test_operator_override_scales_the_feed_through_the_s_curve():
    slow = JobRun(CART, square())
    slow.set_override(0.5)
    finish(slow)
    full = finish(JobRun(CART, square()))
    assert slow.t > 1.5 * full.t
    assert max(j["peak_velocity"] for j in slow.report()["joints"]) <= 100.0 * 1.001
    r = JobRun(CART, square())
    for _ in range(250):
        r.step()
    r.set_override(0.0)
    for _ in range(500):
        smp = r.step()
    assert smp.speed == 0.0 and r.outcome is RunOutcome.RUNNING  # held by the override, not ended
    r.set_override(1.0)
    assert finish(r).report()["completed"]
    for bad in (-0.1, 2.5, math.nan, "1"):
        with pytest.raises(ValueError, match="override"):
            r.set_override(bad)


def test_dwell_waits_its_seconds():
    base = finish(JobRun(CART, square()))
    doc = {"name": "d", "feed": 200.0, "moves": [
        {"type": "line", "to": [60.0, 0.0, 0.0]}, {"type": "dwell", "seconds": 0.5},
        {"type": "line", "to": [60.0, 60.0, 0.0]}, {"type": "line", "to": [0.0, 60.0, 0.0]},
        {"type": "line", "to": [0.0, 0.0, 0.0]}]}
    r = finish(JobRun(CART, parse_job(doc)))
    assert r.report()["completed"]
    assert r.t == pytest.approx(base.t + 0.5, abs=0.01)


def test_unreachable_target_is_refused_naming_the_move():
    p = demo_printer("two-link")
    doc = {"name": "far", "feed": 100.0, "moves": [{"type": "line", "to": [300.0, 200.0, 0.0]},
                                                   {"type": "line", "to": [700.0, 0.0, 0.0]}]}
    with pytest.raises(JobError) as e:
        JobRun(p, parse_job(doc))
    assert e.value.where == "moves[1].to" and "reach" in e.value.reason


def test_unreachable_pose_between_targets_stops_before_it():
    p = demo_printer("two-link")
    # Both ends of the arc are 559 mm from the base, but it bulges out to 612 mm: the arm
    # reaches 600.
    doc = {"name": "out", "feed": 200.0, "moves": [
        {"type": "line", "to": [550.0, -100.0, 0.0]},
        {"type": "arc", "to": [550.0, 100.0, 0.0], "center": [500.0, 0.0, 0.0]}]}
    r = finish(JobRun(p, parse_job(doc)))
    assert r.outcome is RunOutcome.STOPPED
    assert r.stop_reason.startswith("unreachable pose in moves[1]")
    assert r.last.speed == 0.0


def test_start_joints_are_checked_and_used():
    p = demo_printer("two-link")
    job = parse_job({"name": "s", "feed": 100.0, "moves": [{"type": "line", "to": [300.0, 200.0, 0.0]}]})
    r = JobRun(p, job, start_joints=[10.0, 80.0])
    assert r.start_joints == (10.0, 80.0)
    with pytest.raises(JobError, match="start joints"):
        JobRun(p, job, start_joints=[1.0, 2.0, 3.0])


def test_without_the_limiter_nothing_holds_the_joints():
    p = demo_printer("two-link")
    job = parse_job({"name": "l", "feed": 800.0, "start": {"joints": [0.0, 90.0]},
                     "moves": [{"type": "line", "to": [-400.0, 300.0, 0.0]}]})
    r = finish(JobRun(p, job, limiter=False))
    rep = r.report()
    assert rep["completed"] and rep["violations"]["position"] > 0
    assert rep["limiter"] == {"pulses": 0, "enabled": False, "mode": None, "soft_buffer": 0.0}
