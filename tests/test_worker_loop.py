"""The pacing loop and its statistics (in this process, no worker needed)."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from printserver.worker.loop import LatencyHistogram, LoopStats, PeriodicTimer, SchedClass


def test_histogram_percentiles_match_numpy_within_a_bin():
    rng = np.random.default_rng(7)
    for trial in range(20):
        # a mix of fine (sub-ms) and coarse (ms) lateness, as a VM produces
        n = int(rng.integers(1, 5000))
        late_us = np.where(rng.random(n) < 0.9, rng.exponential(40.0, n), rng.uniform(1000, 60000, n))
        h = LatencyHistogram()
        for x in late_us:
            h.add(int(x * 1000))
        assert h.count == n
        assert h.max_us == pytest.approx(late_us.max(), abs=1e-3)
        for q in (0.5, 0.99):
            exact = float(np.quantile(late_us, q, method="inverted_cdf"))
            width = 1.0 if exact < 1000 else 100.0
            got = h.percentile(q)
            assert exact - 1e-9 <= got <= exact + width + 1e-9, (trial, q, exact, got)


def test_histogram_clamps_negative_and_huge_values():
    h = LatencyHistogram()
    h.add(-5000)
    h.add(5_000_000_000)  # 5 s: the overflow bin
    assert h.count == 2
    assert h.percentile(0.5) == 1.0
    assert h.percentile(1.0) == pytest.approx(5e6)
    h.clear()
    assert h.count == 0 and h.percentile(0.99) == 0.0


def test_stats_count_overruns_only_beyond_one_period():
    s = LoopStats()
    period = 1_000_000
    for late in (0, 500_000, 1_000_000, 1_000_001, 30_000_000):
        s.record(late, period)
    snap = s.snapshot()
    assert snap["cycles"] == 5
    assert snap["overruns"] == 2
    assert snap["lateness_us"]["max"] == 30000.0
    assert set(snap["lateness_us"]) == {"p50", "p99", "max"}


def test_timer_keeps_absolute_deadlines_and_reanchors_after_a_stall():
    t = PeriodicTimer(0.001, spin_t=50e-6)
    stats = LoopStats()
    t0 = time.monotonic_ns()
    for _ in range(50):
        stats.record(t.wait(), t.period_ns)
    # absolute deadlines: 50 cycles can never take less than 49 periods of wall time
    assert time.monotonic_ns() - t0 >= 49 * t.period_ns
    assert stats.cycles == 50
    time.sleep(0.02)  # a host stall inside a cycle
    late = t.wait()
    assert late > 19 * t.period_ns  # reported as one late cycle...
    before = stats.overruns
    stats.record(late, t.period_ns)
    assert stats.overruns == before + 1
    # ...and the deadlines restart from now rather than firing the 20 missed cycles back to back
    t1 = time.monotonic_ns()
    for _ in range(5):
        t.wait()
    assert time.monotonic_ns() - t1 >= 4 * t.period_ns


def test_timer_refuses_a_non_positive_period():
    with pytest.raises(ValueError, match="period"):
        PeriodicTimer(0.0)


def test_setup_realtime_reports_what_it_got():
    # run it in a child so this test process keeps its normal scheduling
    code = (
        "from printserver.worker.loop import setup_realtime; import os, json;"
        "r = setup_realtime(); print(json.dumps(r.as_dict())); "
        "print(os.sched_getscheduler(0) == os.SCHED_FIFO, sorted(os.sched_getaffinity(0)))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=str(Path(__file__).resolve().parent.parent),
    ).stdout

    first, second = out.strip().splitlines()
    rt = json.loads(first)
    is_fifo, cpus = second.split(" ", 1)
    assert rt["scheduler"] in {c.value for c in SchedClass}
    assert (rt["scheduler"] == "SCHED_FIFO") == (is_fifo == "True")
    assert rt["cpus"] == json.loads(cpus)
