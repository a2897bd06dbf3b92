"""The paper's experiments (sections 4.4, 4.8, 6) and a seeded random corpus, through the pipeline."""

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from experiments import XYZAC_MOVES, circle, line_past_limit, planned_run, random_job, with_limiter, xyzac

from printserver.cli import main as cli_main
from printserver.config import demo_printer, demo_printers
from printserver.jobdoc import JobError, parse_job
from printserver.motion.run_state import RunOutcome, StopReason
from printserver.motion.soft_limits import abort_speed


def run(printer, job, limiter=None, max_t=60.0):
    r = planned_run(printer, job, limiter=limiter)
    samples = []
    while r.outcome is RunOutcome.RUNNING:
        samples.append(r.step())
        assert r.t < max_t, "the run did not end"
    return r, samples


def test_1_line_past_the_joint_limit(tmp_path):
    exp = line_past_limit()
    free, _ = run(exp.printer, exp.job, limiter=False)
    rep = free.report()
    assert rep["completed"] and rep["joints"][0]["max"] > 100.0 and rep["violations"]["position"] > 0

    lim, samples = run(exp.printer, exp.job)
    rep = lim.report()
    assert lim.outcome is RunOutcome.STOPPED and rep["stop_reason"] == "position limit j1"
    assert rep["joints"][0]["max"] <= 90.0
    assert rep["joints"][0]["max"] > 89.0  # it got there, it did not give up early
    assert rep["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}
    # A smooth S-curve stop: at rest, the acceleration continuous and the jerk within its limit.
    cart = exp.printer.cartesian
    v = np.array([s.speed for s in samples])
    a = np.array([s.accel for s in samples])
    assert v[-1] == 0.0 and a[-1] == 0.0 and v.min() >= 0.0
    assert np.abs(np.diff(a)).max() <= cart.jerk * exp.printer.step_t * (1 + 1e-6)
    assert np.abs(a).max() <= cart.accel * (1 + 1e-6)
    # And as a dry run it exits 3, naming the joint.
    doc = tmp_path / "line.json"
    doc.write_text(json.dumps({**exp.job.model_dump(exclude_none=True), "printer": "two-link"}))
    assert cli_main(["simulate", str(doc)]) == 3


def test_2_circle_at_800_mm_s():
    exp = circle()
    free, _ = run(exp.printer, exp.job, limiter=False)
    v = free.report()["violations"]
    assert v["velocity"] > 0 and v["acceleration"] > 0  # both limits matter on this circle

    lim, _ = run(exp.printer, exp.job)
    rep = lim.report()
    assert rep["completed"]
    assert rep["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}
    j1 = rep["joints"][0]
    # Fig. 11: the joint speed rides just under its limit rather than far below it.
    assert 0.9 * j1["velocity"] <= j1["peak_velocity"] <= j1["velocity"]
    assert j1["peak_acceleration"] <= j1["acceleration"]
    # The joints' limits are in the feed plan, so the guard has nothing to catch at 100 %;
    # the paper's rule, which knows no plan, pulses on the same circle (its Fig. 11).
    assert rep["limiter"]["pulses"] == 0
    paper, _ = run(with_limiter(exp.printer, mode="paper"), exp.job)
    assert paper.report()["limiter"]["pulses"] >= 1
    # The price of staying inside: a few per cent over the unlimited (violating) run.
    assert rep["duration_s"] < 1.25 * free.t


@pytest.mark.parametrize("buffer_d", [6.6, 0.0])
def test_3_xyzac_linear_moves_at_300(buffer_d):
    exp = xyzac(buffer_d)
    free, _ = run(exp.printer, exp.job, limiter=False)
    assert free.report()["violations"]["velocity"] > 0  # the A and C moves are too fast unlimited

    lim, samples = run(exp.printer, exp.job)
    rep = lim.report()
    assert rep["completed"]
    assert rep["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}
    for j in rep["joints"]:
        assert j["peak_velocity"] <= j["velocity"] * 1.0
    # Away from the limits the feed is held near 300 mm/s on the three straight XY moves, above
    # both the paper's 280 mm/s and what a buffer-only machine could be sold with (eq. 19).
    first_three = lim.path.move_bounds()[2][2]
    cruise = max(s.speed for s in samples if s.s < first_three)
    assert cruise >= 280.0 > abort_speed(exp.printer.cartesian.accel, 6.6)


def test_3_soft_buffer_stops_a_move_the_hard_limit_allows():
    doc = {"name": "x-145", "feed": 300.0, "moves": [XYZAC_MOVES[0], {"type": "line", "to": [145.0, 0.0, -40.0]}]}
    job = parse_job(doc)
    buffered, _ = run(with_limiter(demo_printer("xyzac"), soft_buffer=6.6), job)
    rep = buffered.report()
    assert rep["stop_reason"] == "position limit x" and rep["joints"][0]["max"] <= 150.0 - 6.6
    plain, _ = run(demo_printer("xyzac"), job)
    assert plain.report()["completed"] and plain.report()["joints"][0]["max"] == pytest.approx(145.0)


# xyzac, seed 16, job 1 of `tests/bench/limiter.py --seeds 30 --jobs 5`: the NURBS heads for x = 245
# past the 150 limit, and the position stop is due while the S-curve still accelerates at
# 2500 mm/s^2, where one step of delay adds 1.2 mm to the stop. Decided from the present state
# alone, the latch came a step late and x overshot by 0.27 mm.
ACCELERATING_INTO_X_LIMIT = {
    "name": "random",
    "feed": 300.0,
    "start": {"joints": [0.0, 0.0, 0.0, 10.0, 0.0]},
    "moves": [
        {
            "type": "nurbs",
            "degree": 3,
            "feed": 212.72802186984248,
            "points": [
                [0.0, 0.0, 0.0],
                [20.746838879912588, -26.844205356013305, 23.261881624615356],
                [78.68319842843222, -38.74016681886798, -32.1586497908606],
                [116.08213870920899, -46.80097693789688, -9.322004312821043],
            ],
        },
        {
            "type": "nurbs",
            "degree": 3,
            "feed": 264.75589095184114,
            "points": [
                [116.08213870920899, -46.80097693789688, -9.322004312821043],
                [163.07611190545938, -39.62093764872937, -15.768208496476824],
                [206.74596850238134, -7.973568584693794, -9.435155931255373],
                [245.6000370899572, 5.203325024637209, -11.997185857575168],
            ],
        },
        {
            "type": "line",
            "to": [-76.03455890897536, -116.19632592422947, -36.0781481091891],
            "feed": 262.5218217796438,
            "axis": [0.17011597933453432, 0.13549580406363282, 0.9760642605157726],
        },
        {
            "type": "arc",
            "to": [-63.835998442568794, -119.8821716064087, -36.0781481091891],
            "center": [-79.88675838130241, -150.9743571191654, -36.0781481091891],
            "feed": 77.49383896548484,
            "axis": [0.060899517936720916, 0.09996371121719233, 0.9931256240550642],
        },
    ],
}


def test_4_position_stop_decided_while_accelerating_hard_fits_before_the_limit():
    r, samples = run(demo_printer("xyzac"), parse_job(ACCELERATING_INTO_X_LIMIT))
    rep = r.report()
    assert r.outcome is RunOutcome.STOPPED and rep["stop_reason"] == "position limit x"
    assert rep["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}
    x_max = rep["joints"][0]["max"]
    assert 149.0 < x_max <= 150.0
    # The plan saw the crossing before the run: the S-curve brakes for the plan's end from speed.
    assert r.plan.end_reason == StopReason.position_limit("x") and r.plan.end_d < r.path.length_d
    assert max(s.speed for s in samples) > 50.0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [3, 7, 99])
def test_4_random_corpus_over_every_demo_printer(seed):
    # 15 jobs per printer and seed; seed 3 holds the NURBS curvature peak next to the end of a ur5
    # job (job 10) that the past samples alone cannot foresee: the limiter's preview of the path
    # must. A larger corpus: python tests/bench/limiter.py --seeds 30.
    rng = np.random.default_rng(seed)
    counts = {"completed": 0, "stopped": 0, "refused": 0}
    for printer in demo_printers():
        for _ in range(15):
            doc = random_job(printer, rng)
            try:
                job = parse_job(doc)
                r = planned_run(printer, job)
            except JobError as e:
                assert e.where.startswith("moves[") and e.reason
                counts["refused"] += 1
                continue
            while r.outcome is RunOutcome.RUNNING:
                smp = r.step()
                assert all(math.isfinite(x) for x in smp.joints) and math.isfinite(smp.speed)
                assert r.t < 60.0
            rep = r.report()
            assert rep["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}, (printer.name, doc)
            if r.outcome is RunOutcome.STOPPED:
                assert rep["stop_reason"]
            else:
                assert r.outcome is RunOutcome.COMPLETED and rep["distance_mm"] == pytest.approx(r.path.length_d)
            counts[r.outcome.value] += 1
    assert counts["completed"] >= 10 and counts["stopped"] >= 1
