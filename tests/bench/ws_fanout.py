"""WS /ws fan-out on a real server (`printserver serve` in its own process, a real cartesian
worker): how late progress frames reach N reading clients, with and without stalled clients
beside them, and whether the job's motion is slowed. Run: `python tests/bench/ws_fanout.py`
(about a minute).

Per case: the fan-out skew of every progress frame at every reading client (its arrival there
minus its earliest arrival at any client; 0 with one client), median and p99, and the job's
wall duration over its motion duration as the clients saw it (the worker's own pacing on a
loaded machine is in it too: compare the rows side by side).
"""

from __future__ import annotations

import asyncio
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
from websockets.asyncio.client import connect

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))
from live import ENDED, free_port, line_job, serve_command, wait_for  # noqa: E402

CASES = [(1, 0), (8, 0), (32, 0), (8, 8)]  # (reading clients, stalled clients)


async def _stalled(url: str):
    """A client that connects and never reads: websockets stops reading once 1 frame is queued."""
    return await connect(url, max_queue=1)


class Server:
    """`printserver serve --printer cartesian` on a free port, in a subprocess."""

    def __init__(self, data: Path) -> None:
        port = free_port()
        self.url, self.ws_url = f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}/ws"
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        env.pop("PRINTSERVER_TOKENS", None)
        self.proc = subprocess.Popen(serve_command(port, data), env=env)

    def __enter__(self) -> Server:
        def ready():
            try:
                return httpx.get(f"{self.url}/printers/cartesian").json()["worker"]["running"]
            except httpx.TransportError:
                return False

        wait_for(ready, 60.0, "the server and its worker")
        return self

    def __exit__(self, *exc) -> None:
        self.proc.terminate()
        self.proc.wait(30)


async def run_case(srv: Server, readers: int, stalled: int) -> tuple[list[float], float, int]:
    idle = [await _stalled(srv.ws_url) for _ in range(stalled)]
    clients = [await connect(srv.ws_url) for _ in range(readers)]
    for ws in clients:
        json.loads(await ws.recv())

    async def follow(ws, job_id_box):
        got = []
        while True:
            f = json.loads(await ws.recv())
            got.append((time.monotonic(), f))
            if f["type"] == "job" and f["job"]["id"] == job_id_box.get("id") and f["job"]["state"] in ENDED:
                return got

    box: dict = {}
    tasks = [asyncio.create_task(follow(ws, box)) for ws in clients]
    async with httpx.AsyncClient(base_url=srv.url) as c:
        job = (await c.post("/jobs", json=line_job("bench", 100.0, 100.0))).json()
    box["id"] = job["id"]
    results = await asyncio.gather(*tasks)
    n_frames = 0
    walls, motions = [], []
    arrivals: dict[float, list[float]] = {}
    for got in results:
        prog = [(w, f["t"]) for w, f in got if f["type"] == "progress" and f["job"] == job["id"]]
        n_frames += len(prog)
        for w, t in prog:
            arrivals.setdefault(t, []).append(w)
        walls.append(prog[-1][0] - prog[0][0])
        motions.append(prog[-1][1] - prog[0][1])
    late = [w - min(ws) for ws in arrivals.values() for w in ws]
    for ws in clients + idle:
        await ws.close()
    return late, statistics.median(walls) / statistics.median(motions), n_frames // max(1, readers)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp, Server(Path(tmp)) as srv:
        print(
            f"{'readers':>8} {'stalled':>8} {'frames/client':>14} {'skew p50 ms':>12} {'skew p99 ms':>12} "
            f"{'wall/motion':>12}"
        )
        for readers, stalled in CASES:
            late, ratio, per_client = asyncio.run(run_case(srv, readers, stalled))
            late.sort()
            p50 = 1000 * statistics.median(late)
            p99 = 1000 * late[min(len(late) - 1, int(0.99 * len(late)))]
            print(f"{readers:8d} {stalled:8d} {per_client:14d} {p50:12.2f} {p99:12.2f} {ratio:12.3f}")


if __name__ == "__main__":
    main()
