"""The per-step pipeline: holds, cancel, faults, overrides, dwells, refusals, the report."""

import math

import numpy as np
import pytest
from experiments import planned_run

from printserver.config import demo_printer
from printserver.jobdoc import JobError, parse_job
from printserver.motion.run_state import RunOutcome, RunState, StopKind, StopReason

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
    r = finish(planned_run(CART, square()))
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
    r = finish(planned_run(CART, square()), each=lambda r, s: qs.append(s.joints.copy()))
    q = np.vstack([np.zeros(3), np.zeros(3), np.array(qs)])  # at rest before the first step
    v = np.diff(q, axis=0) / CART.step_t
    a = np.diff(v, axis=0) / CART.step_t
    rep = r.report()
    assert [j["peak_velocity"] for j in rep["joints"]] == pytest.approx(np.abs(v).max(axis=0).tolist(), rel=1e-6)
    assert [j["peak_acceleration"] for j in rep["joints"]] == pytest.approx(np.abs(a).max(axis=0).tolist(), rel=1e-6)


def test_feed_hold_stops_smoothly_and_resumes_where_it_stopped():
    ref = finish(planned_run(CART, square()))
    r = planned_run(CART, square())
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
        assert r.step().s == held_at  # nothing moves while paused
    r.resume()
    finish(r)
    rep = r.report()
    assert rep["completed"] and rep["distance_mm"] == pytest.approx(240.0)
    assert rep["violations"] == ref.report()["violations"]
    assert r.t > ref.t


def test_cancel_and_halt_end_with_a_controlled_stop():
    for act, outcome, reason in (
        ("cancel", RunOutcome.CANCELED, "canceled"),
        ("halt", RunOutcome.STOPPED, "drive fault y"),
    ):
        r = planned_run(CART, square())
        for _ in range(200):
            r.step()
        v_before = r.last.speed
        assert v_before > 50.0
        r.cancel() if act == "cancel" else r.halt(StopReason(StopKind.HALTED, "drive fault y", "y"))
        speeds = []
        finish(r, each=lambda r, s: speeds.append(s.speed))
        assert r.outcome is outcome and r.stop_reason == reason
        assert speeds[-1] == 0.0 and len(speeds) > 10  # a ramp, not a step
        assert np.abs(np.diff(speeds)).max() <= CART.cartesian.accel * CART.step_t * 1.001
        assert r.progress < 1.0


def test_operator_override_scales_the_feed_through_the_s_curve():
    slow = planned_run(CART, square())
    slow.set_override(0.5)
    finish(slow)
    full = finish(planned_run(CART, square()))
    assert slow.t > 1.5 * full.t
    assert max(j["peak_velocity"] for j in slow.report()["joints"]) <= 100.0 * 1.001
    r = planned_run(CART, square())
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
    base = finish(planned_run(CART, square()))
    doc = {
        "name": "d",
        "feed": 200.0,
        "moves": [
            {"type": "line", "to": [60.0, 0.0, 0.0]},
            {"type": "dwell", "seconds": 0.5},
            {"type": "line", "to": [60.0, 60.0, 0.0]},
            {"type": "line", "to": [0.0, 60.0, 0.0]},
            {"type": "line", "to": [0.0, 0.0, 0.0]},
        ],
    }
    r = finish(planned_run(CART, parse_job(doc)))
    assert r.report()["completed"]
    assert r.t == pytest.approx(base.t + 0.5, abs=0.01)


def test_a_pause_move_holds_at_its_point_with_its_message_until_resumed():
    """A program stop: at rest on its point the run holds (state paused, `pause_reason` the
    message); a dwell before it at the same point is still waited, and two stops hold twice."""
    doc = {
        "name": "p",
        "feed": 200.0,
        "moves": [
            {"type": "line", "to": [60.0, 0.0, 0.0]},
            {"type": "dwell", "seconds": 0.5},
            {"type": "pause", "message": "turn the part"},
            {"type": "pause"},
            {"type": "line", "to": [60.0, 60.0, 0.0]},
        ],
    }
    r = planned_run(CART, parse_job(doc))
    holds = []
    while r.outcome is RunOutcome.RUNNING:
        smp = r.step()
        if smp.state is RunState.PAUSED:
            holds.append((r.t, smp.s, r.pause_reason))
            for _ in range(100):  # held: nothing moves however long it waits
                assert r.step().s == smp.s
            r.resume()
            assert r.pause_reason is None
        assert r.t < 30.0
    assert r.report()["completed"]
    assert [(s, why) for _, s, why in holds] == [
        (pytest.approx(60.0), "turn the part"),
        (pytest.approx(60.0), "program stop (moves[3])"),
    ]
    reach = finish(planned_run(CART, parse_job({**doc, "moves": doc["moves"][:1]})))
    assert holds[0][0] >= reach.t + 0.5 - 0.01  # the dwell was waited before the first hold


def test_unreachable_target_is_refused_naming_the_move():
    p = demo_printer("two-link")
    doc = {
        "name": "far",
        "feed": 100.0,
        "moves": [{"type": "line", "to": [300.0, 200.0, 0.0]}, {"type": "line", "to": [700.0, 0.0, 0.0]}],
    }
    with pytest.raises(JobError) as e:
        planned_run(p, parse_job(doc))
    assert e.value.where == "moves[1].to" and "reach" in e.value.reason


def test_unreachable_pose_between_targets_stops_before_it():
    p = demo_printer("two-link")
    # Both ends of the arc are 559 mm from the base, but it bulges out to 612 mm: the arm
    # reaches 600.
    doc = {
        "name": "out",
        "feed": 200.0,
        "moves": [
            {"type": "line", "to": [550.0, -100.0, 0.0]},
            {"type": "arc", "to": [550.0, 100.0, 0.0], "center": [500.0, 0.0, 0.0]},
        ],
    }
    r = finish(planned_run(p, parse_job(doc)))
    assert r.outcome is RunOutcome.STOPPED
    assert r.stop_reason.startswith("unreachable pose in moves[1]")
    assert r.last.speed == 0.0


def test_start_joints_are_checked_and_used():
    p = demo_printer("two-link")
    job = parse_job({"name": "s", "feed": 100.0, "moves": [{"type": "line", "to": [300.0, 200.0, 0.0]}]})
    r = planned_run(p, job, here=[10.0, 80.0])
    assert r.start_joints == (10.0, 80.0)
    with pytest.raises(JobError, match="start joints"):
        planned_run(p, job, here=[1.0, 2.0, 3.0])


def test_without_the_limiter_nothing_holds_the_joints():
    p = demo_printer("two-link")
    job = parse_job(
        {
            "name": "l",
            "feed": 800.0,
            "start": {"joints": [0.0, 90.0]},
            "moves": [{"type": "line", "to": [-400.0, 300.0, 0.0]}],
        }
    )
    r = finish(planned_run(p, job, limiter=False))
    rep = r.report()
    assert rep["completed"] and rep["violations"]["position"] > 0
    assert rep["limiter"] == {"pulses": 0, "enabled": False, "mode": None, "soft_buffer": 0.0}


def _line_job(*feeds, length=200.0):
    """Collinear lines along x from -150, one per feed, `length` mm each (no corner between them)."""
    moves = [{"type": "line", "to": [-150.0 + length * (k + 1), 0.0, 0.0], "feed": f} for k, f in enumerate(feeds)]
    return parse_job({"name": "lines", "feed": 100.0, "moves": moves, "start": {"joints": [-150.0, 0.0, 0.0]}})


def _run_samples(r, at_step=None):
    out = []
    while r.outcome is RunOutcome.RUNNING:
        if at_step is not None and r.steps in at_step:
            r.set_override(at_step[r.steps])
        out.append(r.step())
        assert r.t < 30.0
    return out


@pytest.mark.parametrize("override, cruise", [(1.5, 150.0), (0.5, 50.0), (2.0, 200.0)])
def test_override_scales_the_programmed_feed_above_and_below_it(override, cruise):
    r = planned_run(CART, _line_job(100.0, length=150.0))
    r.set_override(override)
    v = np.array([smp.speed for smp in _run_samples(r)])
    assert r.outcome is RunOutcome.COMPLETED
    assert v.max() == pytest.approx(cruise, rel=1e-6)
    assert np.mean(np.isclose(v, cruise)) > 0.3  # it cruises there, not just touches it


def test_override_never_lifts_feed_max():
    fast = parse_job(
        {
            "name": "f",
            "feed": 450.0,
            "start": {"joints": [-150.0, 0.0, 0.0]},
            "moves": [{"type": "line", "to": [450.0, 0.0, 0.0]}],
        }
    )
    r = planned_run(CART, fast)
    r.set_override(2.0)
    v = max(smp.speed for smp in _run_samples(r))
    # (The x joint's own 500 mm/s, planned at 99 %, binds just under feed_max.)
    assert 0.98 * CART.cartesian.feed_max <= v <= CART.cartesian.feed_max


def test_a_slower_move_ahead_is_entered_at_its_scaled_feed():
    r = planned_run(CART, _line_job(100.0, 40.0))
    r.set_override(1.5)
    samples = _run_samples(r)
    assert r.outcome is RunOutcome.COMPLETED
    boundary = r.path.move_bounds()[1][1]
    assert boundary == pytest.approx(200.0)
    first = [smp.speed for smp in samples if smp.s <= boundary]
    second = [smp.speed for smp in samples if smp.s > boundary]
    assert max(first) == pytest.approx(150.0, rel=1e-6)
    assert max(second) <= 60.0 * (1 + 1e-6)  # braked before the boundary, not after
    assert np.isclose(second, 60.0).sum() > 1000  # and cruises at 1.5 x 40 there


def test_changing_the_override_mid_move_is_smooth():
    cart = CART.cartesian
    dt = CART.step_t
    r = planned_run(CART, _line_job(100.0, 100.0, length=300.0))
    samples = _run_samples(r, at_step={800: 1.5, 2000: 0.3, 3200: 1.8, 3400: 0.6})
    assert r.outcome is RunOutcome.COMPLETED and r.report()["violations"] == {
        "position": 0,
        "velocity": 0,
        "acceleration": 0,
    }
    a = np.array([0.0] + [smp.accel for smp in samples])
    v = np.array([smp.speed for smp in samples])
    assert np.abs(a).max() <= cart.accel * (1 + 1e-9)
    assert np.abs(np.diff(a)).max() <= cart.jerk * dt * (1 + 1e-6)
    # Each new override is reached: 150 after the first change, 30 after the second.
    assert v[1900] == pytest.approx(150.0) and v[3100] == pytest.approx(30.0)
    assert v[3200:3400].max() > 40.0  # speeding up towards 180 ...
    assert v[-300:].max() <= 60.0 * (1 + 1e-6)  # ... and down again to 60 for the rest


def test_leaving_the_vertical_tool_axis_turns_c_at_rest_first():
    """xyzac from home (A = C = 0, the tool axis along C's axis: C is free there) on a line that
    tilts the axis to A = 30 deg at azimuth 60 deg: C must be at 60 deg before the path leaves the
    pole. It turns there at rest with the tool point still, then the line runs, all within limits."""
    from printserver.drivers.registry import make_driver

    pr = demo_printer("xyzac")
    a, c = math.radians(30.0), math.radians(60.0)
    axis = [math.sin(a) * math.sin(c), math.sin(a) * math.cos(c), math.cos(a)]
    job = parse_job(
        {
            "name": "tilt",
            "feed": 100.0,
            "start": {"joints": [30.0, -20.0, 5.0, 0.0, 0.0]},
            "moves": [{"type": "line", "to": [50.0, 10.0, 5.0], "axis": axis}],
        }
    )
    drv = make_driver(pr)
    start = drv.forward([30.0, -20.0, 5.0, 0.0, 0.0]).xyz
    r = planned_run(pr, job)
    turning = []

    def each(run, smp):
        if smp.s == 0.0:
            turning.append(smp)
            assert smp.speed == 0.0
            # the tool point, from the commanded joints, never moves while C turns
            assert np.linalg.norm(drv.forward(smp.joints).xyz - start) < 1e-6
            assert np.linalg.norm(smp.position - start) < 1e-9

    finish(r, limit_t=60.0, each=each)
    rep = r.report()
    assert rep["completed"] is True and rep["stop_reason"] is None
    assert rep["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}
    assert r.last.joints[4] == pytest.approx(60.0, abs=1e-6)
    assert r.last.joints[3] == pytest.approx(30.0, abs=1e-6)
    # 60 deg at C's 10 deg/s takes more than 6 s, all of it before the path moves, and X, Y follow
    cs = [smp.joints[4] for smp in turning]
    assert len(turning) * r.step_t > 6.0
    assert cs[-1] == pytest.approx(60.0, abs=1e-9)
    assert all(b >= a_ - 1e-12 for a_, b in zip(cs, cs[1:]))
    assert np.ptp([smp.joints[0] for smp in turning]) > 1.0
    assert rep["joints"][4]["peak_velocity"] <= pr.joints[4].velocity * 1.02


def assert_c_still(smp):
    assert smp.joints[4] == 0.0


def test_a_jump_where_the_pose_depends_on_the_joint_is_not_a_pole():
    """A line whose tool axis passes through the vertical (A from +20 deg through 0 to the other
    side) is continuous on the A branch the driver keeps: C never turns, nothing stops there."""
    pr = demo_printer("xyzac")
    job = parse_job(
        {
            "name": "tilted",
            "feed": 100.0,
            "start": {"joints": [0.0, 0.0, 0.0, 20.0, 0.0]},
            "moves": [{"type": "line", "to": [20.0, 0.0, 0.0], "axis": [0.0, -0.3, 1.0]}],
        }
    )
    r = planned_run(pr, job)
    finish(r, limit_t=30.0, each=lambda run, smp: assert_c_still(smp))
    assert r.report()["completed"] is True and r.report()["violations"] == {
        "position": 0,
        "velocity": 0,
        "acceleration": 0,
    }


def _near_pole_line(offset):
    """xyzac: a line whose tool axis tilts from +5.7 deg to -5.7 deg about Y, passing `offset`
    rad beside the vertical: C, the azimuth, sweeps half a turn within about 2 offset / 0.01 mm."""
    from printserver.drivers.registry import make_driver
    from printserver.motion.pose import Pose

    pr = demo_printer("xyzac")
    a0 = np.array([0.1, -offset, 1.0])
    q0 = make_driver(pr).inverse(Pose(np.zeros(3), axis=a0 / np.linalg.norm(a0)), np.array([0, 0, 0, 5.0, 90.0]))
    return pr, parse_job(
        {
            "name": "near-pole",
            "feed": 100.0,
            "start": {"joints": q0.tolist()},
            "moves": [{"type": "line", "to": [20.0, 0.0, 0.0], "axis": [-0.1, -offset, 1.0]}],
        }
    )


@pytest.mark.parametrize("offset", [0.02, 0.003])
def test_passing_close_to_the_pole_sweeps_c_slowly_within_its_limits(offset):
    """Steep but continuous: the scan refines its probes there, the limiter slows the path until C
    (180 - 2 atan(offset / 0.1) deg at 10 deg/s: 15.7 s at least) keeps its limits, and the line
    completes."""
    pr, job = _near_pole_line(offset)
    r = finish(planned_run(pr, job), limit_t=120.0)
    rep = r.report()
    assert rep["completed"] is True and rep["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}
    c = rep["joints"][4]
    sweep = 180.0 - 2.0 * math.degrees(math.atan(offset / 0.1))
    assert c["max"] - c["min"] == pytest.approx(sweep, abs=0.01) and rep["duration_s"] > sweep / 10.0
    assert c["peak_velocity"] <= c["velocity"] * 1.02 and c["peak_acceleration"] <= c["acceleration"] * 1.05
    S = r.plan.scan_s
    fine = np.diff(S)[(S[:-1] > 9.0) & (S[:-1] < 11.0)]
    assert len(fine) and fine.min() < 0.3  # refined below the scan's 0.5 mm


def test_a_jump_of_c_through_the_pole_is_a_singular_pose():
    """1e-7 rad beside the vertical the sweep is a jump (over a step of C within 1e-6 mm): no speed
    is slow enough, so the job stops 10 mm before it with the reason, without a violation."""
    pr, job = _near_pole_line(1e-7)
    r = finish(planned_run(pr, job), limit_t=30.0)
    rep = r.report()
    assert rep["completed"] is False
    assert rep["stop_reason"].startswith("singular pose in moves[0] at s = 10.0 mm: c jumps")
    assert rep["distance_mm"] == pytest.approx(0.0, abs=1e-9)  # 10 mm before s = 10: nothing usable
    assert rep["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}


def test_a_driver_that_answers_lists_runs_as_one_that_answers_float_arrays():
    """A third-party driver (entry point group partprinter.drivers) may hand back its joints as a
    list: the run takes them as floats, and moves exactly as with the built-in driver."""
    from printserver.drivers.cartesian import CartesianDriver
    from printserver.motion.feed_plan import plan_job
    from printserver.motion.job_run import JobRun

    class ListDriver(CartesianDriver):
        def inverse(self, pose, seed):
            return super().inverse(pose, seed).tolist()

    job = square()
    ref = finish(planned_run(CART, job))
    d = ListDriver(CART)
    r = finish(JobRun(plan_job(CART, job, d), d))
    assert r.outcome is RunOutcome.COMPLETED
    assert r.report() == ref.report()
