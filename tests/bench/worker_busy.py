"""Benchmark of the worker's pacing with the server busy (issue 4), next to a bare 1 kHz loop.

    python tests/bench/worker_busy.py [--seconds 30] [--ws-clients 20] [--poll-hz 20]

1. A bare 1 kHz sleep-and-spin loop in a spawned process set up exactly like a worker, for
   `--seconds`, just before the server starts (the VM's own jitter).
2. `printserver serve --printer ur5.toml` on a free loopback port with a tmp --data folder; once
   its worker is up, a ur5 circle job of about `--seconds` of motion while `--ws-clients`
   websocket clients read every frame of `ws://127.0.0.1:PORT/ws`, and one HTTP client polls the
   job, the job list and the printer at `--poll-hz`, submits a job to the queue every second
   (canceled at the end) and asks for a dry run (`POST /jobs?validate=true`) every second.
The worker's lateness and overruns come from the job report's `timing` (exactly the job's cycles);
the printer resource's `worker.stats` (since the worker started) is printed beside it.
"""

from __future__ import annotations

import argparse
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
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from worker import _fmt, bare, circle_job, nurbs_job  # noqa: E402

from printserver.config import demo_printer  # noqa: E402

ENDED = {"completed", "canceled", "aborted"}
START_TIMEOUT_T = 60.0


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """`printserver serve` with the ur5 demo printer on a free loopback port, in a subprocess."""

    def __init__(self, data: Path) -> None:
        port = free_port()
        self.url, self.ws_url = f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}/ws"
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        env.pop("PRINTSERVER_TOKENS", None)
        env.pop("PRINTSERVER_TOKENS_FILE", None)
        self.log = data / "server.log"
        with open(self.log, "wb") as log:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "printserver.cli",
                    "serve",
                    "--printer",
                    str(REPO / "printserver" / "demo_printers" / "ur5.toml"),
                    "--host",
                    "127.0.0.1",
                    "--port",
                    str(port),
                    "--data",
                    str(data / "spool"),
                ],
                cwd=data,
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
            )

    def __enter__(self) -> Server:
        end = time.monotonic() + START_TIMEOUT_T
        while True:
            if self.proc.poll() is not None:
                raise SystemExit(f"printserver serve exited with {self.proc.returncode}:\n{self.log.read_text()}")
            try:
                if httpx.get(f"{self.url}/printers/ur5", timeout=2.0).json()["worker"]["running"]:
                    return self
            except (httpx.HTTPError, KeyError, ValueError):
                pass
            if time.monotonic() > end:
                self.__exit__()
                raise SystemExit(f"the server's ur5 worker was not up in {START_TIMEOUT_T} s:\n{self.log.read_text()}")
            time.sleep(0.2)

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


async def _reader(ws, counts: list[int], i: int, stop: asyncio.Event) -> None:
    while not stop.is_set():
        try:
            await asyncio.wait_for(ws.recv(), 0.5)
        except TimeoutError:
            continue
        counts[i] += 1


async def busy_run(srv: Server, seconds: float, ws_clients: int, poll_hz: float) -> dict:
    printer = demo_printer("ur5")
    main_doc = circle_job(printer, seconds)
    small_doc = nurbs_job(printer, size=5.0)
    clients = [await connect(srv.ws_url, max_size=None) for _ in range(ws_clients)]
    for ws in clients:
        json.loads(await ws.recv())  # the snapshot
    frames = [0] * ws_clients
    stop = asyncio.Event()
    readers = [asyncio.create_task(_reader(ws, frames, i, stop)) for i, ws in enumerate(clients)]
    latency: list[float] = []
    queued: list[int] = []
    async with httpx.AsyncClient(base_url=srv.url, timeout=30.0) as c:

        async def timed(method: str, url: str, **kw) -> httpx.Response:
            t0 = time.perf_counter()
            r = await c.request(method, url, **kw)
            latency.append(time.perf_counter() - t0)
            return r

        r = await timed("POST", "/jobs", json=main_doc)
        if r.status_code != 201:
            raise SystemExit(f"the ur5 job was refused: {r.status_code} {r.text}")
        job_id = r.json()["id"]
        t0 = time.monotonic()
        deadline = t0 + 3 * seconds + 60.0
        last_submit = t0
        job = r.json()
        while job["state"] not in ENDED:
            if time.monotonic() > deadline:
                raise SystemExit(f"the ur5 job did not end in {deadline - t0:.0f} s (state {job['state']})")
            await asyncio.sleep(1.0 / poll_hz)
            job = (await timed("GET", f"/jobs/{job_id}")).json()
            await timed("GET", "/jobs")
            await timed("GET", "/printers/ur5")
            if time.monotonic() - last_submit >= 1.0:
                last_submit = time.monotonic()
                q = await timed("POST", "/jobs", json=small_doc | {"name": f"busy-{len(queued)}"})
                if q.status_code == 201:
                    queued.append(q.json()["id"])
                await timed("POST", "/jobs", params={"validate": "true"}, json=small_doc)
        stop.set()
        await asyncio.gather(*readers)
        for ws in clients:
            await ws.close()
        for k in queued:
            await c.post(f"/jobs/{k}/cancel")
        stats = (await c.get("/printers/ur5")).json()["worker"]["stats"]
    timing = (job.get("report") or {}).get("timing")
    if timing is None:
        raise SystemExit(f"the job ended {job['state']} ({job.get('state_reason')}) without a timing report")
    latency.sort()
    return {
        "timing": timing,
        "state": job["state"],
        "duration_s": job["report"].get("duration_s"),
        "worker_stats": stats,
        "frames_per_client": statistics.median(frames),
        "requests": len(latency),
        "http_ms_p50": 1000 * statistics.median(latency),
        "http_ms_p99": 1000 * latency[min(len(latency) - 1, int(0.99 * len(latency)))],
        "submitted": len(queued),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="length of the bare loop and of the job's motion")
    ap.add_argument("--ws-clients", type=int, default=20)
    ap.add_argument("--poll-hz", type=float, default=20.0, help="rounds of GET job, jobs, printer per second")
    ap.add_argument("--spin-us", type=float, default=100.0, help="the bare loop's spin before each deadline")
    a = ap.parse_args()
    b = bare(a.seconds, a.spin_us * 1e-6)
    with tempfile.TemporaryDirectory() as tmp, Server(Path(tmp)) as srv:
        w = asyncio.run(busy_run(srv, a.seconds, a.ws_clients, a.poll_hz))
    t = w["timing"] | {"realtime": w["timing"].get("realtime", b["realtime"])}
    print(_fmt("bare", b))
    print(_fmt("busy", t) + f"  job {w['state']} in {w['duration_s']} s")
    ratio = t["lateness_us"]["p99"] / b["lateness_us"]["p99"] if b["lateness_us"]["p99"] else float("nan")
    print(f"ratio busy worker/bare lateness p99: {ratio:.2f}")
    print(
        f"load: {a.ws_clients} websocket clients, {w['frames_per_client']:.0f} frames each (median); "
        f"{w['requests']} HTTP requests, {w['http_ms_p50']:.1f} ms p50 / {w['http_ms_p99']:.1f} ms p99; "
        f"{w['submitted']} jobs queued and canceled, as many dry runs"
    )
    print(f"printer worker.stats since start: {json.dumps(w['worker_stats'])}")


if __name__ == "__main__":
    main()
