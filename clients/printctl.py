"""`printctl`: the print server from the shell (contract section 3).

    printctl submit JOB.json|FILE.ngc [--printer P] [--wait]    printctl list [--state S] [--printer P]
    printctl status ID      printctl cancel|hold|release|pause|resume ID      printctl watch ID
    printctl override PRINTER FRACTION      printctl gcode FILE.ngc [-o JOB.json]
    printctl validate JOB.json|FILE.ngc     printctl printers      printctl printer NAME [pause|resume|estop]
    printctl delete ID      printctl history [ID] [--printer P]      printctl queue [PRINTER]
    printctl --broker mqtt://HOST fleet      printctl --broker mqtt://HOST submit FILE --pool POOL [--wait]

The server is `--server URL`, else `PRINTSERVER_URL`, else http://127.0.0.1:8600; the token is
`--token`, else `PRINTSERVER_TOKEN`. `--json` prints one JSON document (the job, the list, the
printer, the report) as the last line of stdout, for scripts. `fleet` and `submit --pool` go
through the MQTT broker `--broker URL`, else `PRINTSERVER_BROKER` (credentials from
PRINTSERVER_MQTT_USER and PRINTSERVER_MQTT_PASSWORD), to every server of every site. These common
options go before or after the command (`printctl --server URL gcode part.ngc -o part.json` too).

Exit status:
    0  done; for `watch` and `submit --wait`: the job completed
    1  the server cannot be reached, or answered with a server error (5xx) or an unreadable answer
    2  refused: the server said no (401, 403, 404, 409, 422: the reason is printed), or the input
       is bad (a file that cannot be read or converted: the message names the file and the line)
    3  for `watch` and `submit --wait`: the job finished without completing: canceled, aborted,
       or stopped by a limit or a fault (a job the operator paused is still watched);
       for `validate`: the dry run's motion stops before the end (as `printserver simulate`)
    4  `submit --pool`: no server with a printer in the pool took the job in time (unclaimed)
  130  interrupted (Ctrl-C); the job itself goes on
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from clients.client import Client, ClientError, Job, JobState, Printer, PrintServerError, ServerUnreachable
from clients.fleet import BrokerUnreachable, DispatchRefused, FleetClient, Unclaimed

EXIT_OK, EXIT_UNREACHABLE, EXIT_REFUSED, EXIT_NOT_COMPLETED, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
EXIT_UNCLAIMED = 4
VALUE_OPTIONS = ("--server", "--token", "--broker")  # the common options, accepted before and after the command
FLAG_OPTIONS = ("--json",)
GCODE_SUFFIXES = (".ngc", ".nc", ".gcode", ".tap", ".cnc")
BAR_WIDTH = 24
PLAIN_BAR_STEP = 0.1  # without a terminal the bar is printed as a new line every 10 %


class Refusal(Exception):
    """Input printctl will not send; the message names the file and the line."""


def build_parser() -> argparse.ArgumentParser:
    # The common options are accepted before and after the command; SUPPRESS keeps a
    # subcommand from resetting what was given before it.
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--server",
        metavar="URL",
        default=argparse.SUPPRESS,
        help="the print server (default: PRINTSERVER_URL, else http://127.0.0.1:8600)",
    )
    common.add_argument(
        "--token",
        default=argparse.SUPPRESS,
        help="bearer token for requests that change something (default: PRINTSERVER_TOKEN)",
    )
    common.add_argument(
        "--json",
        action="store_true",
        default=argparse.SUPPRESS,
        help="print one JSON document as the last line, for scripts",
    )
    common.add_argument(
        "--broker",
        metavar="mqtt://HOST:PORT",
        default=argparse.SUPPRESS,
        help="the fleet's MQTT broker, for fleet and submit --pool (default: PRINTSERVER_BROKER)",
    )

    p = argparse.ArgumentParser(
        prog="printctl",
        parents=[common],
        description="Part Printer's command line client",
        epilog=__doc__[__doc__.index("Exit status") :],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def cmd(name: str, help: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, parents=[common], help=help, description=help)

    s = cmd("submit", "queue a job document, or a G-code file converted on the fly")
    s.add_argument("file", metavar="JOB.json|FILE.ngc")
    s.add_argument("--printer", help="the printer (wins over the job's printer field)")
    s.add_argument("--wait", action="store_true", help="follow the job to its end with a progress bar")
    s.add_argument("--priority", type=int, help="1..100, higher runs first")
    s.add_argument("--hold", action="store_true", help="queue it held, until `printctl release`")
    s.add_argument(
        "--feed-max",
        type=float,
        metavar="MM_S",
        help="G-code only: speed of G0 rapids (default: the printer's feed_max, from the server)",
    )
    s.add_argument("--pool", help="send it through the broker to the first free printer of this pool")
    s.add_argument("--key", help="with --pool: the dispatch key (default: a new one); a key is queued once")
    s.add_argument(
        "--claim-timeout",
        type=float,
        default=None,
        metavar="SECONDS",
        help="with --pool: how long each of 3 tries waits for a server to take the job (default 10)",
    )

    v = cmd("validate", "check and dry-run a job without queueing it; prints the simulate report")
    v.add_argument("file", metavar="JOB.json|FILE.ngc")
    v.add_argument("--printer", help="the printer (wins over the job's printer field)")
    v.add_argument("--feed-max", type=float, metavar="MM_S", help="G-code only: speed of G0 rapids")

    ls = cmd("list", "list jobs (all, or by state and printer)")
    ls.add_argument(
        "--state",
        action="append",
        metavar="STATE",
        help=f"only jobs in this state (repeatable): {', '.join(s.value for s in JobState)}",
    )
    ls.add_argument("--printer", help="only jobs of this printer")

    for name, help in (
        ("status", "show one job"),
        ("cancel", "cancel a job that has not ended"),
        ("hold", "hold a pending job"),
        ("release", "release a held job"),
        ("pause", "pause the processing job (feed hold)"),
        ("resume", "resume a paused job"),
        ("delete", "delete an ended job from the history"),
        ("watch", "follow a job with a live progress bar until it finishes"),
    ):
        cmd(name, help).add_argument("id", metavar="ID")

    o = cmd("override", "set a printer's feed override (operator's), 0 to 2")
    o.add_argument("printer", metavar="PRINTER")
    o.add_argument("fraction", metavar="FRACTION", type=_fraction)

    h = cmd("history", "the ended jobs with outcome and duration; with ID, that job's state changes and events")
    h.add_argument("id", metavar="ID", nargs="?")
    h.add_argument("--printer", help="only jobs of this printer")
    q = cmd("queue", "the pending jobs in the order they will run, per printer")
    q.add_argument("printer", metavar="PRINTER", nargs="?")

    cmd("printers", "list the printers")
    cmd("fleet", "every printer of every site on the broker, with its state and job")
    pr = cmd("printer", "show a printer, or pause, resume or emergency-stop it")
    pr.add_argument("printer", metavar="NAME")
    pr.add_argument("action", nargs="?", choices=("pause", "resume", "estop"))

    # `gcode` is the G-code importer's own command line: its options are listed by `printctl gcode -h`.
    # Listed for the help only: `main` hands `gcode ...` to the G-code importer's command line.
    sub.add_parser("gcode", add_help=False, help="convert G-code to a job document (see printctl gcode -h)")
    return p


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= value <= 2.0:
        raise argparse.ArgumentTypeError(f"{text}: the feed override goes from 0 to 2")
    return value


def _command_index(argv: list[str]) -> int | None:
    """Where the command is in argv, past the common options given before it."""
    i = 0
    while i < len(argv):
        a = argv[i]
        if a in VALUE_OPTIONS:
            i += 2
        elif a.startswith(tuple(f"{o}=" for o in VALUE_OPTIONS)) or a in FLAG_OPTIONS:
            i += 1
        else:
            return i if not a.startswith("-") else None
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    at = _command_index(argv)
    if at is not None and argv[at] == "gcode":
        # Handed over whole, so that `printctl gcode -h` shows the importer's own options; it
        # asks no server, so the common options before it change nothing.
        from gcode import main_gcode

        return main_gcode(argv[at + 1 :])
    args = build_parser().parse_args(argv)
    as_json = getattr(args, "json", False)
    try:
        if args.command == "fleet" or getattr(args, "pool", None) is not None:
            return _over_broker(args, as_json)
        with Client(getattr(args, "server", None), getattr(args, "token", None)) as client:
            return COMMANDS[args.command](client, args, as_json)
    except (ServerUnreachable, BrokerUnreachable) as e:
        print(f"printctl: {e}", file=sys.stderr)
        return EXIT_UNREACHABLE
    except Unclaimed as e:
        print(f"printctl {args.command}: unclaimed: {e}", file=sys.stderr)
        return EXIT_UNCLAIMED
    except PrintServerError as e:
        print(f"printctl {args.command}: {_refusal_text(e, args)}", file=sys.stderr)
        return EXIT_UNREACHABLE if e.status >= 500 else EXIT_REFUSED
    except DispatchRefused as e:
        print(f"printctl {args.command}: refused: {e}", file=sys.stderr)
        return EXIT_REFUSED
    except (ClientError, Refusal) as e:
        print(f"printctl {args.command}: {e}", file=sys.stderr)
        return EXIT_REFUSED
    except ValueError as e:
        # Job/Printer.from_json: the server answered with something this client cannot read.
        print(f"printctl {args.command}: {e}", file=sys.stderr)
        return EXIT_UNREACHABLE
    except KeyboardInterrupt:
        print("printctl: interrupted; the job goes on", file=sys.stderr)
        return EXIT_INTERRUPTED


def printable(text: str) -> str:
    """Text from the server as it may be printed on a terminal: control characters (an escape
    sequence in a job name or a reason could rewrite the screen) shown escaped, as `\\x1b`."""
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode() for c in text)


def _refusal_text(e: PrintServerError, args: argparse.Namespace) -> str:
    """The server's reason; for a converted G-code file, each `moves[i]` also names its line."""
    if e.status == 503:
        what = "the server cannot take it now, try again later"
    elif e.status >= 500:
        what = "the server failed"
    else:
        what = "refused"
    text = printable(f"{what} ({e.status}): {e.detail}")
    lines = getattr(args, "gcode_lines", None)
    if lines:

        def name_line(m: re.Match) -> str:
            i = int(m.group(1))
            return f"{m.group(0)} ({args.file} line {lines[i]})" if i < len(lines) else m.group(0)

        text = re.sub(r"moves\[(\d+)\]", name_line, text)
    return text


# --- commands ----------------------------------------------------------------------------------


def _submit(client: Client, args: argparse.Namespace, as_json: bool) -> int:
    doc = _job_document(client, args)
    job = client.submit(doc, printer=args.printer, priority=args.priority, hold=True if args.hold else None)
    if not args.wait:
        _emit(as_json, job.to_json(), _job_line(job))
        return EXIT_OK
    print(_job_line(job), file=sys.stderr)
    return _follow(client, job, as_json)


def _validate(client: Client, args: argparse.Namespace, as_json: bool) -> int:
    """Exit as `printserver simulate`: 0 the dry run completes, 3 its motion stops early, 2 refused."""
    bar = ValidationBar(sys.stderr, args.file)
    try:
        report = client.validate(_job_document(client, args), printer=args.printer, on_progress=bar.update)
    finally:
        bar.close()
    completed = bool(report.get("completed"))
    human = (
        f"{args.file}: {'completes' if completed else 'stops: ' + str(report.get('stop_reason'))}"
        f" in {report.get('duration_s', 0.0):.3f} s over {report.get('distance_mm', 0.0):.1f} mm; "
        f"violations {report.get('violations')}"
    )
    _emit(as_json, report, human)
    return EXIT_OK if completed else EXIT_NOT_COMPLETED


def _job_document(client: Client, args: argparse.Namespace) -> Path | dict[str, Any]:
    from gcode import SUFFIXES, GcodeError, Severity, convert

    path = Path(args.file)
    if path.suffix.lower() not in SUFFIXES:
        if args.feed_max is not None:
            raise Refusal(f"{path}: --feed-max applies to G-code files only")
        return path
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise Refusal(f"{path}: cannot read the G-code file: {e.strerror}") from None
    printer = _printer_for(client, args.printer)
    feed_max = args.feed_max if args.feed_max is not None else _feed_max(printer)
    try:
        result = convert(
            text,
            name=path.stem,
            printer=printer.name,
            feed_max=feed_max,
            rotary=printer.driver == "xyzac",
            tolerance=_tolerance(printer),
            **_path_limits(printer),
        )
    except GcodeError as e:
        raise Refusal(f"{path}: {e}") from None
    except ValueError as e:
        raise Refusal(f"{path}: {e}") from None
    for d in result.diagnostics:
        print(f"{path}:{d}", file=sys.stderr)
    if any(d.severity is Severity.ERROR for d in result.diagnostics):
        print(f"{path}: lines with errors were skipped (see above)", file=sys.stderr)
    if not result.job["moves"]:
        raise Refusal(f"{path}: the program has no moves")
    args.gcode_lines = result.lines
    return result.job


def _printer_for(client: Client, name: str | None) -> Printer:
    if name is not None:
        return client.printer(name)
    printers = client.printers()
    if len(printers) != 1:
        # G-code names no printer, and a server with several refuses a job without one.
        raise Refusal(
            f"a G-code program names no printer and the server has {len(printers)}: give --printer "
            f"({', '.join(p.name for p in printers)})"
        )
    return printers[0]


def _tolerance(printer: Printer) -> float:
    """The printer's `[gcode] tolerance`; 0 (exact path) from a server that does not say it."""
    gcode = printer.extra.get("gcode")
    tol = gcode.get("tolerance") if isinstance(gcode, dict) else None
    return float(tol) if isinstance(tol, (int, float)) and tol >= 0 else 0.0


def _path_limits(printer: Printer) -> dict[str, float]:
    """The printer's path acceleration and jerk as the converter takes them; none from a server
    that does not say both (G0 corners then keep their stops)."""
    cart = printer.extra.get("cartesian")
    got = {k: cart.get(f) for k, f in (("accel_a", "accel"), ("jerk_j", "jerk"))} if isinstance(cart, dict) else {}
    ok = len(got) == 2 and all(isinstance(v, (int, float)) and v > 0 for v in got.values())
    return {k: float(v) for k, v in got.items()} if ok else {}


def _feed_max(printer: Printer) -> float:
    cart = printer.extra.get("cartesian")
    feed = cart.get("feed_max") if isinstance(cart, dict) else printer.extra.get("feed_max")
    if not isinstance(feed, (int, float)) or feed <= 0:
        raise Refusal(
            f"printer {printer.name}: the server does not say its feed_max; give G0's speed with --feed-max MM_S"
        )
    return float(feed)


def _history(client: Client, args: argparse.Namespace, as_json: bool) -> int:
    """Without ID: the ended jobs, newest first, with outcome and duration; with ID: that job's
    state changes and events."""
    if args.id is not None:
        entries = client.history(args.id)
        if as_json:
            print(json.dumps(entries))
            return EXIT_OK
        for h in entries:
            what = h.get("state") or h.get("kind")
            print(f"{h.get('at')}  {what:<10} {h.get('message') or ''}".rstrip())
        return EXIT_OK
    jobs = client.jobs(state=[s for s in JobState if s.ended], printer=args.printer)
    jobs.sort(key=lambda j: j.ended_at or "", reverse=True)
    return _jobs_table(
        as_json,
        jobs,
        f"{'ID':>5}  {'OUTCOME':<10} {'DURATION':>9}  {'ENDED':<24}",
        lambda j: f"{j.id:>5}  {j.state.value:<10} {_duration(j):>9}  {j.ended_at or '-':<24}",
    )


def _jobs_table(as_json: bool, jobs: list[Job], head: str, row: Callable[[Job], str]) -> int:
    """Jobs as JSON, or a table whose rows start with `row(job)` and end with printer, name, reason."""
    if as_json:
        print(json.dumps([j.to_json() for j in jobs]))
        return EXIT_OK
    print(f"{head} {'PRINTER':<12} {'NAME':<20} REASON")
    for j in jobs:
        print(printable(f"{row(j)} {j.printer:<12} {j.name:<20} {j.state_reason or ''}".rstrip()))
    return EXIT_OK


def _duration(job: Job) -> str:
    from datetime import datetime

    if not job.started_at or not job.ended_at:
        return "-"
    t = (datetime.fromisoformat(job.ended_at) - datetime.fromisoformat(job.started_at)).total_seconds()
    return f"{int(t // 60)}:{t % 60:06.3f}"


def _queue(client: Client, args: argparse.Namespace, as_json: bool) -> int:
    """The pending jobs in the order they will run: of one printer, or of each."""
    names = [args.printer] if args.printer else [p.name for p in client.printers()]
    queues = {name: client.queue(name) for name in names}
    if as_json:
        print(json.dumps({name: [j.to_json() for j in jobs] for name, jobs in queues.items()}))
        return EXIT_OK
    for name, jobs in queues.items():
        print(f"{name}: {len(jobs)} pending" + (":" if jobs else ""))
        for pos, j in enumerate(jobs, 1):
            print(
                f"  {pos:>3}. job {j.id} {j.name!r} priority {j.priority}"
                f"{' (' + j.state_reason + ')' if j.state_reason else ''}"
            )
    return EXIT_OK


def _list(client: Client, args: argparse.Namespace, as_json: bool) -> int:
    try:
        states = [JobState(s.strip()) for item in args.state or () for s in item.split(",") if s.strip()]
    except ValueError as e:
        raise Refusal(f"--state: {e}; the states are {', '.join(s.value for s in JobState)}") from None
    jobs = client.jobs(state=states or None, printer=args.printer)
    return _jobs_table(
        as_json,
        jobs,
        f"{'ID':>5}  {'STATE':<10} {'PROGRESS':>8} ",
        lambda j: f"{j.id:>5}  {j.state.value:<10} {j.progress * 100:7.1f}% ",
    )


def _status(client: Client, args: argparse.Namespace, as_json: bool) -> int:
    job = client.job(args.id)
    if as_json:
        print(json.dumps(job.to_json()))
        return EXIT_OK
    for key in ("id", "name", "printer", "state", "state_reason", "priority", "submitted_at", "started_at", "ended_at"):
        value = getattr(job, key)
        shown = value.value if isinstance(value, JobState) else value if value is not None else "-"
        print(printable(f"{key:<13} {shown}"))
    print(f"{'progress':<13} {job.progress * 100:.1f} %")
    if job.report:
        print(f"{'report':<13} {json.dumps(job.report)}")
    return EXIT_OK


def _job_op(op: str) -> Callable[[Client, argparse.Namespace, bool], int]:
    def run(client: Client, args: argparse.Namespace, as_json: bool) -> int:
        job = getattr(client, op)(args.id)
        _emit(as_json, job.to_json(), _job_line(job))
        return EXIT_OK

    return run


def _delete(client: Client, args: argparse.Namespace, as_json: bool) -> int:
    client.delete(args.id)
    _emit(as_json, {"deleted": int(args.id)}, f"job {args.id} deleted")
    return EXIT_OK


def _watch(client: Client, args: argparse.Namespace, as_json: bool) -> int:
    return _follow(client, client.job(args.id), as_json)


def _override(client: Client, args: argparse.Namespace, as_json: bool) -> int:
    printer = client.set_override(args.printer, args.fraction)
    _emit(as_json, printer.to_json(), f"printer {printer.name}: feed override {printer.override_operator:g}")
    return EXIT_OK


def _printers(client: Client, args: argparse.Namespace, as_json: bool) -> int:
    printers = client.printers()
    if as_json:
        print(json.dumps([p.to_json() for p in printers]))
        return EXIT_OK
    print(f"{'NAME':<12} {'DRIVER':<10} {'STATE':<10} {'OVERRIDE':>8}  REASON")
    for p in printers:
        print(
            printable(
                f"{p.name:<12} {p.driver:<10} {p.state.value:<10} {p.override_operator:8.2f}  "
                f"{p.state_reason or ''}".rstrip()
            )
        )
    return EXIT_OK


def _printer(client: Client, args: argparse.Namespace, as_json: bool) -> int:
    ops = {None: client.printer, "pause": client.pause_printer, "resume": client.resume_printer, "estop": client.estop}
    p = ops[args.action](args.printer)
    joints = ", ".join(f"{j.name} [{j.lower}, {j.upper}]" for j in p.joints)
    human = (
        f"printer {p.name} ({p.driver}): {p.state.value}"
        f"{' (' + p.state_reason + ')' if p.state_reason else ''}; override {p.override_operator:g}; "
        f"position {list(p.position) if p.position else '-'}; joints {joints}"
    )
    _emit(as_json, p.to_json(), human)
    return EXIT_OK


COMMANDS: dict[str, Callable[[Client, argparse.Namespace, bool], int]] = {
    "submit": _submit,
    "validate": _validate,
    "list": _list,
    "status": _status,
    "delete": _delete,
    "history": _history,
    "queue": _queue,
    "watch": _watch,
    "override": _override,
    "printers": _printers,
    "printer": _printer,
    **{op: _job_op(op) for op in ("cancel", "hold", "release", "pause", "resume")},
}


# --- through the broker ------------------------------------------------------------------------


def _over_broker(args: argparse.Namespace, as_json: bool) -> int:
    url = getattr(args, "broker", None) or os.environ.get("PRINTSERVER_BROKER")
    if not url:
        raise Refusal("give the broker: --broker mqtt://HOST:PORT or PRINTSERVER_BROKER")
    try:
        fleet = FleetClient(url)
    except ValueError as e:
        raise Refusal(str(e)) from None
    with fleet:
        if args.command == "fleet":
            return _fleet(fleet, as_json)
        return _submit_pool(fleet, args, as_json)


def _fleet(fleet: FleetClient, as_json: bool) -> int:
    sites = fleet.snapshot()
    if as_json:
        print(json.dumps(sites))
        return EXIT_OK
    print(f"{'SITE':<12} {'ONLINE':<6} {'PRINTER':<12} {'STATE':<10} JOB")
    for site, s in sorted(sites.items()):
        online = {True: "yes", False: "NO"}.get(s["online"], "?")
        for name, p in sorted(s["printers"].items()):
            state = (p["status"] or {}).get("state", "?")
            job = p["job"]
            what = (
                f"{job['id']} {job['name']!r} {job['state']} {job['progress'] * 100:.0f} %"
                if isinstance(job, dict)
                else "-"
            )
            print(printable(f"{site:<12} {online:<6} {name:<12} {state:<10} {what}"))
    return EXIT_OK


def _submit_pool(fleet: FleetClient, args: argparse.Namespace, as_json: bool) -> int:
    path = Path(args.file)
    if args.printer is not None or args.feed_max is not None:
        raise Refusal(
            "--pool picks the printer (and G-code's rapid speed is its feed_max): leave out --printer and --feed-max"
        )
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise Refusal(f"{path}: cannot read: {e.strerror}") from None
    if path.suffix.lower() in GCODE_SUFFIXES:
        document: dict[str, Any] = {"gcode": text, "name": path.stem}
    else:
        try:
            document = {"job": json.loads(text)}
        except ValueError as e:
            raise Refusal(f"{path}: not JSON: {e}") from None
    timeout = {} if args.claim_timeout is None else {"claim_timeout": args.claim_timeout}
    claimed = fleet.submit(
        args.pool,
        key=args.key,
        token=getattr(args, "token", None) or os.environ.get("PRINTSERVER_TOKEN"),
        priority=args.priority,
        hold=True if args.hold else None,
        **document,
        **timeout,
    )
    job = Job.from_json(claimed)
    line = _job_line(job) + printable(f" at site {claimed.get('site')} (key {claimed.get('key')})")
    if not args.wait:
        _emit(as_json, claimed, line)
        return EXIT_OK
    print(line, file=sys.stderr)
    bar = ProgressBar(sys.stderr, job)
    final = fleet.follow(claimed["key"], on_update=lambda m: bar.update({"type": "job", "job": m}))
    bar.close(Job.from_json(final))
    _emit(as_json, final, _job_line(Job.from_json(final)))
    return EXIT_OK if final["state"] == JobState.COMPLETED.value else EXIT_NOT_COMPLETED


# --- output ------------------------------------------------------------------------------------


def _emit(as_json: bool, data: Any, human: str) -> None:
    print(json.dumps(data) if as_json else human)


def _job_line(job: Job) -> str:
    reason = f" ({job.state_reason})" if job.state_reason else ""
    return printable(f"job {job.id} {job.name!r} on {job.printer}: {job.state.value}{reason}")


def _follow(client: Client, job: Job, as_json: bool) -> int:
    """Watch a job to its end; the bar goes to stderr, the final state to stdout."""
    bar = ProgressBar(sys.stderr, job)
    final = client.wait(job.id, on_frame=bar.update)
    bar.close(final)
    _emit(as_json, final.to_json(), _job_line(final))
    return EXIT_OK if final.state is JobState.COMPLETED else EXIT_NOT_COMPLETED


class ValidationBar:
    """`validate FILE [#####-----]  42.0 %  running` on stderr while the dry run runs: one line
    redrawn on a terminal, a line per 10 % elsewhere."""

    def __init__(self, out: TextIO, label: str) -> None:
        self.out, self.label, self.tty = out, label, out.isatty()
        self.printed: tuple[int, str] | None = None

    def update(self, v: dict[str, Any]) -> None:
        progress, state = float(v.get("progress") or 0.0), str(v.get("state"))
        filled = int(round(progress * BAR_WIDTH))
        text = f"validate {self.label} [{'#' * filled}{'-' * (BAR_WIDTH - filled)}] {progress * 100:5.1f} %  {state}"
        if self.tty:
            self.out.write("\r\x1b[K" + text)
        else:
            key = (int(progress / PLAIN_BAR_STEP), state)
            if key == self.printed:
                return
            self.printed = key
            self.out.write(text + "\n")
        self.out.flush()

    def close(self) -> None:
        if self.tty:
            self.out.write("\n")
            self.out.flush()


class ProgressBar:
    """`[#####-----]  42.0 %  speed 120.0/150.0 mm/s  override 1.00 x 0.87  ETA 0:07  processing`.

    On a terminal it redraws one line; elsewhere (logs, pipes) it prints a line per 10 % or per
    change of state. The ETA comes from the progress rate seen so far, else from the dry run's
    duration and the current override."""

    def __init__(self, out: TextIO, job: Job) -> None:
        self.out = out
        self.tty = out.isatty()
        self.job_id = job.id
        self.state = job.state.value
        self.progress = job.progress
        self.duration_t = (job.report or {}).get("duration_s")
        self.speed_v: float | None = None
        self.set_speed_v: float | None = None
        self.override = (1.0, 1.0)
        self.t0, self.p0 = time.monotonic(), job.progress
        self.printed_step = -1
        self.printed_state = ""
        self.drawn = False

    def update(self, frame: dict[str, Any]) -> None:
        if frame.get("type") == "progress":
            self.progress = float(frame.get("progress") or 0.0)
            self.state = frame.get("state") or self.state
            self.speed_v, self.set_speed_v = frame.get("speed"), frame.get("set_speed")
            ov = frame.get("override") or {}
            self.override = (float(ov.get("operator", 1.0)), float(ov.get("limiter", 1.0)))
        elif frame.get("type") == "job":
            job = frame["job"]
            self.progress = float(job.get("progress") or 0.0)
            self.state = job.get("state", self.state)
            if job.get("state_reason") and job["state"] != "processing":
                self.state = f"{job['state']} ({job['state_reason']})"
            if self.duration_t is None:
                self.duration_t = (job.get("report") or {}).get("duration_s")
        self._draw()

    def eta_t(self) -> float | None:
        elapsed = time.monotonic() - self.t0
        done = self.progress - self.p0
        if done > 0.01 and elapsed > 0.5:
            return elapsed * (1.0 - self.progress) / done
        rate = self.override[0] * self.override[1]
        if isinstance(self.duration_t, (int, float)) and rate > 0:
            return self.duration_t * (1.0 - self.progress) / rate
        return None

    def text(self) -> str:
        filled = int(round(self.progress * BAR_WIDTH))
        parts = [f"job {self.job_id} [{'#' * filled}{'-' * (BAR_WIDTH - filled)}] {self.progress * 100:5.1f} %"]
        if self.speed_v is not None:
            target = f"/{self.set_speed_v:.1f}" if isinstance(self.set_speed_v, (int, float)) else ""
            parts.append(f"speed {self.speed_v:.1f}{target} mm/s")
        parts.append(f"override {self.override[0]:.2f} x {self.override[1]:.2f}")
        eta = self.eta_t()
        if eta is not None:
            parts.append(f"ETA {int(eta // 60)}:{int(eta % 60):02d}")
        parts.append(self.state)
        return "  ".join(parts)

    def _draw(self) -> None:
        if self.tty:
            self.out.write("\r\x1b[K" + self.text())
            self.drawn = True
        else:
            step = int(self.progress / PLAIN_BAR_STEP)
            if step == self.printed_step and self.state == self.printed_state:
                return
            self.printed_step, self.printed_state = step, self.state
            self.out.write(self.text() + "\n")
        self.out.flush()

    def close(self, final: Job) -> None:
        self.update({"type": "job", "job": final.to_json()})
        if self.tty and self.drawn:
            self.out.write("\n")
            self.out.flush()


if __name__ == "__main__":
    sys.exit(main())
