"""Issue 14, items 4 and 5: no request gets a 500, and the spool never loses what it acknowledged.

A real uvicorn server on 127.0.0.1 (tests/live.py). Each hostile request the issue found answered
500 (nested JSON, nested G-code, a NUL in a monitor path) is sent and must get a 4xx; a spool
whose database file was deleted under the running server answers 503 instead of a 201 that no
restart would find; a damaged or read-only spool is refused at start with a message naming the
file; `printserver backup` copies a spool while the server runs.
"""

from __future__ import annotations

import json
import logging
import shutil
import socket
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from printserver.contract import JobState
from printserver.store import Store, StoreError

from hostile import hostile_requests
from live import LiveServer, line_job, wait_for

PRINTSERVER = str(Path(sys.executable).with_name("printserver"))


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("no500"), ("cartesian",), workers=False) as s:
        yield s


def test_no_hostile_request_gets_a_500(c):
    answers = [(m, url, c.request(m, url, **kw)) for m, url, kw in hostile_requests()]
    bad = [(m, url[:60], r.status_code, r.text[:200]) for m, url, r in answers if not 400 <= r.status_code < 500]
    assert not bad, bad
    for _, _, r in answers:
        assert r.headers["content-type"].startswith("application/json") and r.json()["detail"]
    assert c.get("/printers").status_code == 200


def test_a_client_that_leaves_mid_body_is_no_internal_error(server, caplog):
    # Found by the soak (tests/bench/soak.py): each client that hung up while its body was on the
    # way was logged as a fault of ours, with two tracebacks.
    caplog.set_level(logging.INFO)
    with socket.create_connection(("127.0.0.1", server.port)) as s:
        s.sendall(
            b"POST /jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b'Content-Length: 1000\r\n\r\n{"name": "gone"'
        )
    wait_for(
        lambda: any("the client left" in r.getMessage() or r.levelno >= logging.ERROR for r in caplog.records),
        20.0,
        "the server to see the client leave",
    )
    assert not [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


def test_a_spool_deleted_under_the_server_acknowledges_nothing(tmp_path):
    data = tmp_path / "spool"
    with LiveServer(data, ("cartesian",), workers=False) as s, s.client() as c:
        kept = c.post("/jobs", json=line_job("kept", hold=True))
        assert kept.status_code == 201
        shutil.rmtree(data)
        for _ in range(2):
            r = c.post("/jobs", json=line_job("lost"))
            assert r.status_code == 503 and "gone" in r.json()["detail"] and r.headers["retry-after"], r.text
        r = c.post("/printers/cartesian/pause")
        assert r.status_code == 503, r.text
        assert c.get("/printers").status_code == 200


def test_a_damaged_spool_is_refused_at_start_with_the_file_named(tmp_path):
    path = tmp_path / "spool.db"
    store = Store(path)
    for i in range(200):
        store.insert_job(
            name=f"j{i}",
            printer="p",
            priority=50,
            state=JobState.PENDING,
            state_reason=None,
            document="{}" * 200,
            report=None,
            at=0.0,
        )
    store.close()
    raw = bytearray(path.read_bytes())
    page = 4096
    assert len(raw) > 4 * page
    raw[2 * page : len(raw) - page] = b"\xa5" * (len(raw) - 3 * page)  # the header (page 1) stays good
    path.write_bytes(bytes(raw))
    with pytest.raises(StoreError, match="damaged") as e:
        Store(path)
    assert str(path) in str(e.value) and "backup" in str(e.value)
    out = subprocess.run(
        [PRINTSERVER, "serve", "--data", str(tmp_path), "--port", "1"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 2 and "damaged" in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_a_read_only_spool_is_refused_at_start(tmp_path):
    path = tmp_path / "spool.db"
    Store(path).close()
    subprocess.run(["chattr", "+i", str(path)], check=True)
    try:
        with pytest.raises(StoreError, match="writable"):
            Store(path)
    finally:
        subprocess.run(["chattr", "-i", str(path)], check=True)


def test_backup_copies_the_spool_while_the_server_runs(tmp_path):
    with LiveServer(tmp_path / "data", ("cartesian",), workers=False) as s, s.client() as c:
        ids = [c.post("/jobs", json=line_job(f"b{i}", hold=True)).json()["id"] for i in range(3)]
        out = subprocess.run(
            [PRINTSERVER, "backup", str(tmp_path / "copy.db"), "--data", str(tmp_path / "data")],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 0, out.stderr
        again = subprocess.run(
            [PRINTSERVER, "backup", str(tmp_path / "copy.db"), "--data", str(tmp_path / "data")],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert again.returncode == 2 and "exists" in again.stderr
    copy = Store(tmp_path / "copy.db")
    assert [j.id for j in copy.list_jobs()] == ids
    assert copy.get_document(ids[0]) is not None
    with sqlite3.connect(tmp_path / "copy.db") as db:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def test_printctl_says_the_server_could_not_take_it_and_exits_1(tmp_path):
    from clients.printctl import printable

    data = tmp_path / "spool"
    job = tmp_path / "job.json"
    job.write_text(json.dumps(line_job("lost")))
    with LiveServer(data, ("cartesian",), workers=False) as s:
        shutil.rmtree(data)
        out = subprocess.run(
            [str(Path(sys.executable).with_name("printctl")), "--server", s.url, "submit", str(job)],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert out.returncode == 1, out
    assert "(503)" in out.stderr and "refused" not in out.stderr and "try again later" in out.stderr, out.stderr
    assert printable("job \x1b[2J\x00name\n") == "job \\x1b[2J\\x00name\\n"


def test_a_plan_the_door_cannot_keep_is_planned_again_where_the_job_runs(tmp_path, caplog):
    """DIR/plans/ not writable (here a file in its place): the job is still accepted, its dry run
    and its worker plan it themselves, and it completes; the server's log says so."""
    data = tmp_path / "spool"
    with LiveServer(data, ("cartesian",)) as s, s.client() as c:
        shutil.rmtree(data / "plans")
        (data / "plans").write_text("not a directory")
        r = c.post("/jobs", json=line_job("unkept"))
        assert r.status_code == 201, r.text
        url = f"/jobs/{r.json()['id']}"
        wait_for(lambda: c.get(url).json()["state"] == "completed", 60.0, "the job's end")
        done = c.get(url).json()
        assert done["report"]["completed"] is True and done["report"]["violations"] == {
            "position": 0,
            "velocity": 0,
            "acceleration": 0,
        }
    assert any("kept no plan" in rec.getMessage() for rec in caplog.records)


def test_the_door_keeps_no_plan_past_the_directorys_budget(tmp_path, monkeypatch):
    import printserver.spooler as spooler
    from printserver.config import demo_printer
    from printserver.drivers.registry import make_driver
    from printserver.jobdoc import parse_job
    from printserver.motion.feed_plan import plan_job

    cfg = demo_printer("cartesian")
    plan = plan_job(cfg, parse_job(line_job("budget")), make_driver(cfg))
    first = spooler._kept({"plan": plan}, str(tmp_path))
    kept = Path(first["plan_file"])
    assert first["plan"] is None and kept.is_file()
    monkeypatch.setattr(spooler, "PLAN_DIR_BYTES", kept.stat().st_size)
    assert spooler._kept({"plan": plan}, str(tmp_path)) == {"plan": None, "plan_file": None}
    assert list(tmp_path.iterdir()) == [kept]
