"""Issue 14, item 1: nothing a client sends at the door can starve the server or its supervisor.

A real uvicorn server on 127.0.0.1 with real worker processes (tests/live.py). While a job runs on
the two-link arm, two clients keep sending the largest bodies the server accepts, each a document
of millions of empty moves (the issue's `{"moves":[{},{},...]}`); decoding and checking them once
held the server's interpreter for seconds, so that `GET /printers` took 14 s and the supervisor,
hearing no heartbeat, killed the healthy worker and aborted its job. And a supervisor whose own
process stalls must not take that stall for a hung worker.
"""

from __future__ import annotations

import sys
import threading
import time

import httpx

from printserver.config import demo_printer
from printserver.worker import protocol as P
from printserver.worker.supervisor import WorkerHandle

from hostile import empty_moves
from live import ENDED, LiveServer, wait_for

# The acceptance bound: a read answered within 1 s while the flood goes on. It is a
# liveness bound (the server answers at all), not a speed goal: a read takes milliseconds, and
# the door's helpers are niced below the server, so a loaded shared machine leaves a wide margin.
ANSWER_BOUND_T = 1.0


def arm_job(lines: int = 8, feed: float = 25.0) -> dict:
    """Back and forth 50 mm on the two-link arm: about 2 s a line at 25 mm/s."""
    xs = [400.0, 450.0] * (lines // 2)
    return {
        "name": "arm",
        "printer": "two-link",
        "feed": feed,
        "moves": [{"type": "line", "to": [x, 100.0, 0.0]} for x in xs],
    }


def test_two_huge_bodies_while_a_job_runs_abort_nothing_and_reads_stay_answered(tmp_path):
    with (
        LiveServer(tmp_path, ("cartesian", "two-link")) as server,
        httpx.Client(base_url=server.url, timeout=30.0) as c,
    ):
        body = empty_moves(server.app.state.settings.max_body_bytes - 64)
        pid = c.get("/printers/two-link").json()["worker"]["pid"]
        job = c.post("/jobs", json=arm_job()).json()
        wait_for(lambda: c.get(f"/jobs/{job['id']}").json()["state"] == "processing", 30.0, "the arm's job")

        answers: list[int] = []
        flooding = threading.Event()
        flooding.set()

        def flood() -> None:
            with httpx.Client(base_url=server.url, timeout=120.0) as f:
                while flooding.is_set():
                    answers.append(
                        f.post("/jobs", content=body, headers={"Content-Type": "application/json"}).status_code
                    )

        floods = [threading.Thread(target=flood) for _ in range(2)]
        for t in floods:
            t.start()
        latencies = []
        try:
            # Reads while the flood goes on, until the arm's job has ended.
            while c.get(f"/jobs/{job['id']}").json()["state"] not in ENDED:
                t0 = time.monotonic()
                assert c.get("/printers", timeout=30.0).status_code == 200
                latencies.append(time.monotonic() - t0)
                time.sleep(0.05)
        finally:
            flooding.clear()
            for t in floods:
                t.join(120.0)
        done = c.get(f"/jobs/{job['id']}").json()
        assert done["state"] == "completed", done
        assert c.get("/printers/two-link").json()["worker"]["pid"] == pid  # never killed
        assert len(answers) >= 2 and set(answers) == {422}, answers
        latencies.sort()
        print(
            f"\nGET /printers under the flood: {len(latencies)} reads, median {latencies[len(latencies) // 2]:.4f} s, "
            f"max {latencies[-1]:.4f} s; {len(answers)} huge bodies refused"
        )
        assert latencies[-1] < ANSWER_BOUND_T, latencies[-10:]


def _stall(seconds: float) -> None:
    """Hold this process's interpreter for `seconds`: no other thread runs meanwhile, as while a
    request decoded a huge document in the server process."""
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1000.0)
    try:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            pass
    finally:
        sys.setswitchinterval(interval)


def test_a_stalled_server_does_not_kill_a_healthy_worker():
    exits: list[int | None] = []
    ready = threading.Event()

    def on_message(msg) -> None:
        if isinstance(msg, P.Ready):
            ready.set()

    handle = WorkerHandle(demo_printer("cartesian"), on_message, exits.append, heartbeat_timeout_t=1.0)
    handle.start()
    try:
        assert ready.wait(30.0)
        pid = handle.pid
        _stall(3.0)
        # Long enough after the stall for the supervisor to have judged the worker twice over.
        time.sleep(2.5)
        assert exits == [] and handle.pid == pid and handle.alive
    finally:
        handle.stop()
