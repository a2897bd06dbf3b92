"""Cost of one DriveBus.cycle (facade + simulated master + drives), 3 and 6 drives, side by side.

Run: PYTHONPATH=. python tests/bench/bus_cycle.py
Prints median and p99 microseconds per cycle over batches, and the 6/3 ratio.
"""

import math
import statistics
import time

from drivers.bus.drive_bus import BusConfig, DriveBus

BATCH = 200
BATCHES = 50


def make(n):
    bus = DriveBus([f"j{i + 1}" for i in range(n)], 0.001, BusConfig())
    bus.bring_up([0.0] * n)
    return bus


def batch(bus, n, k0):
    targets = [tuple(30.0 * (1.0 - math.cos(2 * math.pi * 0.5 * (k0 + k) * 0.001)) * (1 + 0.1 * i)
                     for i in range(n)) for k in range(BATCH)]
    t0 = time.perf_counter_ns()
    for q in targets:
        bus.cycle(q)
    return (time.perf_counter_ns() - t0) / BATCH / 1000.0


def main():
    buses = {n: make(n) for n in (3, 6)}
    samples = {3: [], 6: []}
    for b in range(BATCHES):            # interleaved, so both see the same machine load
        for n, bus in buses.items():
            samples[n].append(batch(bus, n, b * BATCH))
    for n, bus in buses.items():
        assert bus.fault is None, bus.fault       # a faulted bus would measure the braking path
    med = {}
    for n, xs in samples.items():
        xs.sort()
        med[n] = statistics.median(xs)
        p99 = xs[min(len(xs) - 1, int(0.99 * len(xs)))]
        print(f"{n} drives: median {med[n]:.1f} us/cycle, p99 {p99:.1f} us/cycle (batches of {BATCH})")
    print(f"ratio 6/3 drives: {med[6] / med[3]:.2f}")


if __name__ == "__main__":
    main()
