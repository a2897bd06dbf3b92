"""Per-step cost of the S-curve profile generator plus path evaluation, on a line, an arc and the
221-point shared NURBS curve, and the cost of loading a 10 000-move job (parse, path, zones,
generator set-up). Medians and p99 over single steps, profile and path side by side.
Run: python tests/bench/motion.py"""

import json
import sys
import time
from pathlib import Path as FsPath

import numpy as np

sys.path.insert(0, str(FsPath(__file__).resolve().parents[2]))
from printserver.config import CartesianLimits  # noqa: E402
from printserver.jobdoc import parse_job  # noqa: E402
from printserver.motion.path import build_path  # noqa: E402
from printserver.motion.pose import Pose  # noqa: E402
from printserver.motion.scurve import SCurveProfile  # noqa: E402

TEST_DATA = FsPath(__file__).resolve().parents[1] / "data"
CART = CartesianLimits(feed_max=1000.0, accel=3000.0, jerk=40000.0)
STEP_T = 1e-3


def run(path, v_set: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-step ns of gen.step and of path.position, step by step to the end of the path."""
    gen = SCurveProfile(path.length_d, CART.accel, CART.jerk, STEP_T, path.zones())
    t_gen, t_path = [], []
    clock = time.perf_counter_ns
    while not gen.done:
        t0 = clock()
        st = gen.step(v_set)
        t1 = clock()
        path.position(st.s)
        t2 = clock()
        t_gen.append(t1 - t0)
        t_path.append(t2 - t1)
        if gen.resting_at_point is not None:
            gen.step(v_set)  # corners rest for one step only
    return np.array(t_gen) / 1e3, np.array(t_path) / 1e3


def main() -> None:
    d = json.loads((TEST_DATA / "nurbs" / "linuxcnc_G6.2_Curva_Scrool_M.json").read_text())
    pts = [p + [0.0] for p in d["control_points"]]
    nurbs = {"type": "nurbs", "degree": d["degree"], "points": pts, "weights": d["weights"], "knots": d["knots"]}
    cases = {
        "line": ([0.0, 0.0, 0.0], [{"type": "line", "to": [300.0, 100.0, 0.0]}]),
        "arc": ([0.0, 0.0, 0.0], [{"type": "arc", "to": [0.0, 0.0, 0.0], "center": [50.0, 0.0, 0.0], "turns": 1}]),
        "nurbs": (pts[0], [nurbs]),
    }
    for name, (start, moves) in cases.items():
        job = parse_job({"name": name, "feed": 800.0, "moves": moves})
        path = build_path(job, Pose(np.array(start, dtype=float)), CART, step_t=STEP_T)
        run(path, 800.0)  # warms caches
        runs = [run(path, 800.0) for _ in range(5)]
        g = np.concatenate([r[0] for r in runs])
        p = np.concatenate([r[1] for r in runs])
        tot = g + p
        print(
            f"{name:5s} ({path.length_d:7.1f} mm, {len(path.zones()):4d} zones, {len(g) // 5:5d} steps x 5): "
            f"profile median {np.median(g):5.2f} us p99 {np.percentile(g, 99):6.2f} us | "
            f"path.position median {np.median(p):5.2f} us p99 {np.percentile(p, 99):6.2f} us | "
            f"both median {np.median(tot):5.2f} us p99 {np.percentile(tot, 99):6.2f} us | "
            f"profile/path {np.median(g) / np.median(p):.2f}x"
        )
    moves = []  # a raster: 100 mm lines joined by half circles, 10 000 moves
    for k in range(5_000):
        x = 100.0 * ((k + 1) % 2)
        y = 10.0 * k
        moves.append({"type": "line", "to": [x, y, 0.0]})
        moves.append({"type": "arc", "to": [x, y + 10.0, 0.0], "center": [x, y + 5.0, 0.0], "feed": 300.0})
    raw = json.dumps({"name": "big", "feed": 100.0, "moves": moves})
    parse, build, setup = [], [], []
    for _ in range(3):
        t0 = time.perf_counter()
        job = parse_job(raw)
        t1 = time.perf_counter()
        path = build_path(job, Pose(np.zeros(3)), CART, step_t=STEP_T)
        t2 = time.perf_counter()
        SCurveProfile(path.length_d, CART.accel, CART.jerk, STEP_T, path.zones())
        t3 = time.perf_counter()
        parse.append(t1 - t0)
        build.append(t2 - t1)
        setup.append(t3 - t2)
    print(
        f"10 000-move job ({len(raw) / 1e6:.2f} MB, {len(path.zones())} zones): median parse {np.median(parse):.3f} s, "
        f"build_path {np.median(build):.3f} s, SCurveProfile set-up {np.median(setup):.3f} s, "
        f"total {np.median(parse) + np.median(build) + np.median(setup):.3f} s"
    )


if __name__ == "__main__":
    main()
