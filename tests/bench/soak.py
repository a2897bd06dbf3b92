"""Soak (issue 14): a real server under steady mixed load for 10 minutes, and what it cost.

Run: `.venv/bin/python tests/bench/soak.py [--duration S] [--interval S] [--clients N] [--queue N]`
(10 minutes of load by default, plus about a minute to start, fill the queue and stop).

The server is `printserver serve` in its own process (tests/live_server.py: the demo cartesian
and two-link printers, a real worker process each, tokens, a fresh spool). Every client runs in
this one asyncio loop, so the bench costs one core at most and the server is what is loaded:
- `--clients` websocket clients (100) read every frame of `WS /ws`. The worker makes `progress`
  frames at about 50 Hz while a job runs (contract 4.6), so a client can read ~50 a second; what
  each gets is printed (a server that falls behind coalesces a client's progress frames). Each
  client is also pinged in turn.
- `--queue` jobs (1000) wait on the cartesian printer: submitted over HTTP four at a time, then
  topped up once a second as jobs end, so that the printer always runs one job (along x and
  back, about 10 s each) with the queue behind it. The two-link arm's worker idles beside it.
- A hostile client sends the requests of issue 14 one at a time, with `--hostile-pause`
  between them, over and over: JSON nested 1000 deep, a body just under the size limit and one
  over it, wrong content types (an emergency stop among them), a foreign Origin or Host, NaN and
  out-of-range numbers, control characters in names and keys, malformed G-code, no token or a
  viewer's, and websockets from a foreign origin or host, with a wrong token, or sending junk.
  Each must get the status (or close code) the contract gives it.
- A reader asks `GET /printers/cartesian` once a second: its latency, and whether the machine
  is busy.

Printed every `--interval` s: resident memory (RSS) of the server process, of each worker and of
the helper processes together (every other process under the server: the door's, the dry run's),
their CPU and this bench's, jobs completed and queued, progress frames per client per second,
the frame latency of the jobs settled since the last line, the reads' p99, and the machine's
load average (these machines are shared: the figures move with it). At the end the totals, then
one JSON line with the key figures.

Frame latency: frames carry no send time, only `t`, the motion time of their job, so it is taken
from t. For each job, arrival - t of every progress frame at every client: it is the job's start
plus any stretch of the worker's pacing so far (the worker re-anchors its clock after an overrun,
so the stretch only grows) plus that frame's delay. A frame's latency is its arrival - t over the
least arrival - t of that job's frames at or after its t, at any client: queueing in the server,
the fan-out to the other clients and this loop's own delay (printed as the bench loop's lag),
without the stretch. A delay that outlasts an overrun is cut by that overrun's stretch, so the
figure may err low by the stretches. Beside it, the websocket ping round trip, which the
server's event loop answers itself.

Targets (exit status 1 when one is missed): no job aborted, no job stopped (a fault, a limit or
an emergency stop let through), no request answered 5xx, none left unanswered (a transport error
or a timeout), and every hostile request answered as the contract says.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import resource
import sys
import tempfile
import time
from array import array
from collections import Counter
from collections.abc import Awaitable, Callable
from pathlib import Path

import httpx
import numpy as np
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus, WebSocketException

from printserver.api.serve import max_body_from_env

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))
from hostile import DEEP, empty_moves, hostile_requests  # noqa: E402
from live import ENDED, line_job  # noqa: E402
from live_server import OPERATOR_TOKEN, VIEWER_TOKEN, LiveServer  # noqa: E402
from proc_stats import cpu_t, descendants, rss_bytes  # noqa: E402

PRINTER = "cartesian"
# A job: 200 mm along x and back at 40 mm/s, about 10 s. Slow rather than long: the door's check
# costs with the path's length (a 2400 mm job took it 8 times as long), the dry run with the time.
JOB_LENGTH_D, JOB_FEED_V = 200.0, 40.0
SUBMITTERS = 4  # submissions in flight while the queue fills: with the hostile one, below the door's 8 waiting
READ_EVERY_T = 1.0
PING_EVERY_T = 0.05  # one client at a time: each is pinged every clients * this
LAG_EVERY_T = 0.1
SETTLE_T = 3.0  # s after a job's end before its frames are taken as all arrived
TIMEOUT_T = 60.0  # s any request may take: twice the door's limit of 30 s
EVIL = "http://evil.example"
OP = {"Authorization": f"Bearer {OPERATOR_TOKEN}"}
JSON = {"Content-Type": "application/json"}
MB = 1024 * 1024


def pct(xs, q: float) -> float:
    return float(np.percentile(xs, q)) if len(xs) else float("nan")


# --- what the hostile client sends --------------------------------------------------------------


def hostile_cases(limit: int) -> list[tuple[str, str, str, dict, int | None]]:
    """(label, method, url, httpx keywords, the status it must get; None: any 4xx)."""

    def case(label, want, url="/jobs", content=None, headers=OP | JSON, method="POST"):
        return (label, method, url, {"headers": headers} | ({} if content is None else {"content": content}), want)

    def doc(**fields) -> str:
        return json.dumps(line_job("hostile") | fields)

    job, estop, gcode = doc(), f"/printers/{PRINTER}/estop", f"/gcode?printer={PRINTER}"
    override = f"/printers/{PRINTER}/override"
    text, form = {"Content-Type": "text/plain"}, {"Content-Type": "application/x-www-form-urlencoded"}
    viewer = {"Authorization": f"Bearer {VIEWER_TOKEN}"}
    cases = [
        (f"issue 14's 500: {m} {url[:40]}", m, url, kw | {"headers": OP | kw.get("headers", {})}, None)
        for m, url, kw in hostile_requests()
    ]
    cases += [
        case("empty moves just under the body limit", 422, content=empty_moves(limit - 64)),
        case("a body over the limit", 413, content=b" " * (limit + 1)),
        case("a job as text/plain", 415, content=job, headers=OP | text),
        case("a job as a form", 415, content=job, headers=OP | form),
        case("a job with no content type", 415, content=job.encode(), headers=OP | {"Content-Type": ""}),
        case("an emergency stop as a form", 415, estop, b"x=1", OP | form),
        case("a job from a foreign origin", 403, content=job, headers=OP | JSON | {"Origin": EVIL}),
        case("a job from origin null", 403, content=job, headers=OP | JSON | {"Origin": "null"}),
        case("an emergency stop from a foreign origin", 403, estop, headers=OP | {"Origin": EVIL}),
        case("a read for a foreign Host", 400, "/printers", headers={"Host": "evil.example"}, method="GET"),
        case("a pause for a foreign Host", 400, f"/printers/{PRINTER}/pause", headers=OP | {"Host": "evil.example:80"}),
        case("feed NaN", 422, content=doc(feed=float("nan"))),
        case("feed Infinity", 422, content=doc(feed=float("inf"))),
        case("feed 1e-320", 422, content=doc(feed=1e-320)),
        case("feed NaN, validate", 422, "/jobs?validate=true", doc(feed=float("nan"))),
        case("a move's feed 1e-6", 422, content=doc(moves=[{"type": "line", "to": [5.0, 0, 0], "feed": 1e-6}])),
        case("a point at 1e308", 422, content=doc(moves=[{"type": "line", "to": [1e308, 0, 0]}])),
        case(
            "an arc of 10**12 turns",
            422,
            content=doc(moves=[{"type": "arc", "to": [0, 0, 0], "center": [5.0, 0, 0], "turns": 10**12}]),
        ),
        case("start outside the joint limits", 422, content=doc(start={"joints": [9999.0, 0.0, 0.0]})),
        case("NUL in the name", 422, content=doc(name="nul\u0000name")),
        case("an escape sequence in the name", 422, content=doc(name="esc\u001b[2Jname")),
        case("a tab in the Idempotency-Key", 422, content=job, headers=OP | JSON | {"Idempotency-Key": "a\tb"}),
        case("override NaN", 422, override, '{"feed": NaN}', method="PUT"),
        case("override -1", 422, override, '{"feed": -1}', method="PUT"),
        case("G-code: a feed move with no feed", 422, gcode, "G21 G90\nG1 X10 Y10\n", OP | text),
        case("G-code: an arc without a centre", 422, gcode, "G21 G90 F600\nG2 X10 Y0\n", OP | text),
        case("G-code: bad syntax", 422, gcode, "G21\nG1 X[1+ F600\n", OP | text),
        case("G-code: O-word control flow", 422, gcode, "O100 while [1]\nG1 X1 F600\nO100 endwhile\n", OP | text),
        case("G-code: not UTF-8", 422, gcode, b"G1 X\xff\n", OP | text),
        case("G-code: 8 MB that is not UTF-8", 422, gcode, b"\xff" * (8 * MB), OP | text),
        case("a job with no token", 401, content=job, headers=JSON),
        case("a job with a wrong token", 401, content=job, headers=JSON | {"Authorization": "Bearer nope"}),
        case("a job with a viewer's token", 403, content=job, headers=JSON | viewer),
        case("an emergency stop with a viewer's token", 403, estop, headers=viewer),
    ]
    return cases


async def ws_refusal(url: str, **kw) -> int:
    """The HTTP status of a websocket handshake the server must refuse (101: it did not)."""
    try:
        async with connect(url, open_timeout=TIMEOUT_T, **kw):
            return 101
    except InvalidStatus as e:
        return e.response.status_code


async def ws_close_code(url: str, junk: str | None = None, n_junk: int = 0) -> int:
    """The close code of a websocket the server must close, after the snapshot and `n_junk` messages
    `junk`; 0 when it stays open."""
    async with connect(url, open_timeout=TIMEOUT_T, max_size=None) as ws:
        try:
            await asyncio.wait_for(ws.recv(), TIMEOUT_T)
            for _ in range(n_junk):
                await ws.send(junk)
            while True:  # the error frames the junk earns, until the close
                await asyncio.wait_for(ws.recv(), TIMEOUT_T)
        except ConnectionClosed:
            return ws.close_code or 0
        except TimeoutError:
            return 0


def ws_cases(ws_url: str) -> list[tuple[str, Callable[[], Awaitable[int]], int]]:
    """(label, a coroutine function giving the status or close code, the one it must be)."""
    viewer = f"{ws_url}?token={VIEWER_TOKEN}"
    return [
        ("a websocket from a foreign origin", lambda: ws_refusal(viewer, origin=EVIL), 403),
        (
            "a websocket for a foreign Host",
            lambda: ws_refusal(viewer, additional_headers={"Host": "evil.example"}),
            400,
        ),
        ("a websocket with a wrong token", lambda: ws_close_code(f"{ws_url}?token=nope"), 4401),
        # The server closes the 21st unreadable message's socket (contract 4.6).
        ("a websocket sending nested JSON", lambda: ws_close_code(viewer, "[" * DEEP + "]" * DEEP, 25), 1008),
    ]


# --- the tally ----------------------------------------------------------------------------------


class Tally:
    """Everything counted, from every client."""

    def __init__(self, clients: int) -> None:
        self.by_status: Counter[tuple[str, int]] = Counter()  # (who, status)
        self.failures: list[str] = []  # 5xx and unanswered requests, as they came
        self.server_errors = 0
        self.unanswered = 0
        self.hostile_wrong: Counter[str] = Counter()  # label -> times answered otherwise
        self.hostile_got: dict[str, Counter] = {}
        self.reads_t: list[float] = []
        self.busy: list[bool] = []
        self.worker_pids: dict[str, set[int]] = {}
        self.printer_stops: Counter[str] = Counter()  # the printer's state_reason while not idle or processing
        # Frames and websockets.
        self.progress = 0
        self.per_client = [0] * clients  # progress frames
        self.distinct = 0  # progress frames that reached at least one client, of settled jobs
        self.motion_t = 0.0  # s of motion those jobs' frames spanned
        self.no_t = 0
        self.open: dict[int, tuple[array, array]] = {}  # job -> t and arrival - t of its frames, every client
        self.floor: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # settled job -> t, least arrival - t from t on
        self.ended_at: dict[int, float] = {}
        self.job_states: Counter[str] = Counter()  # ended jobs, as their frames said
        self.snapshots: Counter[str] = Counter()  # "resync" for those sent instead of frames a client missed
        self.settled: list[np.ndarray] = []  # frame latencies, s, a chunk per printed line
        self.since_line: list[np.ndarray] = []
        self.pings: list[float] = []
        self.ping_timeouts = 0
        self.drops: Counter[str] = Counter()
        self.lags: list[float] = []

    async def send(self, who: str, http: httpx.AsyncClient, method: str, url: str, **kw) -> httpx.Response | None:
        try:
            r = await http.request(method, url, **kw)
        except httpx.TransportError as e:
            self.unanswered += 1
            self.failures.append(f"{who} {method} {url[:60]}: no answer: {type(e).__name__} {e}")
            return None
        self.by_status[(who, r.status_code)] += 1
        if r.status_code >= 500:
            self.server_errors += 1
            self.failures.append(f"{who} {method} {url[:60]}: {r.status_code} {r.text[:300]}")
        return r

    def hostile(self, label: str, got: int, want: int | None) -> None:
        self.hostile_got.setdefault(label, Counter())[got] += 1
        if not (400 <= got < 500 if want is None else got == want):
            self.hostile_wrong[label] += 1

    def frame(self, client: int, raw: str | bytes, now: float) -> None:
        f = json.loads(raw)
        kind = f["type"]
        if kind == "progress":
            self.progress += 1
            self.per_client[client] += 1
            if f.get("t") is None:
                self.no_t += 1
                return
            job, t = f["job"], f["t"]
            if job in self.floor:  # a straggler of a settled job
                ts, floor = self.floor[job]
                i = min(int(np.searchsorted(ts, t)), len(ts) - 1)
                self.since_line.append(np.array([now - t - floor[i]], np.float32))
            else:
                ts, lates = self.open.setdefault(job, (array("d"), array("d")))
                ts.append(t)
                lates.append(now - t)
        elif kind == "job":
            job = f["job"]
            if job["state"] in ENDED and job["id"] not in self.ended_at:
                self.ended_at[job["id"]] = now
                self.job_states[job["state"]] += 1
        elif kind == "snapshot":
            self.snapshots["resync" if f.get("resync") else "snapshot"] += 1

    def settle(self, now: float, everything: bool = False) -> None:
        """Turn the frames of jobs ended SETTLE_T ago (or all, at the end) into latencies."""
        for job in list(self.open):
            if everything or now - self.ended_at.get(job, now) > SETTLE_T:
                ts, lates = (np.frombuffer(a, dtype=np.float64) for a in self.open.pop(job))
                order = np.argsort(ts, kind="stable")
                ts, lates = ts[order], lates[order]
                # Each frame went to every client: the least arrival of each t first, then from each t on.
                uniq, first = np.unique(ts, return_index=True)
                floor = np.minimum.accumulate(np.minimum.reduceat(lates, first)[::-1])[::-1]
                self.floor[job] = (uniq, floor)
                self.distinct += len(uniq)
                self.motion_t += float(uniq[-1] - uniq[0])
                self.since_line.append((lates - floor[np.searchsorted(uniq, ts)]).astype(np.float32))

    def take_line(self) -> np.ndarray:
        out = np.concatenate(self.since_line) if self.since_line else np.zeros(0, np.float32)
        self.settled.append(out)
        self.since_line = []
        return out


# --- the clients --------------------------------------------------------------------------------


async def watch(url: str, slot: list, i: int, tally: Tally, stop: asyncio.Event) -> None:
    """One websocket client, reading every frame; it comes back after a drop."""
    while not stop.is_set():
        try:
            # Snapshots carry every job not ended (the whole queue): far over the default 1 MiB.
            async with connect(url, open_timeout=TIMEOUT_T, max_size=None) as ws:
                slot[i] = ws
                with contextlib.suppress(ConnectionClosed):
                    async for raw in ws:
                        tally.frame(i, raw, time.monotonic())
            if not stop.is_set():
                tally.drops[f"closed {ws.close_code}: {ws.close_reason}"] += 1
        except (OSError, WebSocketException, TimeoutError) as e:
            tally.drops[f"cannot connect: {type(e).__name__}"] += 1
        finally:
            slot[i] = None
        if not stop.is_set():
            await asyncio.sleep(1.0)


async def ping(slot: list, tally: Tally, stop: asyncio.Event) -> None:
    i = 0
    while not stop.is_set():
        await asyncio.sleep(PING_EVERY_T)
        ws, i = slot[i % len(slot)], i + 1
        if ws is None:
            continue
        try:
            tally.pings.append(await asyncio.wait_for(await ws.ping(), TIMEOUT_T))
        except TimeoutError:
            tally.ping_timeouts += 1
        except ConnectionClosed:
            pass  # watch() counts it


async def loop_lag(tally: Tally, stop: asyncio.Event) -> None:
    """How late this loop wakes: the part of every latency above that is the bench's own."""
    while not stop.is_set():
        t0 = time.monotonic()
        await asyncio.sleep(LAG_EVERY_T)
        tally.lags.append(time.monotonic() - t0 - LAG_EVERY_T)


class Jobs:
    def __init__(self, http: httpx.AsyncClient, tally: Tally, queue: int, seed: int = 14) -> None:
        self.http, self.tally, self.queue = http, tally, queue
        self.rng = random.Random(seed)
        self.n = 0
        self.queued = self.most_queued = 0  # pending on the printer, as last read and at most
        self.filled = False

    async def submit(self) -> None:
        self.n += 1
        # Priorities at random: the queue is reordered by almost every submission.
        doc = line_job(f"soak-{self.n}", JOB_LENGTH_D, JOB_FEED_V, priority=self.rng.randint(1, 100))
        await self.tally.send("submit", self.http, "POST", "/jobs", json=doc, headers=OP)

    async def fill(self, stop: asyncio.Event) -> None:
        async def one_by_one() -> None:
            while self.n < self.queue + 1 and not stop.is_set():  # the one that runs, and the queue behind it
                await self.submit()

        await asyncio.gather(*(one_by_one() for _ in range(SUBMITTERS)))
        self.filled = True

    async def tend(self, stop: asyncio.Event) -> None:
        """Once a second: read the printer (how long that takes, whether it is busy); once the queue
        is full, top it up."""
        while not stop.is_set():
            t0 = time.monotonic()
            r = await self.tally.send("read", self.http, "GET", f"/printers/{PRINTER}")
            if r is not None and r.status_code == 200:
                self.tally.reads_t.append(time.monotonic() - t0)
                p = r.json()
                self.queued = p["queued"]
                self.most_queued = max(self.most_queued, self.queued)
                self.tally.busy.append(p["state"] == "processing")
                self.tally.worker_pids.setdefault(PRINTER, set()).add(p["worker"]["pid"])
                if p["state"] not in ("idle", "processing"):
                    self.tally.printer_stops[f"{p['state']}: {p['state_reason']}"] += 1
                for _ in range(max(0, self.queue - self.queued) if self.filled else 0):
                    await self.submit()
            await asyncio.sleep(max(0.0, READ_EVERY_T - (time.monotonic() - t0)))


async def hostile(http, cases: list, sockets: list, tally: Tally, pause_t: float, stop: asyncio.Event) -> None:
    while not stop.is_set():
        for label, method, url, kw, want in cases:
            if stop.is_set():
                return
            r = await tally.send("hostile", http, method, url, **kw)
            if r is not None:
                tally.hostile(label, r.status_code, want)
            await asyncio.sleep(pause_t)
        for label, run, want in sockets:
            if stop.is_set():
                return
            try:
                got = await run()
            except InvalidStatus as e:
                got = e.response.status_code
            except (OSError, WebSocketException, TimeoutError) as e:
                tally.unanswered += 1
                tally.failures.append(f"hostile {label}: no answer: {type(e).__name__} {e}")
                continue
            tally.by_status[("hostile-ws", got)] += 1
            tally.hostile(label, got, want)
            await asyncio.sleep(pause_t)


# --- memory and CPU -----------------------------------------------------------------------------


class Processes:
    """The server's process tree, by role: the server, each printer's worker, the helpers."""

    def __init__(self, server_pid: int, workers: dict[str, int]) -> None:
        self.pid = server_pid
        self.cpu0: dict[int, float] = {}
        self.t0, self.bench0 = time.monotonic(), self._bench_cpu()
        self.rows: list[dict] = []
        self._roles(workers)  # where the first sample's CPU shares start from

    @staticmethod
    def _bench_cpu() -> float:
        u = resource.getrusage(resource.RUSAGE_SELF)
        return u.ru_utime + u.ru_stime

    def _roles(self, workers: dict[str, int]) -> dict[str, tuple[float, float, int]]:
        """role -> (MB, CPU s since the last call, processes)."""
        roles: dict[str, tuple[float, float, int]] = {}
        by_pid = {pid: name for name, pid in workers.items()}
        for pid in [self.pid, *descendants(self.pid)]:
            role = "server" if pid == self.pid else by_pid.get(pid, "helpers")
            try:
                rss, cpu = rss_bytes(pid), cpu_t(pid)
            except OSError:  # it ended meanwhile: a helper replaced
                continue
            mb, used, n = roles.get(role, (0.0, 0.0, 0))
            roles[role] = (mb + rss / MB, used + cpu - self.cpu0.get(pid, 0.0), n + 1)
            self.cpu0[pid] = cpu
        return roles

    def sample(self, workers: dict[str, int]) -> dict[str, tuple[float, float, int]]:
        """role -> (MB, % of one core since the last sample, processes); "bench" is this process."""
        roles, now, bench = self._roles(workers), time.monotonic(), self._bench_cpu()
        wall = now - self.t0
        row = {role: (mb, 100 * used / wall, n) for role, (mb, used, n) in roles.items()}
        row["bench"] = (0.0, 100 * (bench - self.bench0) / wall, 1)
        self.t0, self.bench0 = now, bench
        self.rows.append(row)
        return row


# --- the run ------------------------------------------------------------------------------------


class Lines:
    """The line printed every interval."""

    def __init__(self, tally: Tally, procs: Processes, jobs: Jobs, names: list[str], clients: int) -> None:
        self.tally, self.procs, self.jobs, self.names, self.clients = tally, procs, jobs, names, clients
        self.start = self.t = time.monotonic()
        self.progress = self.reads = 0

    def header(self) -> None:
        print(
            f"{'t s':>5} {'server MB':>9} "
            + " ".join(f"{n + ' MB':>12}" for n in self.names)
            + f" {'helpers MB':>13}  {'CPU % server/workers/helpers/bench':>34} {'done':>5} {'queued':>6}"
            f" {'frames/s':>8} {'lat p50/p99 ms':>15} {'read p99 ms':>11} {'5xx':>4} {'load':>5}",
            flush=True,
        )

    def line(self, workers: dict[str, int]) -> None:
        tally, row = self.tally, self.procs.sample(workers)
        now = time.monotonic()
        tally.settle(now)
        lat = tally.take_line() * 1000
        rate = (tally.progress - self.progress) / self.clients / max(1e-9, now - self.t)
        self.progress, self.t = tally.progress, now
        reads, self.reads = np.array(tally.reads_t[self.reads :]) * 1000, len(tally.reads_t)
        helpers = row.get("helpers", (0.0, 0.0, 0))
        cpu = f"{row['server'][1]:.0f}/{sum(row.get(n, (0, 0, 0))[1] for n in self.names):.0f}/{helpers[1]:.0f}"
        print(
            f"{now - self.start:5.0f} {row['server'][0]:9.1f} "
            + " ".join(f"{row.get(n, (0.0,))[0]:12.1f}" for n in self.names)
            + f" {helpers[0]:8.1f} ({helpers[2]})  {cpu + '/' + format(row['bench'][1], '.0f'):>34}"
            f" {sum(tally.job_states.values()):5d} {self.jobs.queued:6d} {rate:8.1f}"
            f" {pct(lat, 50):7.1f}/{pct(lat, 99):<7.1f} {pct(reads, 99):11.0f} {tally.server_errors:4d}"
            f" {os.getloadavg()[0]:5.1f}",
            flush=True,
        )


async def soak(server: LiveServer, args) -> dict:
    tally, stop = Tally(args.clients), asyncio.Event()
    ws_url = server.url.replace("http://", "ws://") + "/ws"
    # Built before any client runs: the biggest bodies take this loop most of a second.
    cases = hostile_cases(max_body_from_env())  # the limit the server read from the same environment
    async with (
        httpx.AsyncClient(base_url=server.url, timeout=TIMEOUT_T) as http,
        httpx.AsyncClient(base_url=server.url, timeout=TIMEOUT_T) as rogue,
    ):

        async def workers() -> dict[str, int]:
            r = await tally.send("read", http, "GET", "/printers")
            out = {p["name"]: p["worker"]["pid"] for p in r.json()} if r is not None and r.status_code == 200 else {}
            for name, pid in out.items():
                tally.worker_pids.setdefault(name, set()).add(pid)
            return out

        jobs = Jobs(http, tally, args.queue)
        pids = await workers()
        lines = Lines(tally, Processes(server.proc.pid, pids), jobs, sorted(pids), args.clients)
        slot: list = [None] * args.clients
        tasks = [
            asyncio.create_task(watch(f"{ws_url}?token={VIEWER_TOKEN}", slot, i, tally, stop))
            for i in range(args.clients)
        ]
        tasks += [asyncio.create_task(ping(slot, tally, stop)), asyncio.create_task(loop_lag(tally, stop))]
        while sum(ws is not None for ws in slot) < args.clients and time.monotonic() - lines.start < TIMEOUT_T:
            await asyncio.sleep(0.1)
        print(f"{sum(ws is not None for ws in slot)} websocket clients in {time.monotonic() - lines.start:.1f} s")
        tasks += [
            asyncio.create_task(hostile(rogue, cases, ws_cases(ws_url), tally, args.hostile_pause, stop)),
            asyncio.create_task(jobs.tend(stop)),
        ]
        fill_t, full = time.monotonic(), None
        filling = asyncio.create_task(jobs.fill(stop))
        lines.header()
        lines.line(await workers())
        next_line, end = lines.start + args.interval, lines.start + args.duration
        while (now := time.monotonic()) < end:
            if filling is not None and filling.done():
                filling.result()
                filling = None
                print(f"  {jobs.n} jobs submitted in {now - fill_t:.0f} s: one runs, the rest wait", flush=True)
                # Where the figures with the queue full begin: the next line, its latencies, reads.
                full = {"row": len(lines.procs.rows), "lat": len(tally.settled), "reads": len(tally.reads_t)}
            if now >= next_line:
                lines.line(await workers())
                next_line += args.interval
            await asyncio.sleep(min(0.5, max(0.0, min(end, next_line) - now)))
        stop.set()
        lines.line(await workers())
        soak_t = time.monotonic() - lines.start
        await asyncio.gather(*(ws.close() for ws in slot if ws is not None), return_exceptions=True)
        # The requests in flight are answered, not cut: a client hanging up is not what is measured.
        tasks += [filling] if filling is not None else []
        done, left = await asyncio.wait(tasks, timeout=TIMEOUT_T)
        for t in left:
            t.cancel()
        for t in done:
            if t.exception() is not None:  # a client that died of its own fault: the figures lack it
                raise t.exception()
        tally.settle(time.monotonic(), everything=True)
        tally.take_line()

        # The spool's own account, before the server stops (a shutdown aborts the job on the machine).
        ended = {}
        for state in ("completed", "aborted", "stopped", "canceled"):
            r = await tally.send("read", http, "GET", "/jobs", params={"state": state, "limit": 100000})
            ended[state] = r.json() if r is not None and r.status_code == 200 else []
    return {
        "tally": tally,
        "rows": lines.procs.rows,
        "ended": ended,
        "soak_t": soak_t,
        "names": lines.names,
        "submitted": jobs.n,
        "most_queued": jobs.most_queued,
        "full": full if full is not None and full["row"] < len(lines.procs.rows) else None,
    }


def tracebacks(log: str) -> dict[str, tuple[int, list[str]]]:
    """The log's tracebacks by their last line (the exception): how many, and the first one whole."""
    lines, out = log.splitlines(), {}
    for i, line in enumerate(lines):
        if line.startswith("Traceback (most recent call last)"):
            j = i + 1
            while j < len(lines) and lines[j][:1] in (" ", "\t"):
                j += 1
            last = lines[j] if j < len(lines) else "(the log ends)"
            n, block = out.get(last, (0, lines[max(0, i - 1) : j + 1]))
            out[last] = (n + 1, block)
    return out


def report(out: dict, server: LiveServer, args) -> bool:
    """Prints the figures; whether every target was met."""
    tally: Tally = out["tally"]
    rows = out["rows"]
    ended = out["ended"]
    full = out["full"]  # where the samples with the queue full begin, if it filled

    def ms(xs) -> np.ndarray:
        return np.concatenate(xs) * 1000 if len(xs) else np.zeros(0)

    lat = ms(tally.settled)
    lat_full = ms(tally.settled[full["lat"] :]) if full else None
    print()
    print("memory, RSS MB: first / last / max sample" + ("" if full is None else "; growth since the queue was full"))
    for role in ["server", *out["names"], "helpers"]:
        mb = [r[role][0] for r in rows if role in r]
        if mb:
            grown = "" if full is None else f"; {rows[-1][role][0] - rows[full['row']][role][0]:+.1f}"
            print(f"  {role:>10}: {mb[0]:7.1f} / {mb[-1]:7.1f} / {max(mb):7.1f}{grown}")
    busy_r = sum(tally.busy) / max(1, len(tally.busy))
    frames_r = tally.progress / args.clients / max(1e-9, busy_r * out["soak_t"])
    per = tally.per_client
    print(
        f"websocket: {args.clients} clients, {tally.progress} progress frames, {frames_r:.1f} per client per s of "
        f"motion (the worker makes about 50); per client min {min(per)}, median {int(np.median(per))}, max "
        f"{max(per)}; {tally.distinct / max(1e-9, tally.motion_t):.1f} distinct frames per s of motion reached a client"
    )
    print(
        f"  frame latency (from each frame's motion time t, over the least of its job from t on): median "
        f"{pct(lat, 50):.1f} ms, p99 {pct(lat, 99):.1f} ms, max {lat.max() if len(lat) else float('nan'):.1f} ms, "
        f"over {len(lat)} frames"
        + (
            ""
            if lat_full is None
            else f"; with the queue full median {pct(lat_full, 50):.1f}, p99 {pct(lat_full, 99):.1f}"
        )
    )
    pings = np.array(tally.pings) * 1000
    lags = np.array(tally.lags) * 1000
    print(
        f"  ping round trip median {pct(pings, 50):.1f} ms, p99 {pct(pings, 99):.1f} ms ({len(pings)} pings, "
        f"{tally.ping_timeouts} unanswered); this loop's lag median {pct(lags, 50):.1f} ms, p99 "
        f"{pct(lags, 99):.1f} ms, max {lags.max() if len(lags) else float('nan'):.0f} ms; clients dropped: "
        f"{dict(tally.drops) or 0}; snapshots {dict(tally.snapshots)}"
        + (f"; {tally.no_t} frames without t" if tally.no_t else "")
    )
    timings = [j["report"]["timing"] for j in ended["completed"] if (j.get("report") or {}).get("timing")]
    cycles = sum(t["cycles"] for t in timings)
    print(
        f"jobs: {len(ended['completed'])} completed, {len(ended['aborted'])} aborted (target 0), "
        f"{len(ended['stopped'])} stopped (target 0), {len(ended['canceled'])} canceled; {out['submitted']} "
        f"submitted, at most {out['most_queued']} queued (kept at {args.queue} once full); the machine busy "
        f"{100 * busy_r:.0f} % of the reads; worker restarts: {sum(len(p) - 1 for p in tally.worker_pids.values())}"
    )
    if timings:
        print(
            f"  the worker's pacing over the completed jobs: {sum(t['overruns'] for t in timings)} overruns in "
            f"{cycles} cycles, lateness p99 up to {max(t['lateness_us']['p99'] for t in timings):.0f} us, max "
            f"{max(t['lateness_us']['max'] for t in timings):.0f} us"
        )
    for j in ended["aborted"] + ended["stopped"]:
        print(f"  job {j['id']} {j['state']}: {j['state_reason']}")
    for reason, n in tally.printer_stops.items():
        print(f"  the printer was {reason} ({n} reads)")
    reads = np.array(tally.reads_t) * 1000
    reads_full = reads[full["reads"] :] if full else None
    print(
        f"GET /printers/{PRINTER}: median {pct(reads, 50):.1f} ms, p99 {pct(reads, 99):.1f} ms, max "
        f"{reads.max() if len(reads) else float('nan'):.0f} ms"
        + (
            ""
            if reads_full is None
            else f"; with the queue full median {pct(reads_full, 50):.1f}, p99 {pct(reads_full, 99):.1f}"
        )
    )
    by_who: dict[str, Counter] = {}
    for (who, status), n in sorted(tally.by_status.items()):
        by_who.setdefault(who, Counter())[status] = n
    print("requests by status: " + "; ".join(f"{who} {dict(c)}" for who, c in by_who.items()))
    print(
        f"5xx: {tally.server_errors} (target 0); unanswered: {tally.unanswered} (target 0); hostile requests "
        f"answered otherwise than the contract says: {sum(tally.hostile_wrong.values())} (target 0)"
    )
    for label, n in tally.hostile_wrong.items():
        print(f"  {label}: {n} times; answers {dict(tally.hostile_got[label])}")
    for f in tally.failures[:10]:
        print(f"  {f}")
    errors = tracebacks(server.log.read_text(errors="replace"))
    print(f"server log: {sum(n for n, _ in errors.values())} tracebacks")
    for last, (n, block) in errors.items():
        print(f"  {n} times: {last}\n    " + "\n    ".join(block[-16:]))
    met = (
        not ended["aborted"]
        and not ended["stopped"]
        and tally.server_errors == 0
        and tally.unanswered == 0
        and not tally.hostile_wrong
    )
    mem = {role: [round(r[role][0], 1) for r in rows if role in r] for role in ["server", *out["names"], "helpers"]}
    print(
        json.dumps(
            {
                "duration_t": round(out["soak_t"]),
                "clients": args.clients,
                "frame_latency_ms": {"median": round(pct(lat, 50), 2), "p99": round(pct(lat, 99), 2)},
                "frame_latency_full_ms": None
                if lat_full is None
                else {"median": round(pct(lat_full, 50), 2), "p99": round(pct(lat_full, 99), 2)},
                "ping_ms": {"median": round(pct(pings, 50), 2), "p99": round(pct(pings, 99), 2)},
                "frames_per_client_s": round(frames_r, 1),
                "read_ms": {"median": round(pct(reads, 50), 1), "p99": round(pct(reads, 99), 1)},
                "jobs_completed": len(ended["completed"]),
                "jobs_aborted": len(ended["aborted"]),
                "jobs_stopped": len(ended["stopped"]),
                "server_errors": tally.server_errors,
                "unanswered": tally.unanswered,
                "hostile_wrong": sum(tally.hostile_wrong.values()),
                "requests": {f"{who} {status}": n for (who, status), n in sorted(tally.by_status.items())},
                "rss_mb": mem,
                "targets_met": met,
            }
        )
    )
    return met


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0, help="s of load (default 600)")
    ap.add_argument("--interval", type=float, default=30.0, help="s between memory lines")
    ap.add_argument("--clients", type=int, default=100, help="websocket clients")
    ap.add_argument("--queue", type=int, default=1000, help="jobs kept waiting behind the running one")
    ap.add_argument("--hostile-pause", type=float, default=0.5, help="s between two hostile requests")
    ap.add_argument("--keep", type=Path, help="an empty folder to keep the server's log and spool in")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="soak-") as tmp:
        if args.keep:
            args.keep.mkdir(parents=True, exist_ok=True)
        server = LiveServer(args.keep or Path(tmp))
        try:
            print(f"printserver serve (pid {server.proc.pid}) on {server.url}; {args.duration:g} s of load", flush=True)
            out = asyncio.run(soak(server, args))
        finally:
            server.stop()
        met = report(out, server, args)
    sys.exit(0 if met else 1)


if __name__ == "__main__":
    main()
