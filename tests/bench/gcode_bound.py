"""Benchmark: what the converted geometry of each shared 3-axis CAM program allows, apart from the
limiter (on the demo cartesian printer).

    PYTHONPATH=. python tests/bench/gcode_bound.py [--only NAME] [--scurve] [--tolerance MM]

Per program: the conversion's CPU time (median of 3), its moves, blended corners and fitted runs,
the path length, its stop points, and the time-optimal bound of the path's own speed caps (each
move's feed, v^2 kappa <= accel and v^3 kappa^2 <= jerk on curves, a stop at every corner that
is not tangent): a forward and a backward pass at the Cartesian acceleration over a grid every
GRID_D, jerk ignored, so a lower bound for any jerk-limited run of that path; and the jerk floor,
a bound that counts the jerk too (`jerk_floor`). With --scurve, also
the dry run's motion time without the predictive joint limiter (the S-curve against the path's
caps alone; violations counted as usual). Run it in two checkouts to compare geometries.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
TEST_DATA = REPO / "tests" / "data"

from experiments import ruckig_rest_to_rest  # noqa: E402

from gcode import convert  # noqa: E402
from printserver.config import demo_printer  # noqa: E402
from printserver.jobdoc import parse_job  # noqa: E402
from printserver.motion.path import build_path  # noqa: E402
from printserver.motion.pose import Pose  # noqa: E402
from printserver.simulate import run_job  # noqa: E402

GRID_D = 0.01


def _zone_speed(path, accel: float, feed_max: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid (every GRID_D), the path's caps on it (each move's feed, curvature, stops) and the
    fastest speed they and `accel` allow, rest to rest."""
    n = max(2, math.ceil(path.length_d / GRID_D) + 1)
    s = np.linspace(0.0, path.length_d, n)
    cap = np.full(n, feed_max)
    for z in path.zones():
        if z.s_end > z.s_begin:  # a span: every grid point in it and the two around it
            i0 = max(int(np.searchsorted(s, z.s_begin)) - 1, 0)
            i1 = min(int(np.searchsorted(s, z.s_end)) + 1, n)
        else:  # a point: the nearest grid point
            i0 = int(np.clip(np.rint(z.s_begin / (s[1] - s[0])), 0, n - 1))
            i1 = i0 + 1
        cap[i0:i1] = np.minimum(cap[i0:i1], z.v_max)
    cap[0] = cap[-1] = 0.0
    v2 = cap * cap
    step = 2.0 * accel * (s[1] - s[0])
    v2f = v2.tolist()
    for i in range(1, n):
        v2f[i] = min(v2f[i], v2f[i - 1] + step)
    for i in range(n - 2, -1, -1):
        v2f[i] = min(v2f[i], v2f[i + 1] + step)
    return s, cap, np.sqrt(np.array(v2f))


def _interval_t(s: np.ndarray, v: np.ndarray, accel: float) -> np.ndarray:
    # constant acceleration between grid points: dt = 2 ds / (v0 + v1); between two rests (a dwell
    # beside a corner) the fastest is to speed up half way and slow down: 2 sqrt(ds / accel)
    ds = s[1] - s[0]
    return 2.0 * ds / np.maximum(v[1:] + v[:-1], math.sqrt(accel * ds))


def zone_bound(path, accel: float, feed_max: float) -> float:
    """Seconds to travel the path at the fastest speed its zones and `accel` allow, rest to rest."""
    s, _, v = _zone_speed(path, accel, feed_max)
    return float(np.sum(_interval_t(s, v, accel)))


def jerk_floor(path, accel: float, jerk: float, feed_max: float) -> float:
    """A bound of jerk-limited runs of the path: per stretch from stop point to stop point, the
    larger of `zone_bound`'s time and ruckig's time-optimal rest-to-rest motion over its length at
    the highest cap on it (with `accel` and `jerk`). Each is a relaxation of the run's problem,
    so neither is faster than any run; it still knows nothing of the slow points inside a stretch
    (a blended corner), so the runs stay well above it where those are many."""
    s, cap, v = _zone_speed(path, accel, feed_max)
    t_at = np.concatenate([[0.0], np.cumsum(_interval_t(s, v, accel))])
    stops = sorted({z.s_begin for z in path.zones() if z.v_max == 0.0} | {0.0, path.length_d})
    total = 0.0
    for a, b in zip(stops[:-1], stops[1:]):
        i0, i1 = int(np.searchsorted(s, a)), min(int(np.searchsorted(s, b)), len(s) - 1)
        t_free = float(t_at[i1] - t_at[i0])
        inside = cap[i0 + 1 : i1]
        if not len(inside) or inside.max() <= 0.0:
            total += t_free  # shorter than the grid: the jerk-free time alone
            continue
        total += max(t_free, ruckig_rest_to_rest(b - a, float(inside.max()), accel, jerk))
    return total


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", help="run only files whose name contains this")
    ap.add_argument("--scurve", action="store_true", help="also dry-run without the predictive limiter")
    ap.add_argument(
        "--tolerance", type=float, default=None, help="mm, for programs that give none (default: the demo printer's)"
    )
    args = ap.parse_args()
    files = [
        f
        for f in sorted((TEST_DATA / "gcode").glob("*.ngc")) + sorted((TEST_DATA / "nurbs").glob("*.ngc"))
        if "xyzac" not in f.name
    ]
    print(
        f"{'file':24s} {'conv s':>6s} {'moves':>5s} {'corners':>7s} {'runs':>5s} {'length':>8s} "
        f"{'stops':>5s} {'bound s':>8s} {'jerk fl s':>9s} {'s-curve s':>9s} violations",
        flush=True,
    )
    for path in files:
        if args.only and args.only not in path.name:
            continue
        printer = demo_printer("cartesian")
        tol = printer.gcode.tolerance if args.tolerance is None else args.tolerance
        text = path.read_text()
        times = []
        for _ in range(3):
            t0 = time.process_time()
            conv = convert(
                text,
                name=path.stem,
                feed_max=printer.cartesian.feed_max,
                units="inch" if path.name == "systems.ngc" else "mm",
                tolerance=tol,
                accel_a=printer.cartesian.accel,
                jerk_j=printer.cartesian.jerk,
            )
            times.append(time.process_time() - t0)
        job = parse_job(conv.job, max_moves=printer.spool.max_moves)
        p = build_path(job, Pose(np.array(printer.printer.home[:3], dtype=float)), printer.cartesian)
        stops = sum(1 for z in p.zones() if z.v_max == 0.0)
        cart = printer.cartesian
        bound = zone_bound(p, cart.accel, cart.feed_max)
        floor = jerk_floor(p, cart.accel, cart.jerk, cart.feed_max)
        scurve, viol = "", ""
        if args.scurve:
            rep = run_job(printer, job, limiter=False).report
            v = rep["violations"]
            scurve, viol = f"{rep['duration_s']:.2f}", f"{v['position']}/{v['velocity']}/{v['acceleration']}"
        print(
            f"{path.name:24s} {statistics.median(times):6.3f} {len(conv.job['moves']):5d} "
            f"{conv.blended:7d} {getattr(conv, 'fitted', 0):5d} {p.length_d:8.1f} {stops:5d} "
            f"{bound:8.2f} {floor:9.2f} {scurve:>9s} {viol}",
            flush=True,
        )


if __name__ == "__main__":
    main()
