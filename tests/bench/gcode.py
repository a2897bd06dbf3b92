"""Benchmark: G-code conversion time of the largest shared file (and the others), median and p99.

PYTHONPATH=. python tests/bench/gcode.py [--runs N]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
TEST_DATA = REPO / "tests" / "data"

from gcode import convert  # noqa: E402


def measure(text: str, rotary: bool, runs: int) -> tuple[float, float, int]:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        result = convert(text, rotary=rotary)
        times.append(time.perf_counter() - t0)
    times.sort()
    p99 = times[min(len(times) - 1, round(0.99 * (len(times) - 1)))]
    return statistics.median(times), p99, len(result.job["moves"])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=20)
    args = ap.parse_args()
    files = sorted((TEST_DATA / "gcode").glob("*.ngc"), key=lambda p: -p.stat().st_size)
    files += sorted((TEST_DATA / "nurbs").glob("*.ngc"))
    print(f"{'file':28s} {'KB':>6s} {'lines':>6s} {'moves':>6s} {'median ms':>10s} {'p99 ms':>8s} {'us/line':>8s}")
    for path in files:
        text = path.read_text()
        n_lines = text.count("\n") + 1
        med, p99, moves = measure(text, "xyzac" in path.name, args.runs)
        print(
            f"{path.name:28s} {len(text) / 1024:6.0f} {n_lines:6d} {moves:6d} "
            f"{med * 1e3:10.1f} {p99 * 1e3:8.1f} {med / n_lines * 1e6:8.1f}"
        )


if __name__ == "__main__":
    main()
