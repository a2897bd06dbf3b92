"""An idle server costs little (issue 13 item 18): measured with the processes' CPU times
(/proc/PID/stat utime + stime), not wall time, on a real `printserver serve` with its workers."""

from __future__ import annotations

import os
import subprocess
import time

import httpx

from live import free_port, serve_command, wait_for

IDLE_T = 5.0  # s measured
WORKER_SHARE_MAX = 0.075  # of one core per idle worker (one wake-up per cycle cost ~0.11)
SERVER_SHARE_MAX = 0.03  # of one core, the server process itself


def _cpu_t(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_an_idle_server_sleeps_and_its_workers_still_cycle_the_bus(tmp_path):
    port = free_port()
    proc = subprocess.Popen(serve_command(port, tmp_path), stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}/printers/cartesian"
    try:

        def ready():
            try:
                return (w := httpx.get(url, timeout=2).json()["worker"])["running"] and w["pid"]
            except httpx.HTTPError:
                return None

        worker = wait_for(ready, 60.0, "the worker")
        time.sleep(1.0)
        cycles = wait_for(lambda: httpx.get(url).json()["worker"]["stats"].get("cycles"), 30.0, "a pong")
        before = {p: _cpu_t(p) for p in (proc.pid, worker)}
        t0 = time.monotonic()
        time.sleep(IDLE_T)
        used = {p: _cpu_t(p) - before[p] for p in before}
        elapsed = time.monotonic() - t0
        # The worker's stats come with its pongs (every second or so): wait for one past the window.
        later = wait_for(
            lambda: (c := httpx.get(url).json()["worker"]["stats"]["cycles"]) > cycles + IDLE_T * 900 and c,
            30.0,
            "the bus cycles",
        )
    finally:
        proc.terminate()
        proc.wait(30)
    assert used[worker] / elapsed < WORKER_SHARE_MAX, used
    assert used[proc.pid] / elapsed < SERVER_SHARE_MAX, used
    assert later > cycles  # the drives kept getting their cycles (about 1000 per second)
