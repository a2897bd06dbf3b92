"""The SQLite spool: schema versions, queue order, history, crash recovery, durability under SIGKILL."""

import json
import random
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from printserver.contract import JobState
from printserver.store import MIGRATIONS, PrinterRow, Store, StoreError


def _add(store, printer="p", priority=50, state=JobState.PENDING, at=1.0, name="j", key=None):
    return store.insert_job(
        name=name,
        printer=printer,
        priority=priority,
        state=state,
        state_reason=None,
        document=json.dumps({"name": name}),
        report=None,
        at=at,
        key=key,
    )


def test_fresh_database_is_at_the_latest_version_in_wal_mode(tmp_path):
    s = Store(tmp_path / "spool.db")
    assert s.version == len(MIGRATIONS)
    db = sqlite3.connect(tmp_path / "spool.db")
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    s.close()
    # Opening again runs nothing twice.
    assert Store(tmp_path / "spool.db").version == len(MIGRATIONS)


def test_a_database_newer_than_the_code_is_refused(tmp_path):
    db = sqlite3.connect(tmp_path / "spool.db")
    db.execute(f"PRAGMA user_version = {len(MIGRATIONS) + 3}")
    db.close()
    with pytest.raises(StoreError, match="newer"):
        Store(tmp_path / "spool.db")


def test_migrations_upgrade_in_place_and_a_failed_step_changes_nothing(tmp_path):
    s = Store(tmp_path / "spool.db")
    job = _add(s, name="kept")
    s.close()
    broken = (*MIGRATIONS, "CREATE TABLE extra (x INTEGER); CREATE TABLE jobs (nope)")
    with pytest.raises(StoreError, match=f"version {len(MIGRATIONS) + 1}"):
        Store(tmp_path / "spool.db", migrations=broken)
    db = sqlite3.connect(tmp_path / "spool.db")
    assert db.execute("SELECT count(*) FROM sqlite_master WHERE name = 'extra'").fetchone()[0] == 0
    db.close()
    upgraded = Store(tmp_path / "spool.db", migrations=(*MIGRATIONS, "ALTER TABLE jobs ADD COLUMN owner TEXT"))
    assert upgraded.version == len(MIGRATIONS) + 1
    assert upgraded.get_job(job.id).name == "kept"


def test_a_spool_of_schema_1_takes_idempotency_keys_and_keeps_its_jobs(tmp_path):
    """A spool written before keys (schema 1, as main's servers and their fleet.db beside it
    leave it) is upgraded in place: its jobs are kept, keyless, and a key is unique from then on."""
    db = sqlite3.connect(tmp_path / "spool.db")
    db.executescript(MIGRATIONS[0])
    db.execute(
        "INSERT INTO jobs (name, printer, state, priority, submitted_at) VALUES ('old', 'p', 'pending', 50, 1.0)"
    )
    db.execute("INSERT INTO documents (job_id, body) VALUES (1, '{}')")
    db.execute("PRAGMA user_version = 1")
    db.commit()
    db.close()
    s = Store(tmp_path / "spool.db")
    assert s.version == len(MIGRATIONS) == 2
    assert s.get_job(1).name == "old" and s.get_document(1) == "{}"
    keyed = _add(s, name="new", at=2.0, key="k-1")
    assert s.job_by_key("k-1").id == keyed.id and [j.name for j in s.queue("p")] == ["old", "new"]
    with pytest.raises(sqlite3.IntegrityError):
        _add(s, name="again", at=3.0, key="k-1")
    assert [j.name for j in s.list_jobs()] == ["old", "new"]


def test_queue_order_is_priority_then_submission_over_random_queues(tmp_path):
    s = Store(tmp_path / "spool.db")
    rng = random.Random(7)
    for _ in range(300):
        _add(
            s,
            printer=rng.choice("ab"),
            priority=rng.randint(1, 100),
            state=rng.choice([JobState.PENDING, JobState.PENDING, JobState.HELD, JobState.COMPLETED]),
        )
    for printer in "ab":
        queue = s.queue(printer)
        everything = s.list_jobs(printer=printer, states=[JobState.PENDING])
        assert [j.id for j in queue] == [j.id for j in sorted(everything, key=lambda j: (-j.priority, j.id))]
        assert s.next_pending(printer).id == queue[0].id
        assert all(j.printer == printer and j.state is JobState.PENDING for j in queue)
    assert [j.id for j in s.list_jobs()] == sorted(j.id for j in s.list_jobs())
    assert len(s.list_jobs(limit=10, offset=5)) == 10


def test_state_changes_are_recorded_with_the_job_and_delete_removes_everything(tmp_path):
    s = Store(tmp_path / "spool.db")
    job = _add(s)
    s.update_job(job.id, at=2.0, state=JobState.PROCESSING, started_at=2.0)
    s.set_progress(job.id, 0.25)
    s.add_event(at=2.5, printer="p", kind="limiter", message="pulse", job_id=job.id, data={"joint": "j1"})
    done = s.update_job(job.id, at=3.0, state="completed", ended_at=3.0, report={"completed": True})
    assert done.state is JobState.COMPLETED and done.progress == 0.25 and done.report == {"completed": True}
    kinds = [(h.kind, h.state) for h in s.history(job_id=job.id)]
    assert kinds == [
        ("state", JobState.PENDING),
        ("state", JobState.PROCESSING),
        ("limiter", None),
        ("state", JobState.COMPLETED),
    ]
    with pytest.raises(ValueError, match="not updatable"):
        s.update_job(job.id, at=4.0, printer="other")
    with pytest.raises(KeyError):
        s.update_job(999, at=4.0, state=JobState.CANCELED)
    assert s.delete_job(job.id) and not s.delete_job(job.id)
    assert s.get_job(job.id) is None and s.get_document(job.id) is None and s.history(job_id=job.id) == []


def test_the_rows_writes_return_are_the_rows_stored_over_random_changes(tmp_path):
    # insert_job and update_job hand back the row from RETURNING: it must be what a fresh read sees.
    rng = random.Random(7)
    s = Store(tmp_path / "spool.db")
    jobs = [
        _add(
            s,
            printer=rng.choice("pq"),
            priority=rng.randint(1, 100),
            at=float(i),
            state=rng.choice([JobState.PENDING, JobState.HELD]),
        )
        for i in range(30)
    ]
    for job in jobs:
        assert s.get_job(job.id) == job
    for step in range(200):
        job = rng.choice(jobs)
        fields = rng.choice(
            [
                {"state": rng.choice(list(JobState)), "state_reason": rng.choice([None, "why"])},
                {"progress": rng.random()},
                {"report": {"completed": rng.random() < 0.5}},
                {"started_at": float(step), "ended_at": None},
                {},
            ]
        )
        got = s.update_job(job.id, at=100.0 + step, **fields)
        assert got == s.get_job(job.id)
        assert all(getattr(got, k) == (JobState(v) if k == "state" else v) for k, v in fields.items())
    with pytest.raises(KeyError):
        s.update_job(999, at=1.0)


def test_a_report_with_nan_is_refused_without_changing_the_job(tmp_path):
    s = Store(tmp_path / "spool.db")
    job = _add(s)
    with pytest.raises(ValueError):
        s.update_job(job.id, at=2.0, state=JobState.COMPLETED, report={"x": float("nan")})
    assert s.get_job(job.id).state is JobState.PENDING


def test_recovery_aborts_interrupted_jobs_and_stops_their_printers(tmp_path):
    s = Store(tmp_path / "spool.db")
    running = _add(s, printer="a")
    s.update_job(running.id, at=2.0, state=JobState.PROCESSING, started_at=2.0, report={"completed": True})
    s.set_progress(running.id, 0.4)
    paused = _add(s, printer="b")
    s.update_job(paused.id, at=2.0, state=JobState.STOPPED, state_reason="paused by the operator")
    waiting = _add(s, printer="a")
    held = _add(s, printer="c", state=JobState.HELD)
    s.save_printer(PrinterRow("a", False, None, 0.5))
    aborted = s.abort_interrupted(at=5.0, reason="the server stopped")
    assert [j.id for j in aborted] == [running.id, paused.id]
    job = s.get_job(running.id)
    assert (job.state, job.state_reason, job.progress, job.report, job.ended_at) == (
        JobState.ABORTED,
        "the server stopped",
        0.4,
        {"completed": True},
        5.0,
    )
    assert s.get_job(waiting.id).state is JobState.PENDING and s.get_job(held.id).state is JobState.HELD
    a, b, c = s.get_printer("a"), s.get_printer("b"), s.get_printer("c")
    assert a.paused and f"job {running.id}" in a.reason and a.override == 0.5
    assert b.paused and not c.paused
    assert s.abort_interrupted(at=6.0, reason="again") == []


_WRITER = """
import json, sys
from printserver.contract import JobState
from printserver.store import Store
s = Store(sys.argv[1])
for i in range(10_000):
    j = s.insert_job(name=f"j{i}", printer="p", priority=50, state=JobState.PENDING, state_reason=None,
                     document=json.dumps({"i": i}), report=None, at=float(i))
    print(j.id, flush=True)
"""


def test_every_acknowledged_job_survives_a_sigkill(tmp_path):
    path = tmp_path / "spool.db"
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=str(Path(__file__).parent.parent),
    )
    acked = [int(proc.stdout.readline()) for _ in range(40)]
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    s = Store(path)
    ids = [j.id for j in s.list_jobs()]
    assert ids[: len(acked)] == acked
    for job_id in ids:
        assert json.loads(s.get_document(job_id))["i"] == job_id - 1
