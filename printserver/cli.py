"""`printserver`: the command line of contract section 3 (serve, simulate).

`printserver simulate` dry-runs a job (the library printserver.simulate) and reports: exit status
0 when the job completed, 3 when the motion was stopped (a limit, a fault), 2 when the job was
refused (bad JSON, a bad document, an unreachable target, a bad printer file), with a message on
stderr naming where and why. `--trace` writes one CSV row per step, `--plot` draws what the
paper's figures show, `--json` prints the report as the last line, `--inject KIND[:JOINT]@SECONDS`
injects bus faults. `--realtime` runs the job through a real worker process at real speed instead,
and adds the loop's `timing` to the report.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gcode import SUFFIXES as GCODE_SUFFIXES
from printserver.config import ConfigError, PrinterConfig, load_printer
from printserver.jobdoc import JobError, parse_job

if TYPE_CHECKING:
    from printserver.simulate import Recorder

EXIT_COMPLETED = 0
EXIT_REFUSED = 2
EXIT_STOPPED = 3


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="printserver", description="Part Printer print server")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("serve", help="run the spooler and one worker process per printer")
    s.add_argument(
        "--printer",
        action="append",
        default=[],
        metavar="FILE",
        help="printer TOML (repeatable); without it the built-in demo printers are served",
    )
    s.add_argument("--host", default=None, help="bind address (default 127.0.0.1 without tokens)")
    s.add_argument("--port", type=int, default=8600)
    s.add_argument("--data", default="spool", metavar="DIR", help="folder of the spool database")
    s.add_argument(
        "--default-printer",
        default=None,
        metavar="NAME",
        help="where a job without a printer field goes (default: the one printer, if only one)",
    )
    s.add_argument(
        "--mqtt",
        default=None,
        metavar="mqtt://HOST:PORT",
        help="join the fleet on this MQTT broker (mqtts:// for TLS; credentials from "
        "PRINTSERVER_MQTT_USER and PRINTSERVER_MQTT_PASSWORD)",
    )
    s.add_argument(
        "--site",
        default=None,
        metavar="NAME",
        help="this server's name in the fleet (default: the host name); unique per broker",
    )

    m = sub.add_parser("simulate", help="dry-run a job through the whole motion pipeline")
    m.add_argument(
        "job",
        metavar="JOB.json|FILE.ngc",
        help="a job document, or a G-code program (converted for --printer first)",
    )
    m.add_argument(
        "--printer",
        default=None,
        metavar="FILE_OR_NAME",
        help="printer TOML or demo printer name; wins over the job's printer field",
    )
    m.add_argument("--no-limiter", action="store_true", help="run without the joint motion limiter")
    m.add_argument("--trace", default=None, metavar="OUT.csv", help="write one CSV row per step")
    m.add_argument("--json", action="store_true", help="print the report as one JSON line, last")
    m.add_argument("--plot", default=None, metavar="OUT.png", help="draw the paper's figures")
    m.add_argument("--realtime", action="store_true", help="run through a real-time worker process at real speed")
    m.add_argument(
        "--inject",
        action="append",
        default=[],
        metavar="KIND[:JOINT]@SECONDS",
        help="inject a bus fault: frame-loss, wkc, drive-fault, following-error",
    )
    b = sub.add_parser("backup", help="copy the spool database, online, to DEST (SQLite's backup API)")
    b.add_argument("dest", metavar="DEST", help="the copy's file (a new file; an existing one is refused)")
    b.add_argument("--data", default="spool", metavar="DIR", help="folder of the spool database")
    return p


def backup(args) -> int:
    """A consistent copy of the spool while the server runs: restore by stopping the server and
    putting the copy in place of DIR/spool.db."""
    from printserver.store import Store, StoreError

    src = Path(args.data) / "spool.db"
    if not src.is_file():
        print(f"printserver backup: {src}: no spool database there", file=sys.stderr)
        return EXIT_REFUSED
    try:
        Store.backup(src, Path(args.dest))
    except StoreError as e:
        print(f"printserver backup: {e}", file=sys.stderr)
        return EXIT_REFUSED
    print(f"printserver backup: {src} copied to {args.dest}", file=sys.stderr)
    return EXIT_COMPLETED


def plot(rec: Recorder, printer: PrinterConfig, path: str | Path, title: str) -> None:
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
    """--realtime: the run goes through a real-time worker process (and its bus)."""
    # Imported here: a dry run never pays for multiprocessing and the supervisor.
    from printserver.worker.protocol import JobOutcome
    from printserver.worker.realtime import RealtimeRunError, run_realtime
    from printserver.worker.supervisor import WorkerStartError

    if args.trace is not None or getattr(args, "plot", None):
        return _refuse("--trace and --plot need every step, which only the dry run keeps; drop --realtime")
    try:
        ended = run_realtime(printer, document, limiter=False if args.no_limiter else None, inject=tuple(args.inject))
    except WorkerStartError as e:
        return _refuse(str(e))
    except RealtimeRunError as e:
        print(f"printserver simulate: {e}", file=sys.stderr)
        return 1
    if ended.outcome is JobOutcome.ABORTED:
        return _refuse(f"{args.job}: {ended.reason}")
    report = ended.report
    _warn_late_faults(args.inject, report)
    _print_report(report, args.json)
    return EXIT_COMPLETED if report.get("completed") else EXIT_STOPPED


def _warn_late_faults(inject: list[str], report: dict[str, Any]) -> None:
    """A fault timed after the motion's end was never injected: a run that shows none could
    otherwise pass for a bus that rode it out."""
    from printserver.drivers.bus.faults import parse_fault_spec

    end_t = report.get("duration_s", 0.0)
    for text in inject:
        at_t = parse_fault_spec(text).at_t
        if at_t > end_t:
            print(
                f"printserver simulate: warning: --inject {text}: {at_t:g} s is after the motion ended "
                f"({end_t:.3f} s); it was not injected",
                file=sys.stderr,
            )


def _print_report(report: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(report, allow_nan=False))
        return
    state = "completed" if report["completed"] else f"stopped: {report['stop_reason']}"
    print(
        f"{state} in {report['duration_s']:.3f} s over {report['distance_mm']:.1f} mm; "
        f"violations {report['violations']}; limiter pulses {report['limiter']['pulses']}"
    )
    for j in report["joints"]:
        print(
            f"  {j['name']}: [{j['min']:.3f}, {j['max']:.3f}] peak v {j['peak_velocity']:.2f} "
            f"(limit {j['velocity']}), peak a {j['peak_acceleration']:.1f} (limit {j['acceleration']})"
        )


def simulate(args: argparse.Namespace) -> int:
    """`printserver simulate JOB.json|FILE.ngc [--printer P] [--no-limiter] [--trace CSV] [--plot PNG] [--json]`."""
    try:
        raw = Path(args.job).read_bytes()
    except OSError as e:
        return _refuse(f"{args.job}: cannot read: {e.strerror}")
    if Path(args.job).suffix.lower() in GCODE_SUFFIXES:
        return _simulate_gcode(args, raw)
    try:
        document = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        return _refuse(f"{args.job}: not valid JSON: {e}")
    return _simulate_document(args, document)


def _simulate_gcode(args: argparse.Namespace, raw: bytes) -> int:
    """A G-code program is converted for the printer first (G0 at its feed_max; A/C words become
    tool axes on an xyzac printer), its diagnostics on stderr, then dry-run like a document."""
    from gcode import GcodeError, Severity, convert

    if args.printer is None:
        return _refuse(f"{args.job}: a G-code program names no printer: give --printer FILE_OR_NAME")
    try:
        printer = load_printer(args.printer)
    except ConfigError as e:
        return _refuse(str(e))
    try:
        result = convert(
            raw.decode("utf-8", errors="replace"),
            name=Path(args.job).stem,
            printer=printer.name,
            feed_max=printer.cartesian.feed_max,
            rotary=printer.printer.driver == "xyzac",
            tolerance=printer.gcode.tolerance,
            accel_a=printer.cartesian.accel,
            jerk_j=printer.cartesian.jerk,
        )
    except (GcodeError, ValueError) as e:
        return _refuse(f"{args.job}: {e}")
    for d in result.diagnostics:
        if d.severity is not Severity.INFO:
            print(f"{args.job}:{d}", file=sys.stderr)
    if not result.job["moves"]:
        return _refuse(f"{args.job}: the program has no moves")
    return _simulate_document(args, result.job)


def _simulate_document(args: argparse.Namespace, document: Any) -> int:
    name = args.printer
    if name is None and isinstance(document, dict) and isinstance(document.get("printer"), str):
        name = document["printer"]
    if name is None:
        return _refuse(f'{args.job}: no printer: give --printer FILE_OR_NAME or a "printer" field in the job')
    try:
        printer = load_printer(name)
    except ConfigError as e:
        return _refuse(str(e))
    try:
        job = parse_job(document, max_moves=printer.spool.max_moves)
    except JobError as e:
        return _refuse(f"{args.job}: {e}")
    inject = tuple(getattr(args, "inject", None) or ())
    if inject:
        from printserver.drivers.bus.faults import FaultInjector, FaultSpecError

        try:
            FaultInjector(list(inject)).bind([j.name for j in printer.joints], printer.step_t)
        except FaultSpecError as e:
            return _refuse(f"--inject: {e}")
    if getattr(args, "realtime", False):
        return _worker_simulate(args, printer, document)
    # Imported here: `printserver serve` (and every process it spawns) never loads the motion pipeline.
    from printserver.simulate import Recorder, run_job

    want_rows = args.trace is not None or getattr(args, "plot", None) is not None
    rec = Recorder([j.name for j in printer.joints]) if want_rows else None
    try:
        end = run_job(printer, job, limiter=False if args.no_limiter else None, recorder=rec, inject=inject)
    except JobError as e:
        return _refuse(f"{args.job}: {e}")
    except ConfigError as e:
        return _refuse(str(e))
    report = end.report
    if rec is not None and args.trace is not None:
        rec.write_csv(args.trace)
    if rec is not None and getattr(args, "plot", None):
        mode = "no limiter" if args.no_limiter else f"limiter {report['limiter']['mode']}"
        plot(rec, printer, args.plot, f"{job.name} on {printer.name} ({mode})")
    for v in (report["duration_s"], report["distance_mm"]):
        if not math.isfinite(v):
            raise RuntimeError(f"the dry run produced a non-finite figure: {report}")
    _warn_late_faults(list(inject), report)
    _print_report(report, args.json)
    return EXIT_COMPLETED if report["completed"] else EXIT_STOPPED


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "simulate":
        return simulate(args)
    if args.command == "backup":
        return backup(args)
    from printserver.api.serve import run_cli as serve_cli

    return serve_cli(args)


if __name__ == "__main__":
    sys.exit(main())
