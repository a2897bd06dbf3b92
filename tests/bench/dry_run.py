"""Dry-run speed (issue 11 item 7): motion seconds per wall second of the real dry run
(`printserver.simulate.dry_run`: planning, the motion core and the simulated drive bus, as the
spooler's validations and `printserver simulate` run it), on six-axis and 5-axis jobs; and the CPU
of one full step (`Machine.step`), median.

    python tests/bench/dry_run.py [--before OLD_TREE] [--rounds 3]

The jobs: the ur5 on a NURBS curve (the one of tests/test_feed_plan.py) and seeded corpus jobs
(tests/experiments.py `random_job`, 30 moves each, the first
three of each printer's seeded sequence that the arm can reach) on the ur5 and the xyzac. With --before (a checkout of an older
commit with its own .venv, or the same venv when it can import that tree), the same jobs run in a
child process of each tree, taking turns round by round, so both see the same machine load; the
speeds printed are medians over the rounds, and the ratio is now / before.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

TREE = Path(__file__).resolve().parents[2]

CHILD = r"""
import json, statistics, sys, time
tree = sys.argv[1]
sys.path[:0] = [tree, tree + "/tests"]
import numpy as np
from experiments import demo_printer, random_job
from printserver.jobdoc import JobError, parse_job
from printserver.motion.feed_plan import start_joints
from printserver.simulate import dry_run
from printserver.worker.machine import Machine

def ur5_nurbs():
    from test_feed_plan import _ur5_nurbs
    return _ur5_nurbs()

def jobs():
    out = [("ur5 nurbs", *ur5_nurbs())]
    rng = np.random.default_rng(7)
    for name in ("ur5", "xyzac"):
        p = demo_printer(name)
        for k in range(3):
            while True:  # a long random job may leave the arm's reach: the next one, then
                job = parse_job(random_job(p, rng, n_moves=30))
                try:
                    Machine(p, joints=start_joints(p, job)).plan(job)
                    break
                except JobError:
                    pass
            out.append((f"{name} corpus {k}", p, job))
    return out

cases = jobs()
for line in sys.stdin:
    row = {}
    for label, p, job in cases:
        t0 = time.perf_counter()
        rep = dry_run(p, job)
        wall = time.perf_counter() - t0
        m = Machine(p, joints=start_joints(p, job))
        m.begin(m.plan(job))
        cpu = []
        while True:
            c0 = time.thread_time_ns()
            st = m.step()
            cpu.append(time.thread_time_ns() - c0)
            if st.ended is not None:
                break
        row[label] = [rep["duration_s"], wall, statistics.median(cpu) / 1e3]
    print(json.dumps(row), flush=True)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, help="an older checkout to run side by side")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    trees = {"now": TREE}
    if args.before is not None:
        trees["before"] = args.before.resolve()
    procs = {}
    for key, tree in trees.items():
        py = tree / ".venv" / "bin" / "python"
        procs[key] = subprocess.Popen(
            [str(py if py.exists() else sys.executable), "-c", CHILD, str(tree)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=tree,
        )
    rows: dict[str, list[dict]] = {k: [] for k in trees}
    for _ in range(args.rounds):
        for key, p in procs.items():
            assert p.stdin is not None and p.stdout is not None
            p.stdin.write("go\n")
            p.stdin.flush()
            rows[key].append(json.loads(p.stdout.readline()))
    for p in procs.values():
        assert p.stdin is not None
        p.stdin.close()
        p.wait()
    labels = list(rows["now"][0])
    head = f"{'job':16} {'motion s':>9} " + " ".join(f"{k + ' x real':>13} {k + ' step us':>15}" for k in trees)
    print(head + ("   speed now/before" if "before" in trees else ""))
    speeds: dict[str, list[float]] = {k: [] for k in trees}
    for label in labels:
        cells, per = [], {}
        for key in trees:
            motion = rows[key][0][label][0]
            speed = statistics.median(r[label][0] / r[label][1] for r in rows[key])
            step = statistics.median(r[label][2] for r in rows[key])
            per[key] = speed
            speeds[key].append(speed)
            cells.append(f"{speed:13.1f} {step:15.1f}")
        line = f"{label:16} {motion:9.2f} " + " ".join(cells)
        if "before" in per:
            line += f"   {per['now'] / per['before']:.2f}"
        print(line)
    print(
        "median speed (motion s per wall s): " + ", ".join(f"{k} {statistics.median(v):.1f}" for k, v in speeds.items())
    )


if __name__ == "__main__":
    main()
