"""Benchmark: the CPU an idle `printserver serve` costs (the four demo printers, nothing queued).

    python tests/bench/idle_cpu.py [--seconds 10]

Starts the server on a free port with a fresh spool, waits for every worker, then reads the CPU
time (utime + stime in /proc/PID/stat) of the server and of each of its child processes over the
given wall time, and prints each as a share of one core, and their sum.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from proc_stats import cpu_t, descendants  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    data = tempfile.mkdtemp()
    proc = subprocess.Popen(
        [sys.executable, "-m", "printserver.cli", "serve", "--port", str(port), "--data", data],
        stderr=subprocess.DEVNULL,
    )
    try:
        end = time.monotonic() + 120
        while time.monotonic() < end:
            try:
                printers = httpx.get(f"http://127.0.0.1:{port}/printers", timeout=2).json()
                if printers and all(p["worker"]["running"] for p in printers):
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        time.sleep(3.0)
        pids = [proc.pid, *descendants(proc.pid)]
        before = {p: cpu_t(p) for p in pids}
        t0 = time.monotonic()
        time.sleep(args.seconds)
        used = {p: cpu_t(p) - before[p] for p in pids}
        wall = time.monotonic() - t0
        for p in pids:
            with open(f"/proc/{p}/cmdline") as f:
                what = "server" if p == proc.pid else f.read().replace("\0", " ")[:60]
            print(f"{p:>7}  {100 * used[p] / wall:5.1f} %  {what}")
        print(f"all {len(pids)} processes: {100 * sum(used.values()) / wall:.1f} % of one core over {wall:.1f} s")
    finally:
        proc.terminate()
        proc.wait(30)


if __name__ == "__main__":
    main()
