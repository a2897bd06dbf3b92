"""Spooler throughput and the cost of a big job at the door.

Run: PYTHONPATH=. python tests/bench/spooler.py [--requests N] [--rounds R] [--only throughput|big]

1. Job submissions per second (POST /jobs of a small job: parse, plan, commit; its dry run follows
   in the spooler's helper process, and is waited for between the 1- and the 16-client runs) with
   1 and 16 concurrent httpx clients, next to a bare FastAPI endpoint added to this benchmark's own
   app instance: same server, same client and keep-alive connections, the two endpoints in
   alternating blocks of one run; prints rates, median and p99 latency, and the median of the
   per-round ratios (target: submissions >= 30 % of the bare rate).
2. Time and the server's peak memory to accept (and validate) a 100 000-move job (targets < 10 s,
   < 500 MB): a fresh server, its peak RSS (VmHWM) read before and after.

The server runs in its own process (this script with --serve), so the clients do not share its GIL.
The spool runs without workers: the benchmark measures the spooler, not the machines.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

SMALL_JOB = {
    "name": "bench",
    "printer": "cartesian",
    "feed": 200.0,
    "moves": [{"type": "line", "to": [10.0, 0.0, 0.0]}, {"type": "line", "to": [10.0, 10.0, 0.0]}],
}


def big_job(n: int = 100_000) -> dict:
    """A 50 mm circle as n short lines, the way CAM output of a smooth contour often looks."""
    a = np.linspace(0.0, 2.0 * math.pi, n + 1)[1:]
    moves = [{"type": "line", "to": [round(50.0 * math.cos(t), 6), round(50.0 * math.sin(t), 6), 0.0]} for t in a]
    return {"name": "big", "printer": "cartesian", "feed": 200.0, "start": {"joints": [50.0, 0.0, 0.0]}, "moves": moves}


def serve(port: int, data: str) -> None:
    import uvicorn

    from printserver.api import Settings, create_app
    from printserver.config import demo_printer

    app = create_app(Settings(printers=[demo_printer("cartesian")], data_dir=Path(data), start_workers=False))

    @app.post("/bare")
    async def bare() -> dict:
        return {"ok": True}

    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", access_log=False)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    def __init__(self, data: str) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--serve", str(self.port), data],
            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])},
        )
        end = time.monotonic() + 30
        while True:
            try:
                if httpx.get(f"{self.url}/printers", timeout=1.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > end or self.proc.poll() is not None:
                raise SystemExit("the benchmark server did not come up")
            time.sleep(0.1)

    def peak_rss_mb(self) -> float:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
        raise RuntimeError("no VmHWM in /proc status")

    def cpu_s(self) -> float:
        """User + system CPU time of the server process (all its threads, not the dry-run helper)."""
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(15)


async def _rounds(srv: ServerProcess, body: bytes, clients: int, total: int, rounds: int) -> dict[str, dict]:
    """`total` requests to each of /bare and /jobs, in `rounds` alternating blocks on one client.

    Interleaved, so that whatever else loads the machine (other processes, the helper's dry runs of
    the jobs already accepted, the disk) weighs on both endpoints alike; each round's ratio is taken
    from two blocks measured back to back. The server's CPU time per request is counted too: the
    other load of a shared machine stretches wall time far more than it does CPU time.
    """
    per_client = max(1, total // (clients * rounds))
    out = {path: {"wall": [], "lat": [], "cpu": 0.0} for path in PATHS}

    async def one(c: httpx.AsyncClient, path: str, lat: list[float]) -> None:
        for _ in range(per_client):
            t0 = time.perf_counter()
            r = await c.post(path, content=body, headers={"Content-Type": "application/json"})
            lat.append(time.perf_counter() - t0)
            if r.status_code not in (200, 201):
                raise SystemExit(f"{path}: {r.status_code} {r.text[:200]}")

    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=srv.url, limits=limits, timeout=60.0) as c:
        # Warm up: every connection open (keep-alive) and the motion pipeline imported.
        for path in PATHS:
            await asyncio.gather(
                *(c.post(path, content=body, headers={"Content-Type": "application/json"}) for _ in range(clients))
            )
        for r in range(rounds):
            for path in PATHS if r % 2 == 0 else PATHS[::-1]:
                lat: list[float] = []
                cpu0, t0 = srv.cpu_s(), time.perf_counter()
                await asyncio.gather(*(one(c, path, lat) for _ in range(clients)))
                out[path]["wall"].append(time.perf_counter() - t0)
                out[path]["cpu"] += srv.cpu_s() - cpu0
                out[path]["lat"].extend(lat)
    for v in out.values():
        v["rate"] = per_client * clients / np.array(v["wall"])
        v["lat"] = np.array(v["lat"]) * 1e3
    return out


PATHS = ("/bare", "/jobs")


def throughput(n: int, rounds: int) -> None:
    with tempfile.TemporaryDirectory() as data:
        srv = ServerProcess(data)
        try:
            body = json.dumps(SMALL_JOB).encode()
            print(
                f"{'clients':>7} {'endpoint':<10} {'req/s':>9} {'median ms':>10} {'p99 ms':>8} "
                f"{'server CPU ms/req':>18}"
            )
            for clients in (1, 16):
                res = asyncio.run(_rounds(srv, body, clients, n, rounds))
                for path in PATHS:
                    v = res[path]
                    rate = len(v["lat"]) / sum(v["wall"])
                    print(
                        f"{clients:>7} {path:<10} {rate:>9.0f} {np.median(v['lat']):>10.2f} "
                        f"{np.percentile(v['lat'], 99):>8.2f} {v['cpu'] / len(v['lat']) * 1e3:>18.2f}",
                        flush=True,
                    )
                ratio = res["/jobs"]["rate"] / res["/bare"]["rate"]
                print(
                    f"{clients:>7} submissions / bare = {np.median(ratio):.2f} (median of {rounds} rounds side by "
                    f"side, {ratio.min():.2f} to {ratio.max():.2f}; target >= 0.30)"
                )
                if clients == 16:
                    break
                # The dry runs of accepted jobs follow in the helper process; let them finish so that
                # they do not load the next measurement.
                t0 = time.perf_counter()
                while any(j["report"] is None for j in httpx.get(f"{srv.url}/jobs", timeout=30.0).json()):
                    time.sleep(0.2)
                print(
                    f"{clients:>7} the dry runs of those jobs finished {time.perf_counter() - t0:.1f} s later",
                    flush=True,
                )
        finally:
            srv.stop()


def big(n: int) -> None:
    body = json.dumps(big_job(n)).encode()
    print(f"\n{n}-move job: {len(body) / 1e6:.1f} MB of JSON")
    for label, params in (("validate", {"validate": "true"}), ("submit", {})):
        with tempfile.TemporaryDirectory() as data:
            srv = ServerProcess(data)
            try:
                before = srv.peak_rss_mb()
                t0 = time.perf_counter()
                r = httpx.post(
                    f"{srv.url}/jobs",
                    params=params,
                    content=body,
                    headers={"Content-Type": "application/json"},
                    timeout=300.0,
                )
                dt = time.perf_counter() - t0
                after = srv.peak_rss_mb()
            finally:
                srv.stop()
        print(
            f"  {label:<9} {r.status_code}  {dt:6.2f} s (target < 10 s)  peak RSS {after:6.0f} MB "
            f"(+{after - before:.0f} MB over the idle server; target < 500 MB)"
        )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--serve", nargs=2, metavar=("PORT", "DATA"))
    ap.add_argument("--requests", type=int, default=800)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--moves", type=int, default=100_000)
    ap.add_argument("--only", choices=("throughput", "big"))
    args = ap.parse_args()
    if args.serve:
        serve(int(args.serve[0]), args.serve[1])
        return
    if args.only != "big":
        throughput(args.requests, args.rounds)
    if args.only != "throughput":
        big(args.moves)


if __name__ == "__main__":
    main()
