"""Benchmark: the S-curve on a CAM program's own caps against the jerk-limited time-optimal timing
of those caps (copp-py's TOPP3).

    PYTHONPATH=. python tests/bench/gcode_topp3.py [--only NAME] [--max-stations N]

Each shared 3-axis program is converted, planned and dry-run (with its drive bus) on the demo
cartesian printer, as `gcode_sim.py` runs it. Per stretch between stop points, TOPP3
(tests/experiments.py `topp3_rest_to_rest`) then times the one-dimensional problem the S-curve
solves there: the path speed under every zone of the plan (feeds, curvature caps, blended corners,
the joints' zones), the stretch's highest path acceleration and the tool's jerk, on a grid of
GRID_D with every zone boundary on it. TOPP3 is a timing a planner can reach, not a bound (see
`topp3_time`). Prints per program the run's time and TOPP3's over the stretches TOPP3 solves,
their ratio and its median per stretch, and the run's time on the stretches left out (longer than
--max-stations stations, or not solved), all from the run's last step on a stretch's first stop
point to its first step on the next: dwells and program stops are no motion. blur_torus takes
about ten minutes.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
TEST_DATA = REPO / "tests" / "data"

from experiments import topp3_rest_to_rest  # noqa: E402

from gcode import convert  # noqa: E402
from printserver.config import demo_printer  # noqa: E402
from printserver.drivers.registry import make_driver  # noqa: E402
from printserver.jobdoc import parse_job  # noqa: E402
from printserver.motion.feed_plan import FeedPlan, _lower, plan_job, start_joints  # noqa: E402
from printserver.motion.scurve import zone_rows  # noqa: E402
from printserver.simulate import Recorder, run_job  # noqa: E402

GRID_D = 0.02  # mm between stations, zone boundaries added


def _stretch_topp3(plan: FeedPlan, rows: np.ndarray, a: float, b: float, max_n: int) -> float | None:
    cart = plan.printer.cartesian
    inner = rows[:, :2].ravel()
    inner = inner[(inner > a) & (inner < b)]
    s = np.unique(np.concatenate([np.linspace(a, b, max(2, int((b - a) / GRID_D) + 1)), inner]))
    if len(s) > max_n:
        return None
    near = rows[(rows[:, 1] >= a - 1e-9) & (rows[:, 0] <= b + 1e-9)]
    cap = np.full(len(s), cart.feed_max)
    _lower(s, cap, near[:, 0], near[:, 1], near[:, 2])  # each zone on its closed interval
    cap[0] = cap[-1] = 0.0
    piece = plan.piece_at(a)
    accel = max([piece.accel_a, *(r[1] for r in piece.rises)])
    u = (s - a) * 1e-3  # metres keep the solver well conditioned
    n = len(u)
    q = (u[:, None], np.ones((n, 1)), np.zeros((n, 1)), np.zeros((n, 1)))
    v = np.maximum(cap, 1e-6)[:, None] * 1e-3  # the solver wants a positive limit; the ends are rests
    return topp3_rest_to_rest(u, q, v, np.array([accel * 1e-3]), np.array([cart.jerk * 1e-3]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", help="run only files whose name contains this")
    ap.add_argument("--max-stations", type=int, default=30_000, help="leave out longer stretches")
    args = ap.parse_args()
    files = [
        f
        for f in sorted((TEST_DATA / "gcode").glob("*.ngc")) + sorted((TEST_DATA / "nurbs").glob("*.ngc"))
        if "xyzac" not in f.name and (not args.only or args.only in f.name)
    ]
    printer = demo_printer("cartesian")
    cart = printer.cartesian
    print(
        f"{'file':24s} {'stretches':>9s} {'solved':>6s} {'run s':>8s} {'TOPP3 s':>8s} {'ratio':>6s} "
        f"{'median':>6s} {'left out: run s':>15s}",
        flush=True,
    )
    for path in files:
        conv = convert(
            path.read_text(),
            name=path.stem,
            feed_max=cart.feed_max,
            units="inch" if path.name == "systems.ngc" else "mm",
            tolerance=printer.gcode.tolerance,
            accel_a=cart.accel,
            jerk_j=cart.jerk,
        )
        job = parse_job(conv.job, max_moves=printer.spool.max_moves)
        plan = plan_job(printer, job, make_driver(printer), here=start_joints(printer, job))
        rec = Recorder([j.name for j in printer.joints])
        run_job(printer, job, plan=plan, recorder=rec)
        run_s, run_t = np.asarray(rec.s), np.asarray(rec.t)
        rows = zone_rows(plan.zones)
        stops = sorted({float(z[0]) for z in rows if z[2] == 0.0} | {0.0, plan.end_d})
        solved, ratios, left_out = [], [], 0.0
        for a, b in zip(stops[:-1], stops[1:]):
            if b - a < 1e-3:
                continue
            # From the run's last step at a to its first at b: a dwell or a program stop at rest
            # on a stop point is no motion.
            leave = max(int(np.searchsorted(run_s, a + 1e-7, side="right")) - 1, 0)
            arrive = min(int(np.searchsorted(run_s, b - 1e-7)), len(run_s) - 1)
            t_run = float(run_t[arrive] - (run_t[leave] if run_s[leave] <= a + 1e-7 else 0.0))
            t3 = _stretch_topp3(plan, rows, a, b, args.max_stations)
            if t3 is None:
                left_out += t_run
                continue
            solved.append((t_run, t3))
            ratios.append(t_run / t3)
        run_sum = sum(t for t, _ in solved)
        t3_sum = sum(t for _, t in solved)
        print(
            f"{path.name:24s} {len(stops) - 1:9d} {len(solved):6d} {run_sum:8.2f} {t3_sum:8.2f} "
            f"{run_sum / t3_sum if t3_sum else float('nan'):6.3f} "
            f"{statistics.median(ratios) if ratios else float('nan'):6.3f} {left_out:15.2f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
