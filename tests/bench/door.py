"""The door's check of big jobs: `python tests/bench/door.py [--printers P,...] [--moves N,...] [--seed S] [--no-door]`.

Seeded jobs of short lines with an arc every ~20 moves and a NURBS every ~2000, wandering round a
closed curve inside each demo printer's reach (issue 14 item 2: any job up to `[spool] max_moves`
within 30 s and 1 GB; issue 11 item 5: at most 1 s to plan 10 000 moves). Per printer and size:

1. `door_check` through the real door (`printserver.spooler.door_pool`: a fresh helper process
   with RLIMIT_AS = DOOR_MEMORY and the DOOR_TIMEOUT_T limit, warmed as the server warms it), the
   document sent as JSON text as a client sends it: the helper's CPU for the check, the wall time
   (the plan's way back through the pipe included), its peak RSS and peak address space (what
   RLIMIT_AS counts), and whether it fit;
2. `plan_job` alone, in this process with its imports warm: CPU per 10 000 moves.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from printserver.config import PrinterConfig, demo_printer  # noqa: E402
from printserver.drivers.registry import make_driver  # noqa: E402
from printserver.errors import Busy, Refused  # noqa: E402
from printserver.jobdoc import parse_job  # noqa: E402
from printserver.motion.feed_plan import plan_job  # noqa: E402
from printserver.spooler import DOOR_MEMORY, DOOR_TIMEOUT_T, DoorRequest, door_pool  # noqa: E402

STEP_D = 1.5  # mm per line move, about what CAM output of a smooth contour gives
# Where each printer's jobs wander: the curve's centre and radii (mm), and the joints it starts at.
REACH = {
    "cartesian": ((150.0, 75.0, 0.0), (120.0, 80.0), None),
    # tilted a little (at A = 0 the C angle is undetermined: a singularity, paper section 5)
    "xyzac": ((0.0, 0.0, -20.0), (60.0, 50.0), [0.0, 0.0, 0.0, 10.0, 0.0]),
    "ur5": (None, (90.0, 70.0), None),  # round the arm's home, keeping its orientation
}
TICKS = os.sysconf("SC_CLK_TCK")


def big_job(printer: PrinterConfig, n: int, seed: int) -> dict:
    """n moves round an ellipse with noise: lines, an arc every ~20 moves, a NURBS every ~2000,
    and on xyzac a tool axis that tilts and turns slowly."""
    rng = np.random.default_rng(seed)
    centre, (rx, ry), start = REACH[printer.name]
    home = np.asarray(make_driver(printer).forward(start or printer.printer.home).xyz, dtype=float)
    c = home if centre is None else np.asarray(centre)
    t, moves = 0.0, []
    cur = home
    for i in range(n):
        t += STEP_D / max(rx, ry)
        on = c + np.array([rx * math.cos(t), ry * math.sin(t), 5.0 * math.sin(3.0 * t)])
        kind = "arc" if i % 20 == 19 else "nurbs" if i % 2000 == 1999 else "line"
        if kind == "line":
            to = on + rng.uniform(-0.5, 0.5, 3)
            move: dict = {"type": "line", "to": np.round(to, 3).tolist()}
        elif kind == "arc":
            r, phi = rng.uniform(2.0, 8.0), rng.uniform(0.0, 2.0 * math.pi)
            centre_a = cur + r * np.array([math.cos(phi), math.sin(phi), 0.0])
            a0 = math.atan2(cur[1] - centre_a[1], cur[0] - centre_a[0]) + rng.uniform(0.3, 2.0)
            to = centre_a + r * np.array([math.cos(a0), math.sin(a0), 0.0])
            move = {"type": "arc", "to": to.tolist(), "center": centre_a.tolist()}
        else:
            pts = [cur, *(on + rng.uniform(-3.0, 3.0, 3) for _ in range(3))]
            move = {"type": "nurbs", "degree": 3, "points": [p.tolist() for p in pts]}
            to = pts[-1]
        if printer.name == "xyzac" and i % 10 == 0:
            a, cc = math.radians(10.0 + 3.0 * math.sin(t)), math.radians(20.0 * math.sin(0.5 * t))
            move["axis"] = [math.sin(a) * math.sin(cc), math.sin(a) * math.cos(cc), math.cos(a)]
        moves.append(move)
        cur = np.asarray(to, dtype=float)
    doc = {"name": f"big-{n}", "printer": printer.name, "feed": float(printer.cartesian.feed_max), "moves": moves}
    if start is not None:
        doc["start"] = {"joints": start}
    return doc


def _proc(pid: int) -> tuple[float, int, int]:
    """A process's CPU (s), peak RSS and peak address space (bytes) so far."""
    stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    cpu = (int(stat[11]) + int(stat[12])) / TICKS
    status = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines())
    return cpu, int(status["VmHWM"].split()[0]) * 1024, int(status["VmPeak"].split()[0]) * 1024


def through_door(printer: PrinterConfig, raw: str, timeout_t: float) -> dict:
    """door_check in a fresh, warmed door helper: CPU, wall, peaks, and what came of it."""
    door = door_pool(1, timeout_t)
    door.start()
    try:
        while not door.ready:  # the check's clock starts after the warm-up, as in the server
            time.sleep(0.05)
        pid = door._helpers[0].pid
        assert pid is not None
        cpu0, _, _ = _proc(pid)
        last = [(cpu0, 0, 0)]
        done = threading.Event()

        def sample() -> None:  # a helper killed at the time limit leaves no /proc to read after
            while not done.wait(0.1):
                try:
                    last[0] = _proc(pid)
                except (OSError, KeyError):
                    return

        threading.Thread(target=sample, daemon=True).start()
        w0 = time.perf_counter()
        try:
            door.run(
                "printserver.spooler:door_check", DoorRequest([printer.model_dump(mode="python")], printer.name, raw)
            )
            outcome = "ok"
        except (Busy, Refused) as e:
            outcome = f"{type(e).__name__}: {str(e)[:120]}"
        wall = time.perf_counter() - w0
        done.set()
        try:
            last[0] = _proc(pid)
        except (OSError, KeyError):
            pass
        cpu, rss, vm = last[0]
        return {"cpu": cpu - cpu0, "wall": wall, "rss": rss, "vm": vm, "outcome": outcome}
    finally:
        door.close()


def plan_cpu(printer: PrinterConfig, doc: dict) -> float:
    job = parse_job(doc)
    driver = make_driver(printer)
    c0 = time.process_time()
    plan_job(printer, job, driver)
    return time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--printers", default="cartesian,xyzac,ur5")
    ap.add_argument("--moves", default="10000,50000,200000")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-door", action="store_true", help="only plan_job in this process")
    ap.add_argument("--no-plan", action="store_true", help="only the door")
    ap.add_argument(
        "--timeout",
        type=float,
        default=DOOR_TIMEOUT_T,
        help="the door's time limit (longer: to see what a check costs)",
    )
    args = ap.parse_args()
    print(
        f"door: RLIMIT_AS {DOOR_MEMORY / 2**20:.0f} MiB, limit {DOOR_TIMEOUT_T:g} s (this run {args.timeout:g} s); "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores. fits: answered within the limit and "
        f"RLIMIT_AS; CPU fits: answered, its CPU within the limit (a free core's wall time)"
    )
    print(
        f"{'printer':9s} | {'moves':>7s} | {'door CPU s':>10s} | {'wall s':>7s} | {'peak RSS MiB':>12s} | "
        f"{'peak VM MiB':>11s} | {'fits':4s} | {'CPU fits':8s} | {'plan_job CPU s / 10k':>20s} | outcome"
    )
    for name in args.printers.split(","):
        printer = demo_printer(name)
        plan_job(printer, parse_job(big_job(printer, 50, args.seed)), make_driver(printer))  # warm imports
        for n in (int(x) for x in args.moves.split(",")):
            doc = big_job(printer, n, args.seed)
            d = {"cpu": math.nan, "wall": math.nan, "rss": 0, "vm": 0, "outcome": "-"}
            if not args.no_door:
                d = through_door(printer, json.dumps(doc), args.timeout)
            per = math.nan if args.no_plan else plan_cpu(printer, doc) * 1e4 / n
            answered = d["outcome"] == "ok" and d["vm"] <= DOOR_MEMORY
            fits = answered and d["wall"] <= DOOR_TIMEOUT_T
            cpu_fits = answered and d["cpu"] <= DOOR_TIMEOUT_T
            print(
                f"{name:9s} | {n:7d} | {d['cpu']:10.2f} | {d['wall']:7.2f} | {d['rss'] / 2**20:12.0f} | "
                f"{d['vm'] / 2**20:11.0f} | {'yes' if fits else 'no':4s} | {'yes' if cpu_fits else 'no':8s} | "
                f"{per:20.2f} | {d['outcome']}",
                flush=True,
            )


if __name__ == "__main__":
    main()
