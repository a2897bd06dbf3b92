"""Benchmark: every shared CAM program, whole, through the dry run (`printserver simulate`'s pipeline).

    PYTHONPATH=. python tests/bench/gcode_sim.py [--only NAME] [--max-time S]

3-axis files on the demo cartesian printer, xyzac files (rotary=True) on the demo xyzac printer,
twice: from home (A = C = 0, where C is undetermined: where the program first tilts the tool the
run rests and turns C to the new azimuth) and from the end of the program's first move that tilts
the tool, the machine started there. systems.ngc has no G20/G21 and is read as inches.
Prints one row per run: moves, motion s, dry-run wall s, completed, violations, stop reason, and
the wall time per step (whole run divided by steps).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
TEST_DATA = REPO / "tests" / "data"

from gcode import convert  # noqa: E402
from printserver.config import demo_printer  # noqa: E402
from printserver.drivers.registry import make_driver  # noqa: E402
from printserver.jobdoc import parse_job  # noqa: E402
from printserver.motion.pose import Pose  # noqa: E402
from printserver.simulate import run_job  # noqa: E402


def _from_first_tilt(job: dict, printer) -> dict:
    """The rest of the job after its first move that tilts the tool, started where it ends."""
    moves = job["moves"]
    k = next(i for i, m in enumerate(moves) if "axis" in m and abs(m["axis"][0]) + abs(m["axis"][1]) > 1e-9)
    pose = Pose(np.array(moves[k]["to"], dtype=float), axis=np.array(moves[k]["axis"]))
    q = make_driver(printer).inverse(pose, np.array(printer.printer.home, dtype=float))
    return dict(job, moves=moves[k + 1 :], start={"joints": [float(x) for x in q]})


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", help="run only files whose name contains this")
    ap.add_argument("--max-time", type=float, default=None, help="halt a run after this much motion, s")
    args = ap.parse_args()
    files = sorted((TEST_DATA / "gcode").glob("*.ngc")) + sorted((TEST_DATA / "nurbs").glob("*.ngc"))
    print(
        f"{'file':34s} {'moves':>5s} {'motion s':>9s} {'wall s':>7s} {'us/step':>7s} {'done':>5s} "
        f"{'violations p/v/a':>16s}  stop reason",
        flush=True,
    )
    for path in files:
        if args.only and args.only not in path.name:
            continue
        rotary = "xyzac" in path.name
        printer = demo_printer("xyzac" if rotary else "cartesian")
        conv = convert(
            path.read_text(),
            name=path.stem,
            feed_max=printer.cartesian.feed_max,
            rotary=rotary,
            units="inch" if path.name == "systems.ngc" else "mm",
            tolerance=printer.gcode.tolerance,
            accel_a=printer.cartesian.accel,
            jerk_j=printer.cartesian.jerk,
        )
        runs = [(path.name, conv.job)]
        if rotary:
            runs.append((path.name + " (from 1st tilt)", _from_first_tilt(conv.job, printer)))
        for label, doc in runs:
            job = parse_job(doc, max_moves=printer.spool.max_moves)
            t0 = time.perf_counter()
            rep = run_job(printer, job, max_time_t=args.max_time).report
            wall = time.perf_counter() - t0
            v = rep["violations"]
            print(
                f"{label:34s} {len(doc['moves']):5d} {rep['duration_s']:9.2f} {wall:7.1f} "
                f"{wall / max(rep['steps'], 1) * 1e6:7.0f} {str(rep['completed']):>5s} "
                f"{v['position']:>6d}/{v['velocity']}/{v['acceleration']:<4d}  {rep['stop_reason']}",
                flush=True,
            )


if __name__ == "__main__":
    main()
