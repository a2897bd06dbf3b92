"""Cost of one DriveBus.cycle (facade + simulated master + drives), 3 and 6 drives, side by side.

Run: PYTHONPATH=. python tests/bench/bus_cycle.py [--baseline OLD_TREE]
Prints median and p99 microseconds (thread CPU time) per cycle over batches, and the 6/3 ratio.
The 6 drives are the demo ur5's bus (its joints, step and [bus] table, from its home), fed numpy
targets as the worker feeds it; the 3 drives a bus of the default [bus] table.
With --baseline (a copy of an older checkout, e.g. `git archive REV | tar -x -C /tmp/old`), the
same batches run in two child processes, this tree's and the old one's, taking turns, so both see
the same machine load; then it prints both and the after/before ratios. Last, the wall time of a
fresh process that imports the bus, brings it up and makes its first cycle (median of 5 runs):
the bus's kernels bring numba in (about 1 s), which a worker loads anyway for the motion core's.
"""

import argparse
import json
import math
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

BATCH = 200
BATCHES = 50
SIZES = (3, 6)
TREE = Path(__file__).resolve().parents[2]


def make(n):
    """A brought-up bus of n drives, and where they stand."""
    from printserver.config import demo_printer
    from printserver.drivers.bus.drive_bus import BusConfig, DriveBus

    if n == 6:
        ur5 = demo_printer("ur5")
        names, step_t, table, home = [j.name for j in ur5.joints], ur5.step_t, ur5.bus, ur5.printer.home
    else:
        names, step_t, table, home = [f"j{i + 1}" for i in range(n)], 0.001, {}, [0.0] * n
    bus = DriveBus(names, step_t, BusConfig.from_mapping(table))
    bus.bring_up(home)
    return bus, np.array(home, dtype=float)


def batch(bus, home, k0):
    n = len(home)
    targets = [
        home
        + np.array([30.0 * (1.0 - math.cos(2 * math.pi * 0.5 * (k0 + k) * 0.001)) * (1 + 0.1 * i) for i in range(n)])
        for k in range(BATCH)
    ]
    t0 = time.thread_time_ns()
    for q in targets:
        bus.cycle(q)
    us = (time.thread_time_ns() - t0) / BATCH / 1000.0
    assert bus.fault is None, bus.fault  # a faulted bus would measure the braking path
    return us


def child(tree: str) -> None:
    """One batch per size for every line read on stdin, as a JSON line {size: us}."""
    sys.path.insert(0, tree)
    buses = {n: make(n) for n in SIZES}
    for b, _ in enumerate(sys.stdin):
        print(json.dumps({n: batch(bus, home, b * BATCH) for n, (bus, home) in buses.items()}), flush=True)


FIRST_CYCLE = (
    "import sys; sys.path.insert(0, sys.argv[1])\n"
    "from printserver.drivers.bus.drive_bus import BusConfig, DriveBus\n"
    "bus = DriveBus(['a', 'b', 'c', 'd', 'e', 'f'], 0.001, BusConfig())\n"
    "bus.bring_up([0.0] * 6)\n"
    "bus.cycle([0.1] * 6)\n"
)


def first_cycle_ms(tree: str) -> float:
    runs = []
    for _ in range(5):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", FIRST_CYCLE, tree], check=True)
        runs.append((time.perf_counter() - t0) * 1000.0)
    return statistics.median(runs)


def summary(label, xs):
    xs = sorted(xs)
    med = statistics.median(xs)
    p99 = xs[min(len(xs) - 1, int(0.99 * len(xs)))]
    print(f"{label}: median {med:5.1f} us/cycle, p99 {p99:6.1f} us/cycle (batches of {BATCH})")
    return med


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default=None, metavar="OLD_TREE", help="another checkout to run beside this one")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(a.child)
        return
    trees = [("after", str(TREE))] + ([("before", a.baseline)] if a.baseline else [])
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, "--child", t], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        for _, t in trees
    ]
    samples = [{n: [] for n in SIZES} for _ in trees]
    for b in range(BATCHES):  # interleaved, so all see the same machine load
        order = range(len(trees)) if b % 2 == 0 else reversed(range(len(trees)))
        for i in order:
            procs[i].stdin.write("go\n")
            procs[i].stdin.flush()
            line = procs[i].stdout.readline()
            if not line:
                raise SystemExit(f"the bench child for {trees[i][1]} died")
            for n, us in json.loads(line).items():
                samples[i][int(n)].append(us)
    for p in procs:
        p.stdin.close()
        p.wait()
    med = {}
    for n in SIZES:
        for (label, _), s in zip(trees, samples):
            med[label, n] = summary(f"{n} drives {label:6s}" if a.baseline else f"{n} drives", s[n])
        if a.baseline:
            print(f"{n} drives after/before: {med['after', n] / med['before', n]:.2f}")
    for label, _ in trees:
        print(f"ratio 6/3 drives{' ' + label if a.baseline else ''}: {med[label, 6] / med[label, 3]:.2f}")
    for label, tree in trees:
        print(
            f"fresh process to its first cycle{' ' + label if a.baseline else ''}: {first_cycle_ms(tree):.0f} ms wall"
        )


if __name__ == "__main__":
    main()
