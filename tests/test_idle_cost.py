"""An idle server costs little (issue 13 item 18): a real `printserver serve` of the four demo
printers at rest takes at most 5 % of one core in all, server and workers, over 10 s. Measured
with the processes' CPU times (/proc/PID/stat utime + stime), not wall time, so a loaded host
makes the window's wall time no cheaper or dearer; the figures are printed."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import httpx

from live import free_port, wait_for

IDLE_T = 10.0  # s measured
TOTAL_SHARE_MAX = 0.05  # of one core: the server and its four workers together


def _stat(pid: int) -> list[str]:
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()


def _cpu_t(pid: int) -> float:
    fields = _stat(pid)
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    """Every process below pid (the workers, and multiprocessing's resource tracker)."""
    out = []
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                if int(_stat(int(name))[1]) == pid:
                    out += [int(name), *_children(int(name))]
            except OSError:
                continue
    return out


def test_an_idle_server_of_four_printers_takes_at_most_5_percent_of_a_core(tmp_path):
    port = free_port()
    serve = [sys.executable, "-m", "printserver.cli", "serve", "--port", str(port), "--data", str(tmp_path)]
    proc = subprocess.Popen(serve, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}/printers"
    try:

        def workers():
            try:
                ps = httpx.get(base, timeout=2).json()
            except httpx.HTTPError:
                return None
            return len(ps) == 4 and all(p["worker"]["running"] and p["worker"]["stats"] for p in ps) and ps

        printers = wait_for(workers, 90.0, "four workers and their first pongs")
        cycles = {p["name"]: p["worker"]["stats"]["cycles"] for p in printers}
        time.sleep(2.0)  # past the start-up's work (imports, the first collections)
        pids = [proc.pid, *_children(proc.pid)]
        before = {p: _cpu_t(p) for p in pids}
        t0 = time.monotonic()
        time.sleep(IDLE_T)
        used = {p: _cpu_t(p) - before[p] for p in pids}
        wall = time.monotonic() - t0
        # The worker's stats come with its pongs (twice a second): wait for one past the window.
        later = wait_for(
            lambda: (
                (ps := workers())
                and all(p["worker"]["stats"]["cycles"] > cycles[p["name"]] + 1000 * IDLE_T for p in ps)
                and ps
            ),
            30.0,
            "the bus cycles of the window",
        )
    finally:
        proc.terminate()
        proc.wait(30)
    worker_pids = {p["worker"]["pid"] for p in later}
    assert worker_pids <= set(pids)  # the same workers throughout: none restarted
    for p in pids:
        what = "server" if p == proc.pid else "worker" if p in worker_pids else "helper"
        print(f"{p:>7} {what:>6}: {100 * used[p] / wall:5.2f} % of one core")
    total = sum(used.values()) / wall
    print(f"all {len(pids)} processes: {100 * total:.2f} % of one core over {wall:.1f} s")
    assert total <= TOTAL_SHARE_MAX, used
