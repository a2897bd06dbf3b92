"""`printserver serve` and signals: a worker that gets SIGTERM stops its job in a controlled way
(aborted, saying why) and is restarted; SIGTERM or SIGINT to the whole process group (what
`timeout` and Ctrl-C send) ends the server, restarting no worker, with every process it started gone."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

import httpx
import pytest

from live import ENDED, line_job, serve_command, wait_for
from live_server import REPO, free_port

EXIT_T = 20.0  # s the server may take to stop (a generous bound for a loaded CI machine)


def _session(sid: int) -> list[int]:
    """The live (not zombie) processes of session `sid`: the server and all it started."""
    out = []
    for d in Path("/proc").iterdir():
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # not a process, or gone meanwhile
        if int(fields[3]) == sid and fields[0] != "Z":
            out.append(int(d.name))
    return out


def _job(c: httpx.Client, job_id: int) -> dict:
    return c.get(f"/jobs/{job_id}").json()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_the_group_ends_the_server_and_all_its_processes(tmp_path, sig):
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("PRINTSERVER_TOKENS", None)
    log_path = tmp_path / "serve.log"
    with open(log_path, "wb") as log:
        # A session of its own, as `setsid`: its process group is the server's and its children's.
        proc = subprocess.Popen(
            serve_command(port, tmp_path / "spool"),
            cwd=tmp_path,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0) as c:

            def worker_pid() -> int | None:
                try:
                    w = c.get("/printers/cartesian").json()["worker"]
                except httpx.TransportError:
                    return None
                return w["pid"] if w["running"] else None

            first = wait_for(worker_pid, 60.0, "the worker")
            # A worker that gets SIGTERM by itself: a controlled stop, the job aborted saying so,
            # and the supervisor brings up a new worker (the server is not shutting down).
            job = c.post("/jobs", json=line_job("signaled", 150.0, 100.0)).json()
            wait_for(lambda: _job(c, job["id"])["state"] == "processing", 30.0, "the job to start")
            wait_for(lambda: _job(c, job["id"])["progress"] > 0.05, 30.0, "progress")
            os.kill(first, signal.SIGTERM)
            ended = wait_for(lambda: (j := _job(c, job["id"]))["state"] in ENDED and j, 30.0, "the job to end")
            assert ended["state"] == "aborted" and "SIGTERM" in ended["state_reason"], ended
            assert 0.05 < ended["progress"] < 1.0
            second = wait_for(lambda: (pid := worker_pid()) not in (None, first) and pid, 60.0, "a new worker")
            running = c.post("/jobs", json=line_job("running", 150.0, 100.0)).json()
            wait_for(lambda: _job(c, running["id"])["state"] == "processing", 30.0, "the next job to start")
        before = _session(proc.pid)
        assert proc.pid in before and second in before
        logged = log_path.stat().st_size  # the single worker's SIGTERM above was logged
        os.killpg(proc.pid, sig)
        proc.wait(EXIT_T)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    # Every worker (and the dry-run helper) is gone with the server, none was started anew.
    wait_for(lambda: not _session(proc.pid), 10.0, "the server's processes to end")
    text = log_path.read_bytes()[logged:].decode()
    assert "Traceback" not in text and "exited with code" not in text, text
