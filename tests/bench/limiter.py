"""Benchmark of the predictive joint motion limiter: `python tests/bench/limiter.py`.

For each of the paper's experiments (tests/experiments.py) and both limiter modes: the traversal
time, the time-optimal lower bound of TOPP-RA for the same geometric path (rest to rest between
the path's stop points; joint speed and acceleration limits plus the TCF feed as a cap on ds/dt and
the TCF acceleration as a cap on each of x, y, z, a relaxation; no jerk limit, so a lower bound),
their ratio and the violation counts; and the floor that the jerk limit alone costs: the S-curve
with the limiter off and the joint limits lifted, against TOPP-RA for the same lifted limits (so
only the TCF caps remain). Then the cost of one full pipeline step on each
demo printer (median and p99, microseconds).
"""

from __future__ import annotations

import logging
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


from experiments import Experiment, paper_experiments, planned_run, topp_bound, with_limiter  # noqa: E402

from printserver.config import PrinterConfig, demo_printer  # noqa: E402
from printserver.jobdoc import parse_job  # noqa: E402
from printserver.motion.job_run import JobRun  # noqa: E402
from printserver.motion.run_state import RunOutcome, StopKind, StopReason  # noqa: E402

logging.getLogger("toppra").setLevel(logging.ERROR)
MAX_T = 60.0  # s of motion after which a run counts as not finishing


def run(printer: PrinterConfig, job, *, limiter: bool = True) -> JobRun:
    r = planned_run(printer, job, limiter=limiter)
    while r.outcome is RunOutcome.RUNNING:
        r.step()
        if r.t >= MAX_T:
            r.halt(StopReason(StopKind.HALTED, "did not finish"))
    return r


def lifted(printer: PrinterConfig) -> PrinterConfig:
    d = printer.model_dump()
    for j in d["joints"]:
        j["velocity"] *= 1e4
        j["acceleration"] *= 1e4
        j["lower"] = j["upper"] = None
    d["limiter"]["enabled"] = False
    return PrinterConfig.model_validate(d)


def truncated(exp: Experiment, r: JobRun, s_end: float):
    """The job cut where the run stopped (only single-line jobs are ever cut in these experiments)."""
    if s_end >= r.path.length_d - 1e-6:
        return exp.job
    doc = exp.job.model_dump(exclude_none=True)
    doc["moves"] = [{"type": "line", "to": [float(x) for x in r.path.position(s_end)]}]
    return parse_job(doc)


def experiments_table() -> None:
    print(
        "experiment                      | mode        | time s | TOPP-RA s | ratio | jerk floor s (ratio) | "
        "violations p/v/a | outcome"
    )
    for exp in paper_experiments():
        base = run(exp.printer, exp.job)
        s_end = base.profile.state.s
        bound = topp_bound(base, s_end)
        floor = run(lifted(exp.printer), truncated(exp, base, s_end), limiter=False)
        floor_bound = topp_bound(floor, floor.profile.state.s)
        for mode in ("predictive", "paper"):
            r = base if mode == "predictive" else run(with_limiter(exp.printer, mode="paper"), exp.job)
            rep = r.report()
            v = rep["violations"]
            done = r.profile.state.s >= s_end - 0.5
            t = rep["duration_s"]
            ratio = f"{t / bound:5.2f}" if done else "  -  "
            print(
                f"{exp.name:31s} | {mode:11s} | {t:6.3f} | {bound:9.4f} | {ratio} | "
                f"{floor.t:6.3f} ({floor.t / floor_bound:4.2f})        | {v['position']}/{v['velocity']}/{v['acceleration']:<10} | "
                f"{rep['outcome']} {rep['stop_reason'] or ''}"
            )
        nolim = run(exp.printer, exp.job, limiter=False).report()
        v = nolim["violations"]
        print(
            f"{'':31s} | {'off':11s} | {nolim['duration_s']:6.3f} | {'':9s} |       | {'':20s} | "
            f"{v['position']}/{v['velocity']}/{v['acceleration']:<10} | {nolim['outcome']}"
        )


TIMING_JOBS = {
    "cartesian": {
        "name": "t",
        "feed": 300.0,
        "moves": [
            {"type": "arc", "to": [50.0, 0.0, 0.0], "center": [0.0, 0.0, 0.0], "turns": 3},
            {"type": "line", "to": [50.0, 50.0, 20.0]},
        ],
        "start": {"joints": [50.0, 0.0, 0.0]},
    },
    "two-link": None,
    "xyzac": None,
    "ur5": {
        "name": "t",
        "feed": 250.0,
        "moves": [
            {
                "type": "nurbs",
                "degree": 3,
                "points": [
                    [-110.0, -491.0, 487.0],
                    [-60.0, -450.0, 450.0],
                    [0.0, -520.0, 420.0],
                    [60.0, -450.0, 480.0],
                    [100.0, -500.0, 500.0],
                ],
            }
        ],
    },
}


def timing() -> None:
    print()
    print("full JobRun.step() per demo printer (path + S-curve + IK + limiter + report): us per step")
    for name, doc in TIMING_JOBS.items():
        exps = {e.printer.name: e for e in paper_experiments()}
        if doc is None:
            exp = exps[name]
            printer, job = exp.printer, exp.job
        else:
            printer = demo_printer(name)
            if name == "ur5":
                from printserver.drivers.registry import make_driver

                pose = make_driver(printer).forward(printer.printer.home)
                doc["moves"][0]["points"][0] = [float(x) for x in pose.xyz]
            job = parse_job(doc)
        for lim in (True, False):
            r = planned_run(printer, job, limiter=lim)
            ts = []
            while r.outcome is RunOutcome.RUNNING and len(ts) < 20000:
                t0 = time.perf_counter()
                r.step()
                ts.append(time.perf_counter() - t0)
            ts.sort()
            med = statistics.median(ts) * 1e6
            p99 = ts[int(0.99 * (len(ts) - 1))] * 1e6
            print(
                f"  {name:10s} limiter {'on ' if lim else 'off'}: median {med:6.1f}  p99 {p99:6.1f}  "
                f"({len(ts)} steps, {r.report()['outcome']}, violations {r.report()['violations']})"
            )


def toppra_check() -> None:
    """paper-notes: two-link line (400,-250)->(400,250), 4 rad/s, 40 rad/s^2, no TCF cap: 0.4264 s."""
    p = demo_printer("two-link")
    d = p.model_dump()
    d["cartesian"]["feed_max"] = 1e5
    d["cartesian"]["accel"] = 1e7
    p = PrinterConfig.model_validate(d)
    from printserver.drivers.registry import make_driver
    from printserver.motion.pose import Pose

    q = make_driver(p).inverse(Pose(np.array([400.0, -250.0, 0.0])), np.array([0.0, 90.0]))
    job = parse_job(
        {
            "name": "l",
            "feed": 1e5,
            "start": {"joints": [float(x) for x in q]},
            "moves": [{"type": "line", "to": [400.0, 250.0, 0.0]}],
        }
    )
    r = planned_run(p, job, limiter=False)
    print(
        f"TOPP-RA setup check: two-link line (400,-250)->(400,250): {topp_bound(r, r.path.length_d):.4f} s "
        f"(paper-notes: 0.4264 s)"
    )


def corpus(n_seeds: int, jobs_per_printer: int = 20) -> None:
    """Experiment 4 at scale: seeds 0..n_seeds-1 of the random corpus, violations per printer."""
    from experiments import random_job

    from printserver.config import demo_printers
    from printserver.jobdoc import JobError

    print()
    print(f"random corpus: {n_seeds} seeds x {jobs_per_printer} jobs per printer")
    stats: dict[str, dict[str, int]] = {}
    for seed in range(n_seeds):
        rng = np.random.default_rng(seed)
        for printer in demo_printers():
            st = stats.setdefault(printer.name, {"jobs": 0, "refused": 0, "stopped": 0, "violating": 0, "steps": 0})
            for k in range(jobs_per_printer):
                doc = random_job(printer, rng)
                try:
                    r = run(printer, parse_job(doc))
                except JobError:
                    st["refused"] += 1
                    continue
                rep = r.report()
                st["jobs"] += 1
                st["stopped"] += r.outcome is RunOutcome.STOPPED
                st["steps"] += rep["steps"]
                if any(rep["violations"].values()):
                    st["violating"] += 1
                    print(f"  VIOLATION {printer.name} seed {seed} job {k}: {rep['violations']} {rep['stop_reason']}")
    for name, st in stats.items():
        print(
            f"  {name:10s} jobs run {st['jobs']:5d}  refused {st['refused']:4d}  stopped {st['stopped']:4d}  "
            f"violating {st['violating']:3d}  steps {st['steps']}"
        )


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=0, help="also run the random corpus over this many seeds")
    ap.add_argument("--jobs", type=int, default=20, help="random jobs per printer and seed")
    ap.add_argument("--corpus-only", action="store_true", help="skip the experiments and the timing")
    args = ap.parse_args()
    if not args.corpus_only:
        toppra_check()
        experiments_table()
        timing()
    if args.seeds > 0:
        corpus(args.seeds, args.jobs)
