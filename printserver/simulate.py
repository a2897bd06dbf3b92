"""`printserver simulate`: the dry run of contract section 3.

The whole motion pipeline (printserver.motion.job_run) runs as fast as it can, with no real-time
pacing, and reports: exit status 0 when the job completed, 3 when the motion was stopped (a limit,
a fault), 2 when the job was refused (bad JSON, a bad document, an unreachable target, a bad
printer file), with a message on stderr naming where and why. `--trace` writes one CSV row per
step, `--plot` draws what the paper's figures show, `--json` prints the report as the last line.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path
from typing import Any

from printserver.config import ConfigError, PrinterConfig, load_printer
from printserver.jobdoc import JobDoc, JobError, parse_job
from printserver.motion.job_run import JobRun, RunOutcome

EXIT_COMPLETED = 0
EXIT_REFUSED = 2
EXIT_STOPPED = 3


class _Recorder:
    """Per-step columns for the trace and the plot (kept only when one of them is asked for)."""

    def __init__(self, names: list[str]):
        self.names = names
        self.t: list[float] = []
        self.s: list[float] = []
        self.speed: list[float] = []
        self.set_speed: list[float] = []
        self.override: list[float] = []
        self.q: list[list[float]] = []

    def add(self, smp) -> None:
        self.t.append(smp.t)
        self.s.append(smp.s)
        self.speed.append(smp.speed)
        self.set_speed.append(smp.set_speed)
        self.override.append(smp.override_operator * smp.override_limiter)
        self.q.append(smp.joints.tolist())

    def write_csv(self, path: str | Path) -> None:
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t", "s", "speed", "override", *self.names])
            for k in range(len(self.t)):
                w.writerow([f"{self.t[k]:.6f}", f"{self.s[k]:.6f}", f"{self.speed[k]:.6f}",
                            f"{self.override[k]:.6f}", *(f"{x:.6f}" for x in self.q[k])])


def run_job(printer: PrinterConfig, job: JobDoc, *, limiter: bool | None = None,
            recorder: _Recorder | None = None, max_time_s: float | None = None) -> JobRun:
    """Run a parsed job to its end (JobError propagates when it is refused)."""
    run = JobRun(printer, job, limiter=limiter)
    limit = max_time_s
    while run.outcome is RunOutcome.RUNNING:
        smp = run.step()
        if recorder is not None:
            recorder.add(smp)
        if limit is not None and run.t >= limit:
            run.halt(f"dry run exceeded {limit:g} s")
    return run


def dry_run(printer: PrinterConfig, job: JobDoc, *, limiter: bool | None = None,
            trace_path: str | Path | None = None) -> dict[str, Any]:
    """The simulate report of one job (the spooler's validate route); JobError when refused."""
    rec = _Recorder([j.name for j in printer.joints]) if trace_path is not None else None
    run = run_job(printer, job, limiter=limiter, recorder=rec)
    if rec is not None:
        rec.write_csv(trace_path)
    return run.report()


def plot(rec: _Recorder, printer: PrinterConfig, path: str | Path, title: str) -> None:
    """TCF set and actual speed; joint speeds and accelerations against their limits; positions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    t = np.asarray(rec.t)
    q = np.asarray(rec.q).reshape(len(t), len(rec.names))
    ts = printer.step_t
    q_prev = np.vstack([q[:1], q[:-1]])
    qd = (q - q_prev) / ts
    qdd = np.vstack([qd[:1] * 0.0, np.diff(qd, axis=0)]) / ts
    fig, ax = plt.subplots(4, 1, figsize=(10, 12), sharex=True)
    ax[0].plot(t, rec.set_speed, label="set speed", lw=0.8, color="tab:orange")
    ax[0].plot(t, rec.speed, label="TCF speed", lw=1.2, color="tab:blue")
    ax[0].set_ylabel("mm/s")
    ax[0].set_title(title)
    for k, j in enumerate(printer.joints):
        c = f"C{k}"
        ax[1].plot(t, qd[:, k], color=c, lw=0.8, label=j.name)
        ax[1].axhline(j.velocity, color=c, ls="--", lw=0.6)
        ax[1].axhline(-j.velocity, color=c, ls="--", lw=0.6)
        ax[2].plot(t, qdd[:, k], color=c, lw=0.6, label=j.name)
        ax[2].axhline(j.acceleration, color=c, ls="--", lw=0.6)
        ax[2].axhline(-j.acceleration, color=c, ls="--", lw=0.6)
        ax[3].plot(t, q[:, k], color=c, lw=1.0, label=j.name)
        if j.limited:
            ax[3].axhline(j.lower, color=c, ls="--", lw=0.6)
            ax[3].axhline(j.upper, color=c, ls="--", lw=0.6)
    ax[1].set_ylabel("joint speed (deg|mm)/s")
    ax[2].set_ylabel("joint accel (deg|mm)/s^2")
    ax[3].set_ylabel("joint position (deg|mm)")
    ax[3].set_xlabel("t (s)")
    for a in ax:
        a.legend(loc="upper right", fontsize=7)
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _refuse(msg: str) -> int:
    print(f"printserver simulate: refused: {msg}", file=sys.stderr)
    return EXIT_REFUSED


def _worker_simulate(args, printer: PrinterConfig, document: dict[str, Any]) -> int:
    """--realtime / --inject: the run goes through the worker process (and its bus).

    This is the seam for the worker engineer: it uses printserver.worker.realtime when that module
    is present, and refuses clearly while it is not.
    """
    try:
        from printserver.worker.realtime import run_realtime
    except ImportError:
        return _refuse("--realtime and --inject are not available yet in this build "
                       "(the real-time worker is not installed)")
    ended = run_realtime(printer, document, limiter=not args.no_limiter, inject=tuple(args.inject))
    report = ended.report
    _print_report(report, args.json)
    return EXIT_COMPLETED if report.get("completed") else EXIT_STOPPED


def _print_report(report: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(report, allow_nan=False))
        return
    state = "completed" if report["completed"] else f"stopped: {report['stop_reason']}"
    print(f"{state} in {report['duration_s']:.3f} s over {report['distance_mm']:.1f} mm; "
          f"violations {report['violations']}; limiter pulses {report['limiter']['pulses']}")
    for j in report["joints"]:
        print(f"  {j['name']}: [{j['min']:.3f}, {j['max']:.3f}] peak v {j['peak_velocity']:.2f} "
              f"(limit {j['velocity']}), peak a {j['peak_acceleration']:.1f} (limit {j['acceleration']})")


def run_cli(args) -> int:
    """`printserver simulate JOB.json [--printer P] [--no-limiter] [--trace CSV] [--plot PNG] [--json]`."""
    try:
        raw = Path(args.job).read_bytes()
    except OSError as e:
        return _refuse(f"{args.job}: cannot read: {e.strerror}")
    try:
        document = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        return _refuse(f"{args.job}: not valid JSON: {e}")
    name = args.printer
    if name is None and isinstance(document, dict) and isinstance(document.get("printer"), str):
        name = document["printer"]
    if name is None:
        return _refuse(f"{args.job}: no printer: give --printer FILE_OR_NAME or a \"printer\" field in the job")
    try:
        printer = load_printer(name)
    except ConfigError as e:
        return _refuse(str(e))
    try:
        job = parse_job(document, max_moves=printer.spool.max_moves)
    except JobError as e:
        return _refuse(f"{args.job}: {e}")
    if getattr(args, "realtime", False) or getattr(args, "inject", None):
        return _worker_simulate(args, printer, document)
    want_rows = args.trace is not None or getattr(args, "plot", None) is not None
    rec = _Recorder([j.name for j in printer.joints]) if want_rows else None
    try:
        run = run_job(printer, job, limiter=False if args.no_limiter else None, recorder=rec)
    except JobError as e:
        return _refuse(f"{args.job}: {e}")
    except ConfigError as e:
        return _refuse(str(e))
    report = run.report()
    if rec is not None and args.trace is not None:
        rec.write_csv(args.trace)
    if rec is not None and getattr(args, "plot", None):
        mode = "no limiter" if args.no_limiter else f"limiter {report['limiter']['mode']}"
        plot(rec, printer, args.plot, f"{job.name} on {printer.name} ({mode})")
    for v in (report["duration_s"], report["distance_mm"]):
        if not math.isfinite(v):
            raise RuntimeError(f"the dry run produced a non-finite figure: {report}")
    _print_report(report, args.json)
    return EXIT_COMPLETED if report["completed"] else EXIT_STOPPED
