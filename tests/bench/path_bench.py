"""Per-step cost of Path.position for lines, arcs and NURBS, side by side with a geomdl evaluation
per step, and the cost of parsing a 100 000-move job document. Run: python tests/bench/path_bench.py"""

import json
import resource
import sys
import time
from pathlib import Path as FsPath

import numpy as np
from geomdl import NURBS

sys.path.insert(0, str(FsPath(__file__).resolve().parents[2]))
from printserver.config import CartesianLimits  # noqa: E402
from printserver.jobdoc import parse_job  # noqa: E402
from printserver.motion.path import build_path  # noqa: E402
from printserver.motion.pose import Pose  # noqa: E402

TEST_DATA = FsPath(__file__).resolve().parents[1] / "data"
CART = CartesianLimits(feed_max=1000.0, accel=3000.0, jerk=40000.0)


def per_call_us(fn, args, repeat=7):
    runs = []
    for _ in range(repeat):
        t = time.perf_counter()
        for a in args:
            fn(a)
        runs.append((time.perf_counter() - t) / len(args) * 1e6)
    return np.median(runs), np.percentile(runs, 99)


def main() -> None:
    d = json.loads((TEST_DATA / "nurbs" / "linuxcnc_G6.2_Curva_Scrool_M.json").read_text())
    pts = [p + [0.0] for p in d["control_points"]]
    nurbs = {"type": "nurbs", "degree": d["degree"], "points": pts, "weights": d["weights"], "knots": d["knots"]}
    job = parse_job(
        {
            "name": "b",
            "feed": 100.0,
            "moves": [
                nurbs,
                {"type": "line", "to": [0, 0, 0]},
                {"type": "arc", "to": [0, 0, 0], "center": [10, 0, 0], "turns": 1},
            ],
        }
    )
    t = time.perf_counter()
    path = build_path(job, Pose(np.array(pts[0])), CART)
    print(f"build_path with the 221-point Scrool_M NURBS: {(time.perf_counter() - t) * 1e3:.1f} ms")
    (_, n0, n1), (_, l0, l1), (_, a0, a1) = path.move_bounds()
    steps = 20000
    for name, lo, hi in (("line", l0, l1), ("arc", a0, a1), ("nurbs", n0, n1)):
        s = list(np.linspace(lo, hi, steps, endpoint=False))  # consecutive steps, as the trajectory does
        med, p99 = per_call_us(path.position, s)
        print(f"position({name}): median {med:.2f} us, p99 {p99:.2f} us")
    c = NURBS.Curve()
    c.degree, c.ctrlpts, c.weights, c.knotvector = d["degree"], pts, d["weights"], d["knots"]
    u = list(np.linspace(0, 1, 2000, endpoint=False))
    med_g, p99_g = per_call_us(c.evaluate_single, u)
    med_p, _ = per_call_us(path.position, list(np.linspace(n0, n1, 2000, endpoint=False)))
    print(
        f"geomdl evaluate_single (no s->u inversion yet): median {med_g:.2f} us, p99 {p99_g:.2f} us; "
        f"ratio geomdl/table {med_g / med_p:.1f}x"
    )
    moves = [
        {"type": "line", "to": [float(i % 97), float(i % 89), 0.0]}
        if i % 2
        else {"type": "arc", "to": [1.0, 2.0, 0.0], "center": [0.0, 0.0, 0.0], "feed": 20.0}
        for i in range(100_000)
    ]
    raw = json.dumps({"name": "big", "feed": 100.0, "moves": moves})
    times = []
    for _ in range(3):
        t = time.perf_counter()
        parse_job(raw)
        times.append(time.perf_counter() - t)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"parse_job 100 000 moves ({len(raw) / 1e6:.1f} MB): median {np.median(times):.2f} s, max RSS {rss:.0f} MB")


if __name__ == "__main__":
    main()
