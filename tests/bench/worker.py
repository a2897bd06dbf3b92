"""Benchmark of the worker: the cost of one full machine step, and real-time pacing.

    python tests/bench/worker.py [--seconds 60] [--steps 3000] [--printer NAME ...]

1. One full step (profile, path, limiter, kinematics, bus) of every demo printer on a NURBS path:
   CPU time (thread_time_ns) and wall time per step, median and p99 in microseconds.
2. Real-time pacing over `--seconds`: first a bare 1 kHz sleep-and-spin loop in a spawned process
   set up exactly like a worker (the VM's own jitter), then a worker process running a job of that
   length on the ur5 with the server idle; lateness p50 / p99 / max and overruns side by side.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments import planned_run  # noqa: E402

from printserver.config import DEMO_PRINTERS, PrinterConfig, demo_printer  # noqa: E402
from printserver.jobdoc import parse_job  # noqa: E402
from printserver.motion.run_state import RunOutcome  # noqa: E402
from printserver.worker import protocol as P  # noqa: E402
from printserver.worker.loop import LoopStats, PeriodicTimer, setup_realtime  # noqa: E402
from printserver.worker.machine import Machine  # noqa: E402
from printserver.worker.process import WorkerOptions  # noqa: E402
from printserver.worker.supervisor import _CTX, WorkerHandle  # noqa: E402


def nurbs_job(printer: PrinterConfig, size: float = 20.0, feed: float = 100.0) -> dict:
    """A closed NURBS loop in the XY plane through the home position, for any demo printer."""
    m = Machine(printer)
    x, y, z = m.position
    d = size
    pts = [[x, y, z], [x + d, y, z], [x + d, y + d, z], [x, y + d, z], [x - d, y + d, z], [x - d, y, z], [x, y, z]]
    return {
        "name": "bench-nurbs",
        "printer": printer.name,
        "feed": feed,
        "moves": [{"type": "nurbs", "degree": 3, "points": pts}, {"type": "nurbs", "degree": 3, "points": pts}],
    }


def circle_job(printer: PrinterConfig, seconds: float, radius: float = 30.0, feed: float = 60.0) -> dict:
    m = Machine(printer)
    x, y, z = m.position
    turns = max(1, math.ceil(seconds * feed / (2 * math.pi * radius)))
    return {
        "name": "bench-circle",
        "printer": printer.name,
        "feed": feed,
        "moves": [{"type": "arc", "to": [x, y, z], "center": [x + radius, y, z], "normal": [0, 0, 1], "turns": turns}],
    }


def _measure(fn, keep_going, max_steps: int) -> tuple[np.ndarray, np.ndarray]:
    cpu, wall = [], []
    tt, pc = time.thread_time_ns, time.perf_counter_ns
    while keep_going() and len(cpu) < max_steps:
        c0, w0 = tt(), pc()
        fn()
        cpu.append(tt() - c0)
        wall.append(pc() - w0)
    return np.asarray(cpu) / 1000.0, np.asarray(wall) / 1000.0


def step_cost(name: str, max_steps: int) -> None:
    """The full step, and side by side its two halves: the job run alone and the bus alone."""
    printer = demo_printer(name)
    doc = nurbs_job(printer)
    m = Machine(printer)
    m.start(parse_job(doc))
    full = _measure(m.step, lambda: m.busy, max_steps)
    run = planned_run(printer, parse_job(doc))
    alone = _measure(run.step, lambda: run.outcome is RunOutcome.RUNNING, max_steps)
    bus = Machine(printer).bus
    q = np.asarray(printer.printer.home, dtype=float)
    cyc = _measure(lambda: bus.cycle(q), lambda: True, max_steps)
    for label, (c, w) in (("full", full), ("run only", alone), ("bus only", cyc)):
        print(
            f"step  {name:10s} {label:9s} steps={len(c):6d}  cpu us: median {np.median(c):7.1f}  "
            f"p99 {np.percentile(c, 99):7.1f}   wall us: median {np.median(w):7.1f}  p99 {np.percentile(w, 99):7.1f}"
        )


def _bare_loop(conn, seconds: float, spin_t: float) -> None:
    rt = setup_realtime()
    t = PeriodicTimer(0.001, spin_t=spin_t)
    s = LoopStats()
    for _ in range(int(seconds * 1000)):
        s.record(t.wait(), t.period_ns)
    conn.send(s.snapshot() | {"realtime": rt.as_dict()})
    conn.close()


def bare(seconds: float, spin_t: float) -> dict:
    parent, child = _CTX.Pipe()
    p = _CTX.Process(target=_bare_loop, args=(child, seconds, spin_t))
    p.start()
    child.close()
    out = parent.recv()
    p.join()
    return out


def realtime_run(seconds: float, spin_t: float) -> dict:
    printer = demo_printer("ur5")
    doc = circle_job(printer, seconds)
    done = threading.Event()
    ended: list[P.JobEnded] = []

    def on_message(msg):
        if isinstance(msg, P.JobEnded):
            ended.append(msg)
            done.set()

    h = WorkerHandle(printer, on_message, lambda code: done.set(), options=WorkerOptions(spin_t=spin_t))
    h.restart_on_exit = False
    h.start()
    try:
        h.send(P.StartJob("bench", doc))
        done.wait()
    finally:
        h.stop()
    if not ended:
        raise SystemExit("the worker died during the run")
    return ended[0].report["timing"] | {
        "outcome": ended[0].outcome.value,
        "duration_s": ended[0].report.get("duration_s"),
    }


def _fmt(label: str, t: dict) -> str:
    lat = t["lateness_us"]
    return (
        f"{label:8s} cycles={t['cycles']:6d} overruns={t['overruns']:4d}  lateness us: "
        f"p50 {lat['p50']:8.1f}  p99 {lat['p99']:8.1f}  max {lat['max']:9.1f}  "
        f"({t['realtime']['scheduler']}, cpus {t['realtime']['cpus']})"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of each real-time run")
    ap.add_argument("--steps", type=int, default=3000, help="steps measured per printer")
    ap.add_argument("--printer", action="append", default=None, choices=DEMO_PRINTERS)
    ap.add_argument("--spin-us", type=float, default=100.0)
    a = ap.parse_args()
    for name in a.printer or DEMO_PRINTERS:
        step_cost(name, a.steps)
    if a.seconds > 0:
        spin = a.spin_us * 1e-6
        b = bare(a.seconds, spin)
        w = realtime_run(a.seconds, spin)
        print(_fmt("bare", b))
        print(_fmt("worker", w) + f"  job {w['outcome']} in {w['duration_s']} s")
        ratio = w["lateness_us"]["p99"] / b["lateness_us"]["p99"] if b["lateness_us"]["p99"] else float("nan")
        print(f"ratio worker/bare lateness p99: {ratio:.2f}")


if __name__ == "__main__":
    main()
