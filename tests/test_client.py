"""The Python client against a real `printserver serve` subprocess: every method of every route
of contract section 4, the errors carrying the server's reasons, live frames, `wait`."""

from __future__ import annotations

import asyncio
import json

import pytest

from clients.client import (
    Client,
    ClientError,
    Conflict,
    Forbidden,
    Job,
    JobState,
    NotFound,
    Printer,
    PrinterState,
    PrintServerError,
    Refused,
    ServerUnreachable,
    Unauthorized,
    read_job_document,
)
from printserver.config import demo_printer

from live_server import OPERATOR_TOKEN, VIEWER_TOKEN, LiveServer, free_port

ENDED = {JobState.COMPLETED, JobState.CANCELED, JobState.ABORTED}


def square(name: str = "square", side_d: float = 10.0, feed_v: float = 50.0) -> dict:
    pts = [[side_d, 0.0, 0.0], [side_d, side_d, 0.0], [0.0, side_d, 0.0], [0.0, 0.0, 0.0]]
    return {"name": name, "printer": "cartesian", "feed": feed_v, "moves": [{"type": "line", "to": p} for p in pts]}


def long_job(name: str = "long") -> dict:
    """About 2.5 s at full speed: long enough to be caught processing and paused."""
    return square(name, side_d=60.0, feed_v=100.0)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = LiveServer(tmp_path_factory.mktemp("client"))
    yield s
    s.stop()


@pytest.fixture
def client(server):
    with Client(server.url, token=OPERATOR_TOKEN, timeout=30.0) as c:
        yield c
        # Every test leaves the printer as it found it: running, at full speed, nothing on it.
        for j in c.jobs(state=["pending", "held", "processing", "stopped"]):
            try:
                c.cancel(j.id)
            except Conflict:
                pass  # it ended in the meantime
        c.set_override("cartesian", 1.0)
        for j in c.jobs(state=["processing", "stopped"]):
            c.wait(j.id, timeout=20)
        if c.printer("cartesian").state is PrinterState.STOPPED:
            c.resume_printer("cartesian")


def wait_state(c: Client, job_id: int, states: set[JobState], timeout_t: float = 20.0) -> Job:
    seen: list[Job] = []

    def check(frame: dict) -> None:
        if frame["type"] == "job":
            seen.append(Job.from_json(frame["job"]))
            if seen[-1].state in states:
                raise _Reached

    try:
        job = c.wait(job_id, on_frame=check, timeout=timeout_t)
    except _Reached:
        return seen[-1]
    assert job.state in states, job
    return job


class _Reached(Exception):
    pass


def test_printers_match_the_printer_configuration(client):
    cfg = demo_printer("cartesian")
    printers = client.printers()
    assert [p.name for p in printers] == ["cartesian", "two-link"]
    p = client.printer("cartesian")
    assert isinstance(p, Printer) and p.driver == "cartesian" and p.state is PrinterState.IDLE
    assert [(j.name, j.lower, j.upper, j.velocity, j.acceleration) for j in p.joints] == [
        (j.name, j.lower, j.upper, j.velocity, j.acceleration) for j in cfg.joints
    ]
    assert list(p.home) == list(cfg.printer.home)
    assert p.to_json()["override"] == {"operator": 1.0}


def test_validate_returns_the_simulate_report_and_queues_nothing(client):
    before = len(client.jobs())
    report = client.validate(square())
    assert report["completed"] is True and report["stop_reason"] is None
    assert report["distance_mm"] == pytest.approx(40.0, rel=1e-3)
    assert report["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}
    assert len(client.jobs()) == before


def test_submit_list_get_release_wait_delete(client, tmp_path):
    path = tmp_path / "square.json"
    path.write_text(json.dumps(square("from-file")))
    job = client.submit(path, hold=True)
    assert job.state is JobState.HELD and job.name == "from-file" and job.printer == "cartesian"
    assert job.id in [j.id for j in client.jobs(state="held")]
    assert job.id in [j.id for j in client.jobs(state=[JobState.HELD, "pending"], printer="cartesian")]
    assert job.id not in [j.id for j in client.jobs(state="completed")]
    assert client.job(job.id) == job
    assert client.release(job.id).state in {JobState.PENDING, JobState.PROCESSING, JobState.COMPLETED}
    kinds = []
    final = client.wait(job.id, on_frame=lambda f: kinds.append(f["type"]), timeout=30)
    assert final.state is JobState.COMPLETED and final.progress == 1.0 and final.ended_at
    # wait() hands over only this job's frames: its state changes, its progress, its events.
    assert "job" in kinds and "progress" in kinds and set(kinds) <= {"job", "progress", "event"}
    assert Job.from_json(final.to_json()) == final
    client.delete(job.id)
    with pytest.raises(NotFound) as e:
        client.job(job.id)
    assert e.value.status == 404 and str(job.id) in e.value.detail


def test_text_and_bytes_documents_and_submit_priority(client):
    text = client.submit(json.dumps(square("as-text")), hold=True, priority=7)
    raw = client.submit(json.dumps(square("as-bytes")).encode(), hold=True)
    assert (text.name, text.priority, raw.name) == ("as-text", 7, "as-bytes")


def test_hold_release_cancel_and_their_conflicts(client):
    client.pause_printer("cartesian")  # nothing starts: the job stays pending
    job = client.submit(square("queued"))
    assert job.state is JobState.PENDING
    assert client.hold(job.id).state is JobState.HELD
    with pytest.raises(Conflict) as e:
        client.hold(job.id)
    assert e.value.status == 409 and "held" in e.value.detail
    assert client.release(job.id).state is JobState.PENDING
    canceled = client.cancel(job.id)
    assert canceled.state is JobState.CANCELED and canceled.finished
    with pytest.raises(Conflict):
        client.release(job.id)
    with pytest.raises(Conflict):
        client.cancel(job.id)


def test_delete_refuses_a_job_that_has_not_ended(client):
    job = client.submit(square("not-ended"), hold=True)
    with pytest.raises(Conflict) as e:
        client.delete(job.id)
    assert e.value.body.get("state") == "held"


def test_refusals_carry_the_servers_reason(client):
    bad = square("bad")
    bad["moves"][2]["to"] = bad["moves"][1]["to"]  # a zero-length line
    with pytest.raises(Refused) as e:
        client.submit(bad)
    assert e.value.status == 422 and "moves[2]" in e.value.detail
    assert e.value.body["errors"][0]["where"].startswith("moves[2]")
    far = {"name": "far", "printer": "two-link", "feed": 50.0, "moves": [{"type": "line", "to": [9999.0, 0.0, 0.0]}]}
    with pytest.raises(Refused, match=r"moves\[0\]\.to.*reach"):
        client.submit(far)
    with pytest.raises(Refused) as e:
        client.submit({**square(), "colour": "red"})
    assert "colour" in e.value.detail
    with pytest.raises(Refused):
        client.validate({**square(), "feed": -1.0})
    with pytest.raises(NotFound):
        client.printer("no-such-printer")
    with pytest.raises(NotFound):
        client.cancel(10**9)
    with pytest.raises(Refused):
        client.set_override("cartesian", 2.5)
    assert all(issubclass(c, PrintServerError) for c in (Refused, NotFound, Conflict, Unauthorized, Forbidden))


def test_bad_input_is_refused_on_the_client_naming_where(client, tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{"name": "x",\n "feed": 1.0,\n "moves": [}\n')
    with pytest.raises(ClientError, match=r"broken\.json: line 3, column"):
        client.submit(path)
    with pytest.raises(ClientError, match="NaN"):
        read_job_document('{"feed": NaN}')
    with pytest.raises(ClientError, match="cannot read"):
        client.submit(tmp_path / "missing.json")
    with pytest.raises(ClientError, match="job id"):
        client.job("3; DROP TABLE")
    with pytest.raises(ClientError, match="feed override"):
        client.set_override("cartesian", float("nan"))
    with pytest.raises(ClientError, match="server URL"):
        Client("localhost:8600")


def test_override_reaches_the_printer_and_the_progress_frames(client):
    assert client.set_override("cartesian", 0.5).override_operator == 0.5
    assert client.printer("cartesian").override_operator == 0.5
    job = client.submit(square("half-speed"))
    overrides = []
    final = client.wait(
        job.id, on_frame=lambda f: f["type"] == "progress" and overrides.append(f["override"]), timeout=30
    )
    assert final.state is JobState.COMPLETED
    assert overrides and all(o["operator"] == 0.5 for o in overrides)
    assert all(0.0 <= o["limiter"] <= 1.0 for o in overrides)


def test_pause_and_resume_a_processing_job(client):
    job = client.submit(long_job())
    wait_state(client, job.id, {JobState.PROCESSING})
    paused = client.pause(job.id)
    paused = wait_state(client, paused.id, {JobState.STOPPED}) if paused.state is not JobState.STOPPED else paused
    assert paused.paused and not paused.finished
    client.resume(job.id)
    client.set_override("cartesian", 2.0)
    assert client.wait(job.id, timeout=30).state is JobState.COMPLETED


def test_printer_pause_keeps_jobs_waiting_until_resume(client):
    stopped = client.pause_printer("cartesian")
    assert stopped.state is PrinterState.STOPPED and stopped.state_reason
    job = client.submit(square("after-resume"))
    assert client.job(job.id).state is JobState.PENDING
    assert client.resume_printer("cartesian").state in {PrinterState.IDLE, PrinterState.PROCESSING}
    assert client.wait(job.id, timeout=30).state is JobState.COMPLETED


def test_estop_leaves_the_job_stopped_and_wait_returns_it(client):
    job = client.submit(long_job("estopped"))
    wait_state(client, job.id, {JobState.PROCESSING})
    assert client.estop("cartesian").state is PrinterState.STOPPED
    final = client.wait(job.id, timeout=20)
    assert final.state is JobState.STOPPED and final.finished and not final.paused
    assert "emergency stop" in final.state_reason
    assert client.printer("cartesian").state is PrinterState.STOPPED
    client.cancel(job.id)
    assert client.wait(job.id, timeout=20).state is JobState.CANCELED
    assert client.resume_printer("cartesian").state is PrinterState.IDLE


def test_frames_start_with_a_snapshot_then_follow_the_job(client):
    job = client.submit(square("framed"), hold=True)
    frames = client.frames()
    snapshot = next(frames)
    assert snapshot["type"] == "snapshot"
    assert job.id in [j["id"] for j in snapshot["jobs"]]
    assert "cartesian" in [p["name"] for p in snapshot["printers"]]
    client.release(job.id)
    states = []
    for f in frames:
        if f["type"] == "job" and f["job"]["id"] == job.id:
            states.append(f["job"]["state"])
            if f["job"]["state"] in {"completed", "canceled", "aborted"}:
                break
    frames.close()
    assert states[-1] == "completed" and "processing" in states


def test_async_frames(server, client):
    async def first_frames(token: str) -> list[dict]:
        out = []
        async for f in Client(server.url, token=token).aframes():
            out.append(f)
            break
        return out

    frames = asyncio.run(first_frames(VIEWER_TOKEN))  # watching is a read: a viewer may
    assert frames[0]["type"] == "snapshot" and {"printers", "jobs"} <= set(frames[0])


def test_watching_without_a_token_is_refused_at_once_and_wait_polls(server, client):
    """The server greets a client without a token with an error frame (then waits for an auth
    message): the iterators raise Unauthorized on that frame, wait() reads the job over HTTP."""
    with Client(server.url, token="") as anonymous:
        with pytest.raises(Unauthorized, match="token") as e:
            next(anonymous.frames())
        # the error frame's hint, not the close that would follow the server's auth wait
        assert e.value.status == 401 and '"type": "auth"' in e.value.detail

        async def first_async() -> dict:
            async for f in anonymous.aframes():
                return f

        with pytest.raises(Unauthorized, match="token"):
            asyncio.run(first_async())
        job = client.submit(square("anonymous-wait"))
        kinds = []
        final = anonymous.wait(job.id, on_frame=lambda f: kinds.append(f["type"]), timeout=30)
        assert final.state is JobState.COMPLETED and set(kinds) == {"job"}
    with Client(server.url, token="not-a-token") as guess, pytest.raises(Unauthorized, match="unknown token"):
        next(guess.frames())


def test_tokens_401_without_403_with_a_viewers(server, client):
    with Client(server.url, token="") as anonymous, Client(server.url, token=VIEWER_TOKEN) as viewer:
        assert [p.name for p in anonymous.printers()] == ["cartesian", "two-link"]  # reads stay open
        assert viewer.jobs(state="completed") is not None
        with pytest.raises(Unauthorized) as e:
            anonymous.submit(square())
        assert e.value.status == 401 and "Bearer" in e.value.detail
        with pytest.raises(Forbidden) as e:
            viewer.set_override("cartesian", 0.3)
        assert e.value.status == 403 and "operator" in e.value.detail
    assert client.printer("cartesian").override_operator == 1.0


def test_environment_gives_the_server_and_the_token(server, monkeypatch):
    monkeypatch.setenv("PRINTSERVER_URL", server.url)
    monkeypatch.setenv("PRINTSERVER_TOKEN", OPERATOR_TOKEN)
    with Client() as c:
        job = c.submit(square("from-env"), hold=True)
        assert c.cancel(job.id).state is JobState.CANCELED


def test_unreachable_server():
    with Client(f"http://127.0.0.1:{free_port()}") as c:
        with pytest.raises(ServerUnreachable, match="cannot reach the print server"):
            c.printers()
        with pytest.raises(ServerUnreachable):
            next(c.frames())


def test_the_clients_job_states_are_the_servers():
    """The client keeps its own copy of the job states (it ships without the server): the same
    names, values and ended states as the contract's."""
    from printserver import contract

    assert [(s.name, s.value) for s in JobState] == [(s.name, s.value) for s in contract.JobState]
    assert {s.value for s in JobState if s.ended} == {s.value for s in contract.ENDED_STATES}
