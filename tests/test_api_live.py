"""End to end: a real uvicorn server on 127.0.0.1 with real worker processes, driven over HTTP.

One server (tests/live.py: uvicorn in a thread, three printers) serves most tests; the SIGKILL restart runs
`printserver serve` as a subprocess. Jobs are short and polling is fast, so the file runs in
well under a minute.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import httpx
import pytest

from printserver.config import parse_printer
from printserver.contract import ProgressFrame

from live import ENDED, LiveServer, free_port, is_up, iso_t, line_job, serve_command, wait_for

REPO = Path(__file__).resolve().parent.parent
PRINTERS = ("cartesian", "two-link", "gated")


def gated_printer():
    """The cartesian demo printer, waiting for the operator's go between jobs."""
    text = (REPO / "printserver" / "demo_printers" / "cartesian.toml").read_text()
    text = text.replace('name = "cartesian"', 'name = "gated"') + "\n[spool]\nconfirm_between_jobs = true\n"
    return parse_printer(text, source="gated")


def job_state(c: httpx.Client, job_id: int, states: set[str], timeout=20.0) -> dict:
    def check():
        job = c.get(f"/jobs/{job_id}").json()
        return job if job["state"] in states else None

    return wait_for(check, timeout, f"job {job_id} in {states}")


def printers_ready(c: httpx.Client, names, timeout=60.0) -> None:
    wait_for(lambda: all(c.get(f"/printers/{n}").json()["worker"]["running"] for n in names), timeout, "the workers")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("live"), (*PRINTERS[:2], gated_printer())) as s:
        yield s


@pytest.fixture
def client(server):
    with httpx.Client(base_url=server.url, timeout=10.0) as c:
        yield c
        # Leave the printers free for the next test.
        for job in c.get("/jobs").json():
            if job["state"] not in ENDED:
                c.post(f"/jobs/{job['id']}/cancel")
        for name in PRINTERS:
            for job in c.get("/jobs", params={"printer": name, "state": "processing,stopped"}).json():
                job_state(c, job["id"], ENDED)
            c.post(f"/printers/{name}/resume")
            c.put(f"/printers/{name}/override", json={"feed": 1.0})


def test_a_job_runs_to_completion_with_progress_and_report(client):
    job = client.post("/jobs", json=line_job("first")).json()
    assert job["state"] in ("pending", "processing")
    done = job_state(client, job["id"], ENDED)
    assert done["state"] == "completed" and done["progress"] == 1.0, done
    assert done["report"]["completed"] is True and "timing" in done["report"]
    assert done["submitted_at"] <= done["started_at"] <= done["ended_at"]
    history = [h["state"] for h in client.get(f"/jobs/{job['id']}/history").json() if h["kind"] == "state"]
    assert history == ["pending", "processing", "completed"]
    assert client.get("/printers/cartesian").json()["state"] == "idle"


def test_priorities_then_submission_order_and_hold_release(client):
    assert client.post("/printers/cartesian/pause").json()["state"] == "stopped"
    ids = {}
    for name, prio in (("a", 50), ("b", 90), ("c", 50), ("d", 10)):
        ids[name] = client.post("/jobs", params={"priority": prio}, json=line_job(name, 5.0)).json()["id"]
    held = client.post("/jobs", json=line_job("held", 5.0, priority=100, hold=True)).json()
    assert all(client.get(f"/jobs/{i}").json()["state"] == "pending" for i in ids.values())
    resumed_t = time.time()
    client.post("/printers/cartesian/resume")
    ended = [job_state(client, ids[n], ENDED) for n in "abcd"]
    assert all(j["state"] == "completed" for j in ended)
    # None started while the printer was paused (the server shares this clock; stamps are in ms).
    assert all(iso_t(j["started_at"]) >= resumed_t - 1e-3 for j in ended)
    starts = {n: j["started_at"] for n, j in zip("abcd", ended)}
    assert sorted(starts, key=starts.get) == ["b", "a", "c", "d"]
    assert client.get(f"/jobs/{held['id']}").json()["state"] == "held"
    assert client.post(f"/jobs/{held['id']}/release").json()["state"] in ("pending", "processing")
    assert job_state(client, held["id"], ENDED)["state"] == "completed"


def test_pause_resume_and_cancel_of_the_running_job(client, server):
    job = client.post("/jobs", json=line_job("long", 150.0, 150.0)).json()
    job_state(client, job["id"], {"processing"})
    wait_for(lambda: client.get(f"/jobs/{job['id']}").json()["progress"] > 0.05, what="progress")
    r = client.post(f"/jobs/{job['id']}/pause")
    assert r.status_code == 200
    paused = job_state(client, job["id"], {"stopped"})
    assert "paused" in paused["state_reason"]
    assert client.post(f"/jobs/{job['id']}/pause").status_code == 409

    # The worker goes on reporting while it holds: twenty of its frames show a machine at rest, at
    # the progress the job resource gave when it turned stopped.
    def ours(f):
        return isinstance(f, ProgressFrame) and f.job == job["id"]

    held = [f for f in server.frames_until(lambda fs: sum(map(ours, fs)) >= 20, what="hold frames") if ours(f)]
    assert all(f.state == "stopped" and f.speed == 0.0 for f in held)
    assert {f.progress for f in held} == {paused["progress"]} and paused["progress"] < 1.0
    assert client.get(f"/jobs/{job['id']}").json()["progress"] == paused["progress"]
    assert client.get("/printers/cartesian").json()["state"] == "stopped"
    assert client.post(f"/jobs/{job['id']}/resume").status_code == 200
    job_state(client, job["id"], {"processing"})
    canceled = client.post(f"/jobs/{job['id']}/cancel")
    assert canceled.status_code == 200
    end = job_state(client, job["id"], ENDED)
    assert end["state"] == "canceled" and 0.0 < end["progress"] < 1.0
    assert client.delete(f"/jobs/{job['id']}").status_code == 204


def test_override_reaches_the_worker_and_is_echoed_in_progress_frames(client, server):
    job = client.post("/jobs", json=line_job("slow", 100.0, 100.0)).json()
    job_state(client, job["id"], {"processing"})
    assert client.put("/printers/cartesian/override", json={"feed": 0.5}).json()["override"] == {"operator": 0.5}
    frames = [f for f in server.frames(0.6) if isinstance(f, ProgressFrame) and f.job == job["id"]]
    assert frames, "no progress frames"
    assert all(f.t is not None and f.position is not None for f in frames)
    assert all(f.override.operator == 0.5 for f in frames[2:])
    # The S-curve takes the new speed through its jerk limit: a job still accelerating at full
    # 3000 mm/s^2 rises by up to a^2/2J = 112 mm/s more before it can turn, so only the speed once
    # settled (0.3 s of motion after the echo is ample) is held to the overridden feed.
    t_echo = frames[2].t
    settled = [f.speed for f in frames if f.t >= t_echo + 0.3]
    assert settled and max(settled) <= 0.5 * 100.0 * 1.01
    client.post(f"/jobs/{job['id']}/cancel")
    job_state(client, job["id"], ENDED)


def test_estop_leaves_the_job_stopped_until_the_operator_decides(client):
    job = client.post("/jobs", json=line_job("estop", 150.0, 150.0)).json()
    nxt = client.post("/jobs", json=line_job("after", 5.0)).json()
    job_state(client, job["id"], {"processing"})
    assert client.post("/printers/cartesian/estop").json()["state"] == "stopped"
    stopped = job_state(client, job["id"], {"stopped"})
    wait_for(lambda: (client.get(f"/jobs/{job['id']}").json()["report"] or {}).get("stop_reason"), what="the report")
    assert client.get(f"/jobs/{nxt['id']}").json()["state"] == "pending"
    r = client.post("/printers/cartesian/resume")
    assert r.status_code == 409 and f"job {job['id']}" in r.json()["detail"]
    assert client.post(f"/jobs/{job['id']}/resume").status_code == 409
    assert stopped["progress"] < 1.0
    assert client.post(f"/jobs/{job['id']}/cancel").json()["state"] == "canceled"
    resumed_t = time.time()
    assert client.post("/printers/cartesian/resume").status_code == 200
    done = job_state(client, nxt["id"], ENDED)
    # The next job waited for the operator's resume, not for a moment after the estop.
    assert done["state"] == "completed" and iso_t(done["started_at"]) >= resumed_t - 1e-3


def test_several_printers_run_at_once(client):
    arm = {
        "name": "arm",
        "printer": "two-link",
        "feed": 200.0,
        "moves": [{"type": "line", "to": [400.0, 100.0, 0.0]}, {"type": "line", "to": [450.0, 100.0, 0.0]}],
    }
    a = client.post("/jobs", json=line_job("cart", 100.0, 200.0)).json()
    b = client.post("/jobs", json=arm)
    assert b.status_code == 201, b.text
    b = b.json()
    wait_for(
        lambda: (
            {client.get("/printers/cartesian").json()["state"], client.get("/printers/two-link").json()["state"]}
            == {"processing"}
        ),
        what="both busy",
    )
    assert job_state(client, a["id"], ENDED)["state"] == "completed"
    assert job_state(client, b["id"], ENDED)["state"] == "completed"


def test_confirm_between_jobs_waits_for_the_operators_go(client):
    first = client.post("/jobs", json=line_job("first", 5.0) | {"printer": "gated"}).json()
    second = client.post("/jobs", json=line_job("second", 5.0) | {"printer": "gated"}).json()
    assert job_state(client, first["id"], ENDED)["state"] == "completed"
    gated = wait_for(
        lambda: (g := client.get("/printers/gated").json())["state"] == "stopped" and g,
        what="the gated printer to wait",
    )
    assert "operator's go" in gated["state_reason"]
    assert client.get(f"/jobs/{second['id']}").json()["state"] == "pending"
    resumed_t = time.time()
    client.post("/printers/gated/resume")
    done = job_state(client, second["id"], ENDED)
    assert done["state"] == "completed" and iso_t(done["started_at"]) >= resumed_t - 1e-3
    assert client.get("/printers/gated").json()["state"] == "stopped"


def test_a_dead_worker_aborts_its_job_and_the_next_job_runs(client):
    pid = client.get("/printers/cartesian").json()["worker"]["pid"]
    job = client.post("/jobs", json=line_job("doomed", 150.0, 150.0)).json()
    nxt = client.post("/jobs", json=line_job("next", 5.0)).json()
    job_state(client, job["id"], {"processing"})
    os.kill(pid, signal.SIGKILL)
    aborted = job_state(client, job["id"], ENDED)
    assert aborted["state"] == "aborted" and "worker process died" in aborted["state_reason"]
    assert job_state(client, nxt["id"], ENDED, timeout=60.0)["state"] == "completed"
    assert client.get("/printers/cartesian").json()["worker"]["pid"] not in (None, pid)


def test_sigkill_of_the_server_loses_nothing_and_moves_nothing(tmp_path):
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("PRINTSERVER_TOKENS", None)
    cmd = serve_command(port, tmp_path / "spool")
    url = f"http://127.0.0.1:{port}"
    log = open(tmp_path / "serve.log", "ab")  # noqa: SIM115 (both servers write it; closed in the finally)
    proc = subprocess.Popen(cmd, env=env, cwd=str(tmp_path), stdout=log, stderr=log)
    try:
        with httpx.Client(base_url=url, timeout=10.0) as c:
            wait_for(lambda: is_up(c), 30.0, "the server")
            printers_ready(c, ["cartesian"])
            running = c.post("/jobs", json=line_job("running", 200.0, 100.0)).json()
            queued = [
                c.post("/jobs", json=line_job(f"q{i}", 5.0, priority=p)).json() for i, p in enumerate((50, 70, 50))
            ]
            held = c.post("/jobs", json=line_job("held", 5.0, hold=True)).json()
            job_state(c, running["id"], {"processing"})
            wait_for(lambda: c.get(f"/jobs/{running['id']}").json()["progress"] > 0.02, what="progress")
            # At a tenth of its feed the job outlasts its dry run, however loaded the host is.
            c.put("/printers/cartesian/override", json={"feed": 0.1})
            wait_for(lambda: c.get(f"/jobs/{running['id']}").json()["report"], 60.0, "the dry-run report")
            assert c.get(f"/jobs/{running['id']}").json()["state"] == "processing"
            order = [j["id"] for j in c.get("/printers/cartesian/queue").json()]
            assert order == [queued[1]["id"], queued[0]["id"], queued[2]["id"]]
            worker_pid = c.get("/printers/cartesian").json()["worker"]["pid"]
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        # The orphaned worker notices that its server is gone, stops the motion and exits.
        wait_for(
            lambda: (
                not Path(f"/proc/{worker_pid}").exists()
                or Path(f"/proc/{worker_pid}/stat").read_text().split()[2] == "Z"
            ),
            20.0,
            "the orphaned worker to exit",
        )
        proc = subprocess.Popen(cmd, env=env, cwd=str(tmp_path), stdout=log, stderr=log)
        with httpx.Client(base_url=url, timeout=10.0) as c:
            wait_for(lambda: is_up(c), 30.0, "the restarted server")
            printers_ready(c, ["cartesian"])
            job = c.get(f"/jobs/{running['id']}").json()
            assert job["state"] == "aborted" and "server stopped" in job["state_reason"], job
            assert 0.0 < job["progress"] < 1.0 and job["report"]["completed"] is True
            printer = c.get("/printers/cartesian").json()
            assert printer["state"] == "stopped" and f"job {running['id']}" in printer["state_reason"]
            assert [j["id"] for j in c.get("/printers/cartesian/queue").json()] == order
            assert c.get(f"/jobs/{held['id']}").json()["state"] == "held"
            assert all(c.get(f"/jobs/{i}").json()["state"] == "pending" for i in order)
            resumed_t = time.time()
            assert c.post("/printers/cartesian/resume").json()["state"] in ("idle", "processing")
            for i in order:
                done = job_state(c, i, ENDED)
                # nothing moved by itself after the crash: every job started after the resume
                assert done["state"] == "completed" and iso_t(done["started_at"]) >= resumed_t - 1e-3
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
