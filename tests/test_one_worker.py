"""Issue 14, item 7: one worker per machine, always, and none outlives its server.

Real worker processes. A second worker for a printer whose worker still runs (a restarted server
while the last one is still stopping) cannot take the machine: each worker holds its printer's
lock (`DATA/NAME.lock`) for as long as it lives. And when `printserver serve` is killed with
SIGKILL mid-job, its worker knows at once (the pipe's end; the kernel's SIGHUP, even with the pipe
held open elsewhere), stops the job under control (its trace ends at rest) and exits; its helpers
die with it, even mid-check (the kernel's SIGKILL). SIGTERM shuts the server down within 5 s
whatever is in flight.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from printserver.config import demo_printer
from printserver.worker import protocol as P
from printserver.worker.process import WorkerOptions
from printserver.worker.supervisor import WorkerHandle, WorkerStartError

from live import free_port, is_up, line_job, long_check_job, wait_for

PRINTSERVER = str(Path(sys.executable).with_name("printserver"))


def _handle(lock_dir: Path, wait_t: float) -> WorkerHandle:
    ready = threading.Event()

    def on_message(msg) -> None:
        if isinstance(msg, P.Ready):
            ready.set()

    handle = WorkerHandle(
        demo_printer("cartesian"),
        on_message,
        lambda code: None,
        options=WorkerOptions(lock_dir=str(lock_dir), lock_wait_t=wait_t),
    )
    handle.restart_on_exit = False
    return handle


def test_a_second_worker_cannot_drive_the_same_printer(tmp_path):
    first = _handle(tmp_path, 1.0)
    first.start()
    try:
        second = _handle(tmp_path, 1.0)
        with pytest.raises(WorkerStartError, match=f"driven by another worker \\(pid {first.pid}"):
            second.start()
        assert first.alive
    finally:
        first.stop()
    # Once the first has gone, the printer is free again.
    third = _handle(tmp_path, 1.0)
    third.start()
    try:
        assert third.alive
    finally:
        third.stop()


def test_a_new_worker_waits_for_the_last_one_to_let_go(tmp_path):
    first = _handle(tmp_path, 1.0)
    first.start()
    second = _handle(tmp_path, 30.0)
    starting = threading.Thread(target=second.start)
    starting.start()
    try:
        time.sleep(1.0)
        assert second.pid is not None and not second.alive  # spawned, waiting for the lock
        first.stop()
        starting.join(60.0)
        assert second.alive
    finally:
        first.stop()
        second.stop()


@contextlib.contextmanager
def _serve(tmp_path: Path):
    """`printserver serve` of the cartesian printer, up with its worker running; an HTTP client."""
    port = free_port()
    cmd = [PRINTSERVER, "serve", "--printer", "cartesian", "--port", str(port), "--data", str(tmp_path)]
    server = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60.0) as c:
            wait_for(
                lambda: is_up(c) and c.get("/printers/cartesian").json()["worker"]["running"],
                90.0,
                "the server and its worker",
            )
            yield server, c
    finally:
        if server.poll() is None:
            server.kill()
        server.wait(10)


def _stat(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the name: state, ppid, pgrp, ... (None: no such process)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1].split()
    except FileNotFoundError:
        return None


def _gone(pid: int) -> bool:
    fields = _stat(pid)
    return fields is None or fields[0] == "Z"


def _children(pid: int) -> list[int]:
    return [int(e) for e in os.listdir("/proc") if e.isdigit() and (s := _stat(int(e))) and int(s[1]) == pid]


def _cpu_t(pid: int) -> float:
    fields = _stat(pid)
    return 0.0 if fields is None else (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _busy_child(server: int, others: set[int]) -> int:
    """A child of `server` not among `others` at work: past its start (a child leaves the server's
    process group first thing: before that it is still importing), using a fifth of a CPU over a
    quarter of a second (an idle one uses none; at load 6 a busy one got a third). The sample is
    short because the door's longest check (`long_check_job`) is a few seconds of CPU on this VM
    and less on a faster host: the tests act while it runs."""

    def busy() -> int | None:
        for pid in set(_children(server)) - others:
            if (fields := _stat(pid)) is not None and fields[2] == str(pid):
                t0 = _cpu_t(pid)
                time.sleep(0.25)
                if _cpu_t(pid) - t0 > 0.05:
                    return pid
        return None

    return wait_for(busy, 60.0, "a helper at work")


def _long_validation(c: httpx.Client, answers: list) -> threading.Thread:
    """`POST /jobs?validate=true` of a job of 480 s of motion (a dry run of many seconds), on a
    thread; its answer, if any, goes to `answers`."""
    moves = [{"type": "line", "to": [400.0 * (i % 2 == 0), 0.0, 0.0]} for i in range(60)]

    def validate() -> None:
        try:
            # It answers once its dry run ends, a minute or more on a loaded host: the tests
            # end it first, and want it still open then.
            body = {"name": "slow", "feed": 50.0, "moves": moves}
            answers.append(c.post("/jobs?validate=true", json=body, timeout=600.0))
        except httpx.TransportError as e:
            answers.append(e)

    thread = threading.Thread(target=validate, daemon=True)
    thread.start()
    return thread


def _long_door_check(c: httpx.Client, answers: list) -> threading.Thread:
    """`POST /jobs` of a job that takes the door seconds to check, on a thread."""
    job = long_check_job()

    def submit() -> None:
        try:
            answers.append(c.post("/jobs", json=job, timeout=600.0).status_code)
        except httpx.TransportError as e:
            answers.append(e)

    thread = threading.Thread(target=submit, daemon=True)
    thread.start()
    return thread


def _killed(server: subprocess.Popen, pids: list[int]) -> dict[int, float]:
    """SIGKILL `server`; the seconds each of `pids` then took to be gone (those gone within 5 s)."""
    server.kill()
    return _gone_within(pids, 5.0)


def _gone_within(pids: list[int], timeout: float) -> dict[int, float]:
    """Poll /proc until every pid is gone (or `timeout`): the seconds each took."""
    t0 = time.monotonic()
    took: dict[int, float] = {}
    while len(took) < len(pids) and time.monotonic() - t0 < timeout:
        for pid in pids:
            if pid not in took and _gone(pid):
                took[pid] = time.monotonic() - t0
        time.sleep(0.01)
    return took


def test_the_worker_and_every_helper_stop_at_once_when_their_server_is_killed(tmp_path):
    answers: list = []
    with _serve(tmp_path) as (server, c):
        worker = c.get("/printers/cartesian").json()["worker"]["pid"]
        # About 90 s of motion: still running when the server dies, however loaded the host is
        # while the waits below take their time (at 30 s, a loaded CI host saw it complete first).
        job = c.post("/jobs", json=line_job("long", 450.0, 10.0)).json()
        wait_for(lambda: c.get(f"/jobs/{job['id']}").json()["progress"] > 0.0, 30.0, "motion")
        wait_for(lambda: c.get(f"/jobs/{job['id']}").json()["report"], 60.0, "the job's dry run")
        # In flight when the server dies: a validation's dry run, and a long check at the door.
        _long_validation(c, answers)
        dry_run = _busy_child(server.pid, {worker, *_children(server.pid)})
        _long_door_check(c, answers)
        door = _busy_child(server.pid, {worker, dry_run})
        children = _children(server.pid)
        assert {worker, dry_run, door} <= set(children), children
        assert answers == [], answers  # both still open
        took = _killed(server, children)
        ms = {pid: round(1000 * s) for pid, s in took.items()}
        print(
            f"\nafter the server's SIGKILL, gone in ms: the worker {ms.get(worker)}, the validation's dry "
            f"run {ms.get(dry_run)}, the door's check {ms.get(door)}; every child: {ms}"
        )
        assert set(took) == set(children), f"still there: {set(children) - set(took)}"
        # A controlled stop from 10 mm/s takes milliseconds; the rest is noticing and exiting.
        assert max(took.values()) < 2.0, took
    _assert_stopped_at_rest(tmp_path / "traces" / f"{job['id']}.csv")
    # Started again on the same spool, the printer is free at once: the last worker let go of it.
    with _serve(tmp_path) as (server, c):
        ended = c.get(f"/jobs/{job['id']}").json()
        assert ended["state"] == "aborted" and "server stopped" in ended["state_reason"], ended
        assert c.get("/printers/cartesian").json()["state"] == "stopped"


def test_sigterm_during_a_long_check_at_the_door_shuts_down_within_5_s(tmp_path):
    answers: list = []
    with _serve(tmp_path) as (server, c):
        worker = c.get("/printers/cartesian").json()["worker"]["pid"]
        job = c.post("/jobs", json=line_job("long", 450.0, 10.0)).json()  # as above
        wait_for(lambda: c.get(f"/jobs/{job['id']}").json()["progress"] > 0.0, 30.0, "motion")
        validating = _long_validation(c, answers)
        dry_run = _busy_child(server.pid, {worker, *_children(server.pid)})
        submitting = _long_door_check(c, answers)
        _busy_child(server.pid, {worker, dry_run})
        children = _children(server.pid)
        assert submitting.is_alive() and validating.is_alive(), answers
        t0 = time.monotonic()
        server.send_signal(signal.SIGTERM)
        server.wait(30)
        took_t = time.monotonic() - t0
        submitting.join(30)
        validating.join(30)
        codes = sorted(a.status_code if isinstance(a, httpx.Response) else a for a in answers)
        print(f"\nshut down {took_t:.2f} s after SIGTERM; the open requests got {codes}")
        # uvicorn re-raises the signal once its graceful shutdown is done: -15 is that ending.
        assert took_t < 5.0 and server.returncode in (0, -signal.SIGTERM)
        assert codes == [503, 503], answers
        assert set(_gone_within(children, 2.0)) == set(children)
        err = server.stderr.read()
        assert "Traceback" not in err, err
    _assert_stopped_at_rest(tmp_path / "traces" / f"{job['id']}.csv")


# A server process of its own, which the tests kill: it starts a door helper from a thread that
# then ends (as a request's thread does), gives it a call that reads nothing for two minutes, and
# prints the helper's pid.
_HELPER_PARENT = """
import threading
from printserver.helpers import Helper

box = []
starter = threading.Thread(target=lambda: box.append(Helper("probe")))
starter.start()
starter.join()
helper = box[0]
assert helper.call("time:sleep", 120).started.wait(60)
print(helper.pid, flush=True)
threading.Event().wait()
"""


def test_a_helper_outlives_the_thread_that_started_it_and_dies_with_its_server_mid_call():
    server = subprocess.Popen([sys.executable, "-c", _HELPER_PARENT], stdout=subprocess.PIPE, text=True)
    try:
        helper = int(server.stdout.readline())
        # The kernel's parent-death signal follows the thread that started a child: a helper
        # started on the request's own thread would be dead by now.
        time.sleep(1.0)
        assert not _gone(helper)
        # Mid-call it reads no pipe: only the kernel's signal (PR_SET_PDEATHSIG) can end it now.
        took = _killed(server, [helper])
        print(f"\nhelper gone {took.get(helper)} s after its server's SIGKILL, mid-call")
        assert took.get(helper, 5.0) < 1.0
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()


# A server of one worker whose pipe outlives it: a forked copy of the server holds the pipe's other
# end, so the worker gets no EOF when the server is killed. It runs a 30 s job and prints the
# worker's pid and the copy's once the job moves.
_WORKER_PARENT = """
import os, sys, threading, time
from printserver.config import demo_printer
from printserver.worker import protocol as P
from printserver.worker.process import WorkerOptions
from printserver.worker.supervisor import WorkerHandle

moving = threading.Event()
handle = WorkerHandle(
    demo_printer("cartesian"),
    lambda m: isinstance(m, P.Progress) and m.speed > 5.0 and moving.set(),
    lambda code: None,
    options=WorkerOptions(trace_dir=sys.argv[1]),
)
handle.start()
handle.send(P.StartJob("orphan", {"name": "long", "printer": "cartesian", "feed": 10.0,
                                  "moves": [{"type": "line", "to": [300.0, 0.0, 0.0]}]}))
assert moving.wait(60)
copy = os.fork()
if copy == 0:
    time.sleep(120)
    os._exit(0)
print(handle.pid, copy, flush=True)
threading.Event().wait()
"""


def test_a_worker_whose_pipe_stays_open_stops_under_control_within_1_s_of_its_servers_death(tmp_path):
    with open(tmp_path / "stderr", "wb") as stderr:
        server = subprocess.Popen(
            [sys.executable, "-c", _WORKER_PARENT, str(tmp_path)], stdout=subprocess.PIPE, stderr=stderr
        )
    copy = None
    try:
        worker, copy = map(int, server.stdout.readline().split())
        took = _killed(server, [worker])
        print(f"\nworker gone {took.get(worker)} s after its server's SIGKILL, its pipe still open")
        assert took.get(worker, 5.0) < 1.0
        # The kernel's signal told it (PR_SET_PDEATHSIG), not its own look at its parent.
        assert "worker cartesian: the server died (SIGHUP); stopping" in (tmp_path / "stderr").read_text()
        _assert_stopped_at_rest(tmp_path / "orphan.csv")
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
        if copy is not None:
            os.kill(copy, signal.SIGKILL)


def _assert_stopped_at_rest(trace: Path) -> None:
    """The worker's trace of a job it stopped under control: whole (a worker killed mid-job
    leaves only its `.part`), moving at first, at rest at its end, braking within the printer's
    acceleration (3000 mm/s^2) rather than dropping its speed in a step."""
    rows = [line.split(",") for line in trace.read_text().splitlines()[1:]]
    t = [float(r[0]) for r in rows]
    speed = [float(r[2]) for r in rows]
    assert max(speed) > 5.0 and speed[-1] < 1e-3, (max(speed), speed[-1])
    steps = [abs(b - a) / (tb - ta) for a, b, ta, tb in zip(speed, speed[1:], t, t[1:])]
    assert max(steps) <= 3000.0 * 1.05, max(steps)
