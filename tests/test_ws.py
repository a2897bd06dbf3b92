"""`WS /ws` against a real server (uvicorn on 127.0.0.1, real worker processes) with real
websocket clients: the snapshot, a whole job's frames, selection and rate, a stalled client,
a dead client, auth. Every frame received is checked against the frame models of the router."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import re
import socket
import struct
import time

import httpx
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from printserver.api.auth import Role
from printserver.api.routers.ws import MAX_QUEUED, _Client, wants
from printserver.contract import (
    CLIENT_MESSAGE,
    FRAME,
    ErrorFrame,
    Job,
    JobFrame,
    OverrideFrame,
    PrinterFrame,
    ProgressFrame,
    Subscription,
)

from conftest import REPO
from live import ENDED, LiveServer, line_job, wait_for


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("ws")) as s:
        yield s


@pytest.fixture
def http(server):
    with httpx.Client(base_url=server.url, timeout=10.0) as c:
        yield c
        for job in c.get("/jobs").json():
            if job["state"] not in ENDED:
                c.post(f"/jobs/{job['id']}/cancel")
        wait_for(lambda: all(j["state"] in ENDED for j in c.get("/jobs").json()), what="the jobs to end")


async def recv(ws, timeout=10.0) -> dict:
    frame = json.loads(await asyncio.wait_for(ws.recv(), timeout))
    FRAME.validate_python(frame)
    return frame


async def frames_until(ws, done, timeout=20.0) -> list[dict]:
    out = []
    async with asyncio.timeout(timeout):
        while True:
            out.append(await recv(ws))
            if done(out[-1]):
                return out


def ended(job_id):
    return lambda f: f["type"] == "job" and f["job"]["id"] == job_id and f["job"]["state"] in ENDED


def states(frames, job_id) -> list[str]:
    """The job's successive states, as its job frames told them."""
    out = []
    for f in frames:
        if f["type"] == "job" and f["job"]["id"] == job_id and (not out or out[-1] != f["job"]["state"]):
            out.append(f["job"]["state"])
    return out


def test_the_snapshot_holds_printers_queue_and_the_running_job(server, http):
    running = http.post("/jobs", json=line_job("long", 150.0, 100.0)).json()
    queued = http.post("/jobs", json=line_job("queued", 5.0)).json()
    held = http.post("/jobs", json=line_job("held", 5.0, hold=True)).json()
    wait_for(lambda: http.get(f"/jobs/{running['id']}").json()["state"] == "processing", what="processing")

    async def go():
        async with connect(server.ws_url) as ws:
            return await recv(ws)

    snap = asyncio.run(go())
    assert snap["type"] == "snapshot" and snap["resync"] is False
    assert snap["subscription"] == {"printer": None, "job": None, "rate": None}
    printers = {p["name"]: p for p in snap["printers"]}
    assert list(printers) == ["cartesian", "two-link"]
    assert printers["cartesian"]["state"] == "processing" and printers["cartesian"]["job"] == running["id"]
    assert printers["two-link"]["state"] == "idle"
    assert printers["cartesian"]["joints"] == http.get("/printers/cartesian").json()["joints"]
    jobs = {j["id"]: j["state"] for j in snap["jobs"]}
    assert jobs == {running["id"]: "processing", queued["id"]: "pending", held["id"]: "held"}


def test_a_whole_job_pending_processing_progress_completed(server, http):
    async def go():
        async with connect(server.ws_url + "?printer=cartesian") as ws, httpx.AsyncClient(base_url=server.url) as c:
            assert (await recv(ws))["type"] == "snapshot"
            job = (await c.post("/jobs", json=line_job("whole", 60.0, 150.0))).json()
            frames = await frames_until(ws, ended(job["id"]))
            return job, frames, await frames_until(ws, lambda f: f["type"] == "printer")

    job, frames, after = asyncio.run(go())
    jid = job["id"]
    assert states(frames, jid) == ["pending", "processing", "completed"]
    assert all(f.get("printer", "cartesian") == "cartesian" for f in frames)
    started = next(i for i, f in enumerate(frames) if f["type"] == "job" and f["job"]["state"] == "processing")
    progress = [(i, f) for i, f in enumerate(frames) if f["type"] == "progress"]
    assert len(progress) > 20
    assert all(started < i and f["job"] == jid for i, f in progress)
    p = [f["progress"] for _, f in progress]
    s = [f["s"] for _, f in progress]
    assert p == sorted(p) and s == sorted(s) and p[-1] == 1.0
    report = frames[-1]["job"]["report"]
    assert frames[-1]["job"]["progress"] == 1.0 and report["completed"] is True
    # The machine may start off home (the last test canceled a job): s ends at the path's length.
    assert s[-1] == pytest.approx(report["distance_mm"], abs=1e-3)
    last = progress[-1][1]
    assert last["position"] == pytest.approx([0.0, 0.0, 0.0], abs=1e-3)
    # Joint speed and acceleration: the x axis carries the whole motion of this job.
    # Only the job's first frame (its first step) has none; a busy writer may have coalesced it away.
    assert all((f["joint_v"] is None) == (f["t"] < 0.0015) for _, f in progress)
    moving = [f for _, f in progress if f["joint_v"] is not None]
    assert all(len(f["joint_v"]) == 3 for f in moving)
    vx = [abs(f["joint_v"][0]) for f in moving]
    assert max(vx) == pytest.approx(max(f["speed"] for f in moving), rel=0.05)
    assert max(vx) <= 500.0 * 1.02
    assert all(f["joint_v"][1] == 0.0 and f["joint_v"][2] == 0.0 for f in moving)
    assert max(abs(f["joint_a"][0]) for f in moving[1:]) <= 5000.0 * 1.05
    # The printer frames follow the job: processing while it ran, idle once it had completed.
    assert "processing" in [f["resource"]["state"] for f in frames if f["type"] == "printer"]
    assert after[-1]["resource"]["state"] == "idle" and after[-1]["resource"]["job"] is None


def test_rate_limit_and_selection(server, http):
    """One client at 5 progress frames per second, one at full rate, one watching the other printer."""

    async def go():
        async with (
            connect(server.ws_url + "?rate=5") as slow,
            connect(server.ws_url) as fast,
            connect(server.ws_url + "?printer=two-link") as other,
            httpx.AsyncClient(base_url=server.url) as c,
        ):
            for ws in (slow, fast, other):
                assert (await recv(ws))["type"] == "snapshot"
            job = (await c.post("/jobs", json=line_job("rated", 100.0, 100.0))).json()
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            got_slow = await frames_until(slow, ended(job["id"]))
            span = loop.time() - t0
            got_fast = await frames_until(fast, ended(job["id"]))
            with pytest.raises(TimeoutError):
                print(await recv(other, timeout=0.3))
            return job, span, got_slow, got_fast

    job, span, got_slow, got_fast = asyncio.run(go())
    n_slow = sum(f["type"] == "progress" for f in got_slow)
    n_fast = sum(f["type"] == "progress" for f in got_fast)
    # At most 5 per second, plus the one brought forward ahead of each job frame.
    assert 3 <= n_slow <= span * 5 + 3, (n_slow, span)
    assert n_fast >= 4 * n_slow, (n_fast, n_slow)
    for got in (got_slow, got_fast):
        assert states(got, job["id"]) == ["pending", "processing", "completed"]
        assert [f for f in got if f["type"] == "progress"][-1]["progress"] == 1.0


def test_a_subscribe_message_changes_the_selection(server, http):
    async def go():
        async with connect(server.ws_url + "?printer=two-link") as ws, httpx.AsyncClient(base_url=server.url) as c:
            assert (await recv(ws))["subscription"]["printer"] == ["two-link"]
            other = (await c.post("/jobs", json=line_job("other", 5.0))).json()
            job = (await c.post("/jobs", json=line_job("mine", 40.0, 100.0))).json()
            await ws.send(json.dumps({"type": "subscribe", "printer": "cartesian", "job": job["id"], "rate": 50}))
            frames = await frames_until(ws, lambda f: f["type"] == "snapshot")
            assert all(f["type"] == "printer" or f.get("printer") != "cartesian" for f in frames)
            snap = frames[-1]
            assert snap["subscription"] == {"printer": ["cartesian"], "job": job["id"], "rate": 50.0}
            assert {j["id"] for j in snap["jobs"]} <= {job["id"]}
            await ws.send(json.dumps({"type": "subscribe", "printer": "nowhere"}))
            error = await frames_until(ws, lambda f: f["type"] == "error")
            assert "nowhere" in error[-1]["detail"]
            await ws.send("{not json")
            error = await frames_until(ws, lambda f: f["type"] == "error")
            assert "unreadable message" in error[-1]["detail"]
            return other, job, await frames_until(ws, ended(job["id"]))

    other, job, frames = asyncio.run(go())
    assert all(f["job"] == job["id"] for f in frames if f["type"] in ("progress", "event"))
    assert all(f["job"]["id"] == job["id"] for f in frames if f["type"] == "job")
    assert frames[-1]["job"]["state"] == "completed"


def _raw_websocket(port: int, rcvbuf: int) -> socket.socket:
    """A websocket that never reads a frame: the handshake by hand, with a small receive buffer."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


def _send_text(sock: socket.socket, text: str) -> None:
    """One masked text frame, as a client must send it (RFC 6455 section 5.3)."""
    data, mask = text.encode(), os.urandom(4)
    assert len(data) < 126
    sock.sendall(bytes([0x81, 0x80 | len(data)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))


def _stall(sock: socket.socket, client) -> int:
    """Ask for snapshots until the server's sends to this never-reading socket stop completing."""
    last, still = -1, 0
    for _ in range(3000):
        _send_text(sock, json.dumps({"type": "subscribe"}))
        time.sleep(0.002)
        still, last = (still + 1, last) if client.sent == last else (0, client.sent)
        if still >= 250:  # 0.5 s and more without a completed send: its writer is blocked
            return last
    raise AssertionError(f"the server kept sending to a socket that does not read ({client.sent} frames)")


def test_a_stalled_client_does_not_hold_up_another_and_a_dead_one_is_dropped(server, http):
    stalled = _raw_websocket(server.port, 1024)
    try:
        wait_for(lambda: server.hub is not None and len(server.hub.clients) == 1, what="the stalled client")
        stuck = next(iter(server.hub.clients))
        sent_stalled = _stall(stalled, stuck)

        async def go():
            async with connect(server.ws_url) as ws, httpx.AsyncClient(base_url=server.url) as c:
                assert (await recv(ws))["type"] == "snapshot"
                job = (await c.post("/jobs", json=line_job("beside a stalled one", 150.0, 100.0))).json()
                return job, await frames_until(ws, ended(job["id"]))

        job, frames = asyncio.run(go())
        progress = [f for f in frames if f["type"] == "progress"]
        assert states(frames, job["id"]) == ["pending", "processing", "completed"]
        assert progress[-1]["progress"] == 1.0 and len(progress) > 100
        # Meanwhile the stalled client's writer stayed blocked in one send; it holds nothing for
        # later but the note that it is owed a snapshot (it asked for one while stalled).
        assert stuck.sent == sent_stalled
        assert stuck.snapshot is False and not stuck.latest and not stuck.ordered
    finally:
        # Gone without a closing handshake (RST): the server notices and drops it.
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        stalled.close()
    wait_for(lambda: not server.hub.clients, 15.0, "the dead client to be dropped")


@pytest.fixture(scope="module")
def guarded(tmp_path_factory):
    with LiveServer(
        tmp_path_factory.mktemp("ws-auth"),
        ("cartesian",),
        workers=False,
        tokens={"op-secret": Role.OPERATOR, "view-secret": Role.VIEWER},
    ) as s:
        yield s


def _closed(url: str, first: str | None = None) -> tuple[int, str]:
    async def go():
        async with connect(url) as ws:
            if first is not None:
                await ws.send(first)
            with pytest.raises(ConnectionClosed) as e:
                while True:
                    assert (await recv(ws))["type"] == "error"
            return e.value.rcvd.code, e.value.rcvd.reason

    return asyncio.run(go())


def test_a_client_without_a_token_is_told_at_once(guarded):
    async def go():
        async with connect(guarded.ws_url) as ws:
            return await recv(ws, timeout=2.0)

    frame = asyncio.run(go())
    assert frame["type"] == "error" and '"type": "auth"' in frame["detail"]


def test_a_viewer_token_is_enough_to_watch(guarded):
    async def go(url, first=None):
        async with connect(url) as ws:
            if first is not None:
                await ws.send(first)
                assert (await recv(ws))["type"] == "error"  # the hint that a token is needed
            return await recv(ws)

    assert asyncio.run(go(guarded.ws_url + "?token=view-secret"))["type"] == "snapshot"
    assert asyncio.run(go(guarded.ws_url + "?token=op-secret"))["type"] == "snapshot"
    auth = json.dumps({"type": "auth", "token": "view-secret"})
    assert asyncio.run(go(guarded.ws_url, auth))["type"] == "snapshot"


def test_bad_tokens_and_bad_queries_close_with_a_reason(guarded):
    assert _closed(guarded.ws_url + "?token=guess") == (4401, "unknown token")
    assert _closed(guarded.ws_url, json.dumps({"type": "auth", "token": "guess"})) == (4401, "unknown token")
    code, reason = _closed(guarded.ws_url, json.dumps({"type": "subscribe"}))
    assert code == 4401 and "auth message" in reason
    code, reason = _closed(guarded.ws_url + "?token=view-secret&rate=0")
    assert code == 1008 and reason.startswith("query: rate")
    code, reason = _closed(guarded.ws_url + "?token=view-secret&printer=nowhere")
    assert code == 1008 and "nowhere" in reason


# --- the documented frames --------------------------------------------------------------------


def test_the_documented_frames_and_messages_are_what_the_models_define():
    text = (REPO / "README.md").read_text()
    blocks = re.findall(r"<!-- example: (ws-frame|ws-message) -->\s*```json\n(.*?)```", text, re.S)
    kinds = [
        FRAME.validate_json(body).type if kind == "ws-frame" else CLIENT_MESSAGE.validate_json(body).type
        for kind, body in blocks
    ]
    assert sorted(kinds) == sorted(["subscribe", "auth", "snapshot", "job", "printer", "progress", "event", "error"])


# --- one client's pending frames, without a network ------------------------------------------


def _progress(printer: str, i: int) -> ProgressFrame:
    """The i-th progress frame of job 1 (its `s` is i)."""
    return ProgressFrame(
        job=1,
        printer=printer,
        state="processing",
        progress=0.0,
        s=float(i),
        speed=0.0,
        set_speed=0.0,
        override=OverrideFrame(operator=1.0, limiter=1.0),
        joints=[0.0],
    )


def _job(printer: str, state: str) -> JobFrame:
    return JobFrame(
        job=Job(
            id=1,
            name="j",
            printer=printer,
            state=state,
            state_reason=None,
            priority=50,
            progress=0.0,
            submitted_at="2026-01-01T00:00:00.000Z",
            started_at=None,
            ended_at=None,
            report=None,
        )
    )


def test_latest_progress_wins_and_goes_out_ahead_of_the_next_job_frame():
    async def go():
        c = _Client(Subscription())
        for i in range(50):
            c.offer(_progress("a", i))
            c.offer(_progress("b", i))
        c.offer(_job("a", "completed"))
        out, later = c.due(now=100.0)
        assert [(f.type, getattr(f, "s", None)) for f in out] == [("progress", 49), ("job", None), ("progress", 49)]
        assert [out[0].printer, out[1].job.printer, out[2].printer] == ["a", "a", "b"]
        assert later is None and c.coalesced == 98

    asyncio.run(go())


def test_the_rate_holds_back_progress_but_never_job_frames():
    async def go():
        c = _Client(Subscription(rate=2.0))
        c.offer(_progress("a", 0))
        assert [f.s for f in c.due(now=10.0)[0]] == [0]
        c.offer(_progress("a", 1))
        out, later = c.due(now=10.1)
        assert out == [] and later == pytest.approx(10.5)
        c.offer(_progress("a", 2))
        assert [f.s for f in c.due(now=10.5)[0]] == [2]
        c.offer(_job("a", "processing"))
        assert [f.type for f in c.due(now=10.6)[0]] == ["job"]

    asyncio.run(go())


def test_an_overflowing_client_is_owed_a_snapshot_instead_of_the_frames_it_missed():
    async def go():
        c = _Client(Subscription())
        for i in range(MAX_QUEUED + 1):
            c.offer(_job("a", "processing" if i % 2 else "stopped"))
        assert c.snapshot is True and c.resyncs == 1 and not c.ordered and not c.latest
        c.offer(_progress("a", 0))
        assert not c.latest, "nothing is queued until the snapshot has gone out"

    asyncio.run(go())


def test_a_selection_keeps_what_it_names():
    only_b = Subscription(printer=["b"])
    assert wants(only_b, _progress("b", 0)) and not wants(only_b, _progress("a", 0))
    assert not wants(only_b, _job("a", "pending")) and wants(only_b, ErrorFrame(detail="x"))
    job2 = Subscription(job=2)
    # The printer resource is left out (model_construct): the selection reads only the name.
    assert not wants(job2, _progress("b", 0)) and wants(job2, PrinterFrame.model_construct(printer="b"))
