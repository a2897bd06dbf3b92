"""Benchmark of the feed plan: `python tests/bench/planner.py [--seeds N] [--jobs K] [--before DIR] [--no-jerk] [--no-topp3]`.

A seeded corpus of random jobs (tests/experiments.py `random_job`: lines, arcs, NURBS at feeds up
to the maximum) on every demo printer, and the paper's experiments. Per job: the motion time now,
the time of the code in DIR (default: the main checkout, run in a subprocess with its own modules,
side by side), the TOPP-RA bound of the same path (tests/experiments.py `topp_bound`: joint speed
and acceleration, each move's programmed feed, the tool's acceleration per axis; no jerk, so no
jerk-limited run reaches it) and both ratios, copp-py's jerk-limited time-optimal timing of the
same path (tests/experiments.py `topp3_time`: those constraints and the path's jerk; a timing a
jerk-limited planner can reach, not a bound) and the run's time against it, violations and limiter
pulses. Then: planning time, the dry run's speed (motion seconds per wall second) and CPU per step,
median. TOPP3 takes about a second of CPU per job: --no-topp3 leaves it out.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from experiments import paper_experiments, planned_run, random_job, topp3_time, topp_bound  # noqa: E402

from printserver.config import PrinterConfig, demo_printer, demo_printers  # noqa: E402
from printserver.jobdoc import JobError, parse_job  # noqa: E402
from printserver.motion.run_state import RunOutcome  # noqa: E402

MAX_T = 60.0

# Runs in the other checkout with its own modules, under either API it has had.
_BEFORE = (
    r"""
import json, sys
sys.path.insert(0, ".")
from printserver.config import demo_printer
from printserver.jobdoc import parse_job
from printserver.motion.job_run import JobRun
try:  # since the feed plan: JobRun(plan_job(...), driver)
    from printserver.motion.feed_plan import plan_job
    from printserver.drivers.registry import make_driver
except ImportError:
    plan_job = None
for line in sys.stdin:
    name, doc = json.loads(line)
    p, job = demo_printer(name), parse_job(doc)
    if plan_job is None:
        r = JobRun(p, job)
    else:
        d = make_driver(p)
        r = JobRun(plan_job(p, job, d), d)
    while r.outcome.value == "running":
        r.step()
        if r.t >= %r:
            r.halt("did not finish")
    rep = r.report()
    print(json.dumps([rep["duration_s"], sum(rep["violations"].values()), rep["limiter"]["pulses"]]), flush=True)
"""
    % MAX_T
)


def corpus(seeds: int, jobs: int) -> list[tuple[str, dict]]:
    out = []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        for printer in demo_printers():
            for _ in range(jobs):
                out.append((printer.name, random_job(printer, rng)))
    return out


def without_jerk(printer: PrinterConfig) -> PrinterConfig:
    """The printer with a jerk limit so high that it does not bind: what the jerk costs."""
    d = printer.model_dump()
    d["cartesian"]["jerk"] = 1e9
    return PrinterConfig.model_validate(d)


def run_now(name: str, doc: dict, jerk: bool = True):
    p = demo_printer(name) if jerk else without_jerk(demo_printer(name))
    t0 = time.perf_counter()
    r = planned_run(p, parse_job(doc))
    plan_t = time.perf_counter() - t0
    c0 = time.process_time()
    while r.outcome is RunOutcome.RUNNING:
        r.step()
        if r.t >= MAX_T:
            break
    cpu = time.process_time() - c0
    return r, plan_t, cpu


def before(cases: list[tuple[str, dict]], where: Path) -> list[list[float]]:
    py = where / ".venv" / "bin" / "python"
    proc = subprocess.run(
        [str(py if py.exists() else sys.executable), "-c", _BEFORE],
        cwd=where,
        input="".join(json.dumps(c) + "\n" for c in cases),
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(where), "PATH": "/usr/bin:/bin"},
    )
    if proc.returncode != 0:
        raise SystemExit(f"the run in {where} failed:\n{proc.stderr[-2000:]}")
    return [json.loads(x) for x in proc.stdout.splitlines()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=5, help="random jobs per printer and seed")
    ap.add_argument("--before", type=Path, default=Path("/work/main"), help="checkout to compare with")
    ap.add_argument(
        "--no-jerk", action="store_true", help="also run each job with the tool's jerk out of the way, for its cost"
    )
    ap.add_argument("--no-topp3", action="store_true", help="leave out copp-py's jerk-limited TOPP3 (slow)")
    args = ap.parse_args()
    cases: list[tuple[str, dict]] = []
    for exp in paper_experiments():
        if exp.printer.model_dump() == demo_printer(exp.printer.name).model_dump():
            cases.append((exp.printer.name, exp.job.model_dump(exclude_none=True)))
    for name, doc in corpus(args.seeds, args.jobs):
        try:
            planned_run(demo_printer(name), parse_job(doc))
        except JobError:
            continue
        cases.append((name, doc))
    old = before(cases, args.before)
    print(
        f"{'job':14s} | {'now s':>7s} | {'before s':>8s} | {'TOPP-RA s':>9s} | ratio now | before | "
        f"{'TOPP3 s':>7s} | now/TOPP3 | viol now/before | pulses now/before | plan ms | outcome"
    )
    ratios, ratios_old, ratios_ceiling, ratios_jerk, ratios_free, floors = [], [], [], [], [], []
    to_topp3, topp3_ratios = [], []
    viol, steps_cpu, motion, wall, peak_acc = 0, [], 0.0, 0.0, 0.0
    for k, ((name, doc), (t_old, v_old, p_old)) in enumerate(zip(cases, old)):
        w0 = time.perf_counter()
        r, plan_t, cpu = run_now(name, doc)
        wall += time.perf_counter() - w0
        rep = r.report()
        motion += rep["duration_s"]
        nv = sum(rep["violations"].values())
        viol += nv > 0
        peak_acc = max(peak_acc, *(j["peak_acceleration"] / j["acceleration"] for j in rep["joints"]))
        steps_cpu.append(cpu / max(1, rep["steps"]))
        bound = topp_bound(r, r.profile.state.s)
        ceiling = topp_bound(r, r.profile.state.s, programmed=False)
        with_jerk = topp_bound(r, r.profile.state.s, jerk=True)
        done = r.outcome is not RunOutcome.RUNNING
        t3 = None if args.no_topp3 or not done else topp3_time(r, r.profile.state.s)
        ratio = rep["duration_s"] / bound if bound > 0 and done else float("nan")
        ratio_old = t_old / bound if bound > 0 else float("nan")
        if ratio == ratio:
            ratios.append(ratio)
            ratios_old.append(ratio_old)
            ratios_ceiling.append(rep["duration_s"] / ceiling)
            ratios_jerk.append(rep["duration_s"] / with_jerk)
            floors.append(with_jerk / bound)
            if t3:
                to_topp3.append(rep["duration_s"] / t3)
                topp3_ratios.append(t3 / bound)
            if args.no_jerk:
                free, _, _ = run_now(name, doc, jerk=False)
                ratios_free.append(free.t / bound)
        print(
            f"{name[:9]}-{k:<4d} | {rep['duration_s']:7.3f} | {t_old:8.3f} | {bound:9.3f} | {ratio:9.3f} | "
            f"{ratio_old:6.3f} | {t3 or float('nan'):7.3f} | {rep['duration_s'] / t3 if t3 else float('nan'):9.3f} | "
            f"{nv:5d} / {v_old:<5d} | {rep['limiter']['pulses']:6d} / {p_old:<6d} | "
            f"{plan_t * 1e3:7.1f} | {rep['outcome']} {rep['stop_reason'] or ''}"
        )
    print()
    print(
        f"jobs {len(ratios)}; ratio to TOPP-RA now: median {statistics.median(ratios):.3f}, worst {max(ratios):.3f}; "
        f"before: median {statistics.median(ratios_old):.3f}, worst {max(ratios_old):.3f}"
    )
    print(
        f"against every move at feed_max (the plan's ceiling, not a bound of a run that keeps the "
        f"programmed feeds): median {statistics.median(ratios_ceiling):.3f}, worst {max(ratios_ceiling):.3f}"
    )
    print(
        f"against the larger per stretch of that bound and ruckig's rest-to-rest time with the tool's "
        f"jerk (a bound of jerk-limited runs): median {statistics.median(ratios_jerk):.3f}, "
        f"worst {max(ratios_jerk):.3f}"
    )
    # What no jerk-limited run can beat, against the jerk-free bound the targets are set on: a
    # target below it on a job cannot be met there by any planner with the tool's jerk.
    print(
        f"that jerk-limited bound itself against TOPP-RA: median {statistics.median(floors):.3f}, "
        f"worst {max(floors):.3f}; above 1.10 on {sum(f > 1.10 for f in floors)} of {len(floors)} jobs"
    )
    if to_topp3:
        # A planner that knew the jerk limit exactly would reach TOPP3's timing, not TOPP-RA's.
        print(
            f"copp-py's jerk-limited TOPP3 of the same paths against TOPP-RA: median "
            f"{statistics.median(topp3_ratios):.3f}, worst {max(topp3_ratios):.3f}; the runs against TOPP3: "
            f"median {statistics.median(to_topp3):.3f}, worst {max(to_topp3):.3f} "
            f"({len(to_topp3)} of {len(ratios)} jobs solved)"
        )
    if ratios_free:
        print(
            f"the same jobs with the tool's jerk at 1e9 (what is left without the jerk limit): "
            f"median {statistics.median(ratios_free):.3f}, worst {max(ratios_free):.3f}"
        )
    print(f"jobs with a violation now: {viol}; highest joint acceleration: {peak_acc:.3f} of its limit")
    print(
        f"dry run (JobRun alone, planning included): {motion / wall:.1f} motion s per wall s; "
        f"CPU per step median {statistics.median(steps_cpu) * 1e6:.1f} us"
    )


if __name__ == "__main__":
    main()
