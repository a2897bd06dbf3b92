"""From a job taken to its motion: `python tests/bench/start.py [--printers P,...] [--moves N,...] [--repeat R] [--before DIR]`.

Issue 11 item 5: a 100 000-move job starts moving within 1 s of being taken. Per demo printer and
size, a seeded job (tests/bench/door.py's `big_job`, its start fixed at the printer's home or the
job's own start) is planned here as the door plans it and written as the door writes it
(printserver.worker.plans); a real worker process (WorkerHandle, as the server starts it) is sent
StartJob, and the bench times on the server's side of the pipe StartJob -> JobStarted and
StartJob -> the first Progress (the first motion step). The job is then canceled and the machine
brought back to the job's start by a short job of its own. Side by side, medians of --repeat:

- `door plan`: StartJob with the door's plan file: the worker loads it (this tree);
- `worker plans`: StartJob with the document only: the worker parses and plans it itself, as
  main's worker always does; with `--before DIR` that column runs on the code in DIR (main's
  tree: `git archive main | tar -x -C DIR`), in a subprocess, else on this tree.

A start that takes longer than --timeout (s) is printed as more than that, and the worker is
started afresh for the next size. Also per printer the worker loop's worst lateness and its
overruns over the worker process's whole life in the bench (its homing jobs, which it plans itself,
and the cancels included; a worker the supervisor killed for a missed heartbeat, as main's is
while it plans a big job, starts that count afresh).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

TREE = os.environ.get("BENCH_TREE", str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, TREE)
sys.path.insert(1, str(Path(__file__).resolve().parent))
importlib.import_module("printserver")  # first, from TREE: door.py puts this tree's root first
from door import big_job  # noqa: E402

sys.path.insert(0, TREE)  # where a spawned worker imports printserver from

from printserver.config import PrinterConfig, demo_printer  # noqa: E402
from printserver.drivers.registry import make_driver  # noqa: E402
from printserver.worker import protocol as P  # noqa: E402
from printserver.worker.process import WorkerOptions  # noqa: E402
from printserver.worker.supervisor import WorkerHandle  # noqa: E402

START_TOL = 1e-3  # the contract's: a job's start.joints count as where the machine stands within this


class Inbox:
    """What the worker said, each message with the time it arrived."""

    def __init__(self) -> None:
        self.msgs: list[tuple[float, object]] = []
        self.cv = threading.Condition()

    def on_message(self, msg: object) -> None:
        with self.cv:
            self.msgs.append((time.perf_counter(), msg))
            self.cv.notify_all()

    def on_exit(self, code: object) -> None:
        pass

    def first(
        self, cls: type, job_id: str | None = None, *, after: float = 0.0, timeout: float = 600.0
    ) -> tuple[float, object]:
        """The first message of `cls` (of `job_id`) that arrived at `after` or later, and when."""

        def found() -> tuple[float, object] | None:
            for t, m in self.msgs:
                if t >= after and isinstance(m, cls) and (job_id is None or getattr(m, "job_id", None) == job_id):
                    return t, m
            return None

        with self.cv:
            if not self.cv.wait_for(lambda: found() is not None, timeout):
                raise TimeoutError(f"no {cls.__name__} of {job_id} within {timeout} s: {self.msgs[-3:]}")
            hit = found()
            assert hit is not None
            return hit

    def standing(self) -> tuple[float, ...]:
        with self.cv:
            return next(tuple(m.joints) for _, m in reversed(self.msgs) if isinstance(m, (P.Standing, P.Ready)))


def bench_job(printer: PrinterConfig, n: int, seed: int) -> dict:
    doc = big_job(printer, n, seed)
    doc.setdefault("start", {"joints": list(printer.printer.home)})
    return doc


def home_job(printer: PrinterConfig, start: list[float]) -> dict:
    """Back to the job's start pose (the worker plans it: it is not timed), by way of a point 5 mm
    above it: the tool may stand on the spot with another orientation."""
    pose = make_driver(printer).forward(start)
    to = [float(x) for x in pose.xyz]
    orient = {}
    if printer.name == "xyzac":
        orient = {"axis": [float(x) for x in pose.axis]}
    elif pose.quat is not None:
        orient = {"orientation": [float(x) for x in pose.quat]}
    moves = [{"type": "line", "to": [to[0], to[1], to[2] + 5.0], **orient}, {"type": "line", "to": to, **orient}]
    return {"name": "home", "printer": printer.name, "feed": 0.5 * float(printer.cartesian.feed_max), "moves": moves}


def run(printers: list[str], sizes: list[int], repeat: int, seed: int, door_plan: bool, timeout_t: float) -> dict:
    """{printer: {"n": [(to JobStarted, to first Progress), ...], "loop": (max lateness us, overruns,
    scheduler)}}; a start that takes longer than timeout_t is (inf, inf), and ends that size."""
    out: dict = {}
    tmp = Path(tempfile.mkdtemp(prefix="bench-start-"))
    for name in printers:
        printer = demo_printer(name)
        jobs = {n: bench_job(printer, n, seed) for n in sizes}
        files: dict[int, str | None] = dict.fromkeys(sizes)
        if door_plan:
            from printserver.jobdoc import parse_job
            from printserver.motion.feed_plan import plan_job
            from printserver.worker import plans

            for n, doc in jobs.items():
                files[n] = str(tmp / f"{name}-{n}.plan")
                plans.write_plan(files[n], plan_job(printer, parse_job(doc), make_driver(printer)))
        ib = Inbox()
        h = WorkerHandle(printer, ib.on_message, ib.on_exit, options=WorkerOptions())
        h.start()
        out[name] = {}
        k = 0
        try:
            for n, doc in jobs.items():
                times = []
                for _ in range(repeat):
                    here = ib.standing()
                    start = doc["start"]["joints"]
                    if any(abs(a - b) > START_TOL for a, b in zip(here, start)):
                        k += 1
                        h.send(P.StartJob(f"home{k}", home_job(printer, start)))
                        t_end, end = ib.first(P.JobEnded, f"home{k}")
                        assert end.outcome is P.JobOutcome.COMPLETED, end
                        ib.first(P.Standing, after=t_end)  # where it came to rest (one follows every job)
                    k += 1
                    job_id = f"j{k}"
                    # the document as the spooler sends it: its JSON text in UTF-8
                    text = json.dumps(doc).encode()
                    cmd = P.StartJob(job_id, text, files[n]) if door_plan else P.StartJob(job_id, text)
                    t0 = time.perf_counter()
                    h.send(cmd)
                    try:
                        t_started, _ = ib.first(P.JobStarted, job_id, timeout=timeout_t)
                    except TimeoutError:
                        times.append((float("inf"), float("inf")))
                        h.stop()  # a worker still planning: a fresh one for what follows
                        h.start()
                        break
                    t_moving, _ = ib.first(P.Progress, job_id)
                    h.send(P.CancelJob(job_id))
                    t_end, end = ib.first(P.JobEnded, job_id)
                    assert end.outcome is P.JobOutcome.CANCELED, end
                    ib.first(P.Standing, after=t_end)
                    times.append((t_started - t0, t_moving - t0))
                out[name][str(n)] = times
            t_ping = time.perf_counter()
            h.send(P.Ping(1))
            stats = ib.first(P.Pong, after=t_ping)[1].stats  # the process's, since it started
            out[name]["loop"] = (stats["lateness_us"]["max"], stats["overruns"], stats["realtime"]["scheduler"])
        finally:
            h.stop()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--printers", default="cartesian,xyzac,ur5")
    ap.add_argument("--moves", default="10000,100000")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--timeout", type=float, default=600.0, help="s a start may take (then: more than that)")
    ap.add_argument("--before", metavar="DIR", help="a code tree (main's) for the `worker plans` column")
    ap.add_argument("--only", choices=["door", "worker"], help=argparse.SUPPRESS)  # one column, as JSON
    args = ap.parse_args()
    printers, sizes = args.printers.split(","), [int(x) for x in args.moves.split(",")]
    if args.only is not None:
        print(json.dumps(run(printers, sizes, args.repeat, args.seed, args.only == "door", args.timeout)))
        return
    door = run(printers, sizes, args.repeat, args.seed, True, args.timeout)
    if args.before:
        env = os.environ | {"BENCH_TREE": str(Path(args.before).resolve()), "PYTHONPATH": str(Path(args.before))}
        cmd = [sys.executable, __file__, "--only", "worker", "--printers", args.printers, "--moves", args.moves]
        cmd += ["--repeat", str(args.repeat), "--seed", str(args.seed), "--timeout", str(args.timeout)]
        done = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True, check=True)
        worker = json.loads(done.stdout.strip().splitlines()[-1])
        where = f"on {args.before}"
    else:
        worker = run(printers, sizes, args.repeat, args.seed, False, args.timeout)
        where = "on this tree"
    print(
        f"StartJob -> JobStarted / -> first Progress, s, median of {args.repeat} (seed {args.seed}); "
        f"`worker plans` {where}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )
    print(
        f"{'printer':9s} | {'moves':>7s} | {'door plan: started':>18s} | {'moving':>7s} | "
        f"{'worker plans: started':>21s} | {'moving':>7s} | {'ratio':>6s}"
    )
    for name in printers:
        for n in sizes:
            a = [statistics.median(x) for x in zip(*door[name][str(n)])]
            b = [statistics.median(x) for x in zip(*worker[name][str(n)])]
            f = [f"{x:.3f}" if x < float("inf") else f"> {args.timeout:g}" for x in (*a, *b)]
            ratio = f"{b[1] / a[1]:.1f}" if b[1] < float("inf") else f"> {args.timeout / a[1]:.0f}"
            print(f"{name:9s} | {n:7d} | {f[0]:>18s} | {f[1]:>7s} | {f[2]:>21s} | {f[3]:>7s} | {ratio:>6s}")
    for name in printers:
        (lat_a, over_a, rt), (lat_b, over_b, _) = door[name]["loop"], worker[name]["loop"]
        print(
            f"{name}: the worker loop's lateness at most {lat_a:.1f} us, {over_a} overruns (door plan); "
            f"{lat_b:.1f} us, {over_b} overruns (worker plans); {rt}"
        )


if __name__ == "__main__":
    main()
