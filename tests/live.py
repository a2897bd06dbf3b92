"""A real print server for live tests: uvicorn on 127.0.0.1 (a free port) in a thread, a tmp spool,
real worker processes. Used by test_ws.py and test_monitor_browser.py."""

from __future__ import annotations

import asyncio
import socket
import sys
import threading
import time
from datetime import datetime
from pathlib import Path

import httpx
import uvicorn

from printserver.api import Settings, create_app
from printserver.config import demo_printer

ENDED = {"completed", "canceled", "aborted"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_command(port: int, data: Path | str, printer: str = "cartesian") -> list[str]:
    """The argv of a `printserver serve` of one printer on 127.0.0.1:port with its spool in data."""
    return [
        sys.executable,
        "-m",
        "printserver.cli",
        "serve",
        "--printer",
        printer,
        "--port",
        str(port),
        "--data",
        str(data),
    ]


def wait_for(fn, timeout=20.0, what="condition"):
    end = time.monotonic() + timeout
    while True:
        out = fn()
        if out:
            return out
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def line_job(name: str, length_d: float = 20.0, feed: float = 200.0, **extra) -> dict:
    """Out and back along x on the cartesian printer: about 2 * length / feed seconds."""
    return {
        "name": name,
        "printer": "cartesian",
        "feed": feed,
        "moves": [{"type": "line", "to": [length_d, 0.0, 0.0]}, {"type": "line", "to": [0.0, 0.0, 0.0]}],
        **extra,
    }


def long_check_job(name: str = "many") -> dict:
    """A job the door takes seconds to check on the cartesian printer (about 6 s of CPU here, 10 MB):
    199 999 short lines, just within its max_moves. At 20 000 moves, once the door's planning got
    faster, the check ended before the tests that need it in flight could act."""
    moves = [{"type": "line", "to": [0.2 * (i % 50), 0.2 * (i % 7), 0.0]} for i in range(1, 200_000)]
    return {"name": name, "feed": 100.0, "moves": moves}


class LiveServer:
    def __init__(
        self, tmp: Path, printers=("cartesian", "two-link"), *, tokens=None, workers=True, settings: dict | None = None
    ) -> None:
        """`printers`: demo printer names or PrinterConfig objects; `settings`: more Settings fields."""
        configs = [demo_printer(p) if isinstance(p, str) else p for p in printers]
        self.port = free_port()
        self.app = create_app(
            Settings(printers=configs, data_dir=tmp, tokens=tokens or {}, start_workers=workers, **(settings or {}))
        )
        self.server = uvicorn.Server(
            uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on")
        )
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.url = f"http://127.0.0.1:{self.port}"
        self.ws_url = f"ws://127.0.0.1:{self.port}/ws"
        self.printers = [c.name for c in configs]
        self.workers = workers

    def __enter__(self) -> LiveServer:
        self.thread.start()
        with httpx.Client(base_url=self.url, timeout=10.0) as c:
            wait_for(lambda: is_up(c), 20.0, "the server")
            # Its door warmed up: the first submission is not timed against a cold start-up.
            wait_for(lambda: self.app.state.spooler.door.ready, 120.0, "the door's first helper")
            if self.workers:
                wait_for(
                    lambda: all(c.get(f"/printers/{n}").json()["worker"]["running"] for n in self.printers),
                    60.0,
                    "the workers",
                )
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(15)

    def client(self, timeout: float = 60.0) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=timeout)

    @property
    def hub(self):
        return getattr(self.app.state, "ws_hub", None)

    def frames(self, n_seconds: float) -> list:
        """What the spooler publishes during the next n seconds, through its broker (frame models)."""
        return self._collect(lambda frames: False, n_seconds, timeout_ok=True)

    def frames_until(self, done, timeout: float = 20.0, what: str = "frames") -> list:
        """Frames the spooler publishes from now until done(frames) holds (an AssertionError after
        `timeout`): the evidence a test waits for, instead of a sleep."""
        return self._collect(done, timeout, timeout_ok=False, what=what)

    def _collect(self, done, n_seconds: float, timeout_ok: bool, what: str = "frames") -> list:
        broker = self.app.state.spooler.broker

        async def collect():
            q = broker.subscribe()
            out = []
            end = asyncio.get_running_loop().time() + n_seconds
            try:
                while (left := end - asyncio.get_running_loop().time()) > 0:
                    try:
                        out.append(await asyncio.wait_for(q.get(), left))
                    except TimeoutError:
                        break
                    if done(out):
                        return out
            finally:
                broker.unsubscribe(q)
            if not timeout_ok:
                raise AssertionError(f"timed out waiting for {what}")
            return out

        return asyncio.run_coroutine_threadsafe(collect(), broker._loop).result(n_seconds + 5)


def iso_t(stamp: str) -> float:
    """A resource's timestamp (ISO 8601, milliseconds, Z) as the epoch seconds of time.time()."""
    return datetime.fromisoformat(stamp).timestamp()


def is_up(c: httpx.Client) -> bool:
    try:
        return c.get("/printers").status_code == 200
    except httpx.TransportError:
        return False
