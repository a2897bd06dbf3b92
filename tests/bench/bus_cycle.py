"""Cost of one DriveBus.cycle (facade + simulated master + drives), 3 and 6 drives, side by side.

Run: PYTHONPATH=. python tests/bench/bus_cycle.py [--baseline OLD_TREE]
Prints median and p99 microseconds (thread CPU time) per cycle over batches, and the 6/3 ratio.
With --baseline (a copy of an older checkout, e.g. `git archive REV | tar -x -C /tmp/old`), the
same batches run in two child processes, this tree's and the old one's, taking turns, so both see
the same machine load; then it prints both and the after/before ratios.
"""

import argparse
import json
import math
import statistics
import subprocess
import sys
import time
from pathlib import Path

BATCH = 200
BATCHES = 50
SIZES = (3, 6)
TREE = Path(__file__).resolve().parents[2]


def make(n):
    from printserver.drivers.bus.drive_bus import BusConfig, DriveBus

    bus = DriveBus([f"j{i + 1}" for i in range(n)], 0.001, BusConfig())
    bus.bring_up([0.0] * n)
    return bus


def batch(bus, n, k0):
    targets = [
        tuple(30.0 * (1.0 - math.cos(2 * math.pi * 0.5 * (k0 + k) * 0.001)) * (1 + 0.1 * i) for i in range(n))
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
        print(json.dumps({n: batch(bus, n, b * BATCH) for n, bus in buses.items()}), flush=True)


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


if __name__ == "__main__":
    main()
