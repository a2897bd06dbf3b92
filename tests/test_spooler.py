"""The queue policy of the service layer, without machines: seeded random operation sequences over
many jobs against the contract's lifecycle table, checking every answer and the queue order."""

import json
import random

import pytest

from printserver.broker import PrinterChanged
from printserver.config import demo_printer
from printserver.contract import TRANSITIONS, JobState, Trigger, next_state
from printserver.errors import Conflict, NotFound
from printserver.spooler import Spooler
from printserver.store import Store

# The operator's operations; with no machine no job is ever processing or stopped.
OPERATIONS = (Trigger.HOLD, Trigger.RELEASE, Trigger.CANCEL, Trigger.PAUSE, Trigger.RESUME)


def test_the_lifecycle_table_is_what_the_contract_says():
    """Written out independently of the table: from where each operation and report leads."""
    P, H, R, S, D, C, A = (
        JobState.PENDING,
        JobState.HELD,
        JobState.PROCESSING,
        JobState.STOPPED,
        JobState.COMPLETED,
        JobState.CANCELED,
        JobState.ABORTED,
    )
    expected = {(P, "hold"): H, (H, "release"): P, (P, "start"): R, (R, "pause"): S, (S, "resume"): R}
    expected |= {(x, "cancel"): C for x in (P, H, R, S)}
    for x in (R, S):
        expected |= {
            (x, "paused"): S,
            (x, "resumed"): R,
            (x, "completed"): D,
            (x, "canceled"): C,
            (x, "stopped"): S,
            (x, "aborted"): A,
        }
    assert {(t.source, t.trigger.value): t.target for t in TRANSITIONS} == expected
    assert len(TRANSITIONS) == len(expected), "one row per (state, trigger)"
    for state in JobState:
        for trigger in Trigger:
            assert next_state(state, trigger) == expected.get((state, trigger.value))
    assert not any(t.source.ended for t in TRANSITIONS), "an ended job never changes"


def _spooler(tmp_path, store=None):
    printers = [demo_printer("cartesian"), demo_printer("two-link")]
    return Spooler(printers, store or Store(tmp_path / "spool.db"))


def _put(store, rng, i):
    return store.insert_job(
        name=f"j{i}",
        printer=rng.choice(["cartesian", "two-link"]),
        priority=rng.randint(1, 100),
        state=rng.choice([JobState.PENDING, JobState.HELD]),
        state_reason=None,
        document=json.dumps({"name": f"j{i}"}),
        report=None,
        at=float(i),
    ).id


@pytest.mark.parametrize("seed", range(4))
def test_random_operation_sequences_follow_the_transition_table(tmp_path, seed):
    rng = random.Random(seed)
    store = Store(tmp_path / "spool.db")
    sp = _spooler(tmp_path, store)
    model = {}
    for i in range(40):
        job_id = _put(store, rng, i)
        model[job_id] = store.get_job(job_id).state
    for step in range(600):
        job_id = rng.choice(list(model) + [10_000])
        op = rng.choice([*(t.value for t in OPERATIONS), "delete"])
        if job_id not in model:
            with pytest.raises(NotFound):
                getattr(sp, f"{op}_job" if op == "delete" else op)(job_id)
            continue
        before = model[job_id]
        if op == "delete":
            if before.ended:
                sp.delete_job(job_id)
                del model[job_id]
            else:
                with pytest.raises(Conflict) as e:
                    sp.delete_job(job_id)
                assert e.value.extra["state"] == before.value
            continue
        after = next_state(before, Trigger(op))
        if after is not None:
            job = getattr(sp, op)(job_id)
            assert job.state is after
            model[job_id] = after
        else:
            with pytest.raises(Conflict) as e:
                getattr(sp, op)(job_id)
            assert e.value.extra["state"] == before.value and f"cannot {op}" in e.value.detail
        if step % 50 == 0:
            for job in store.list_jobs():
                assert job.state is model[job.id]
                assert (job.ended_at is not None) == job.state.ended
            for printer in ("cartesian", "two-link"):
                queue = sp.queue(printer)
                assert [j.id for j in queue] == sorted(
                    (j for j, s in model.items() if s is JobState.PENDING and store.get_job(j).printer == printer),
                    key=lambda j: (-store.get_job(j).priority, j),
                )
    # Every state change is in the history, in order, ending in the job's current state.
    for job_id, state in model.items():
        changes = [h.state for h in store.history(job_id=job_id) if h.kind == "state"]
        assert changes[-1] is state


def test_printer_pause_is_kept_and_unknown_printers_are_named(tmp_path):
    sp = _spooler(tmp_path)
    view = sp.pause_printer("two-link")
    assert view.state == "stopped" and view.state_reason == "paused by the operator"
    assert sp.pause_printer("two-link").state == "stopped"
    sp2 = _spooler(tmp_path, Store(tmp_path / "spool.db"))
    assert sp2.printer_view("two-link").state == "stopped"
    assert sp2.resume_printer("two-link").state == "idle"
    with pytest.raises(NotFound, match="the printers are cartesian, two-link"):
        sp2.printer_view("ur5")
    with pytest.raises(ValueError, match="unique"):
        Spooler([demo_printer("cartesian")] * 2, Store(tmp_path / "other.db"))


def test_frames_reach_asyncio_subscribers_from_other_threads(tmp_path):
    import asyncio
    import threading

    sp = _spooler(tmp_path)
    store = sp.store
    job_id = _put(store, random.Random(1), 0)
    state = store.get_job(job_id).state

    async def main():
        sp.broker.attach(asyncio.get_running_loop())
        q = sp.broker.subscribe(maxsize=2)
        op = "hold" if state is JobState.PENDING else "release"
        t = threading.Thread(target=getattr(sp, op), args=(job_id,))
        t.start()
        frame = await asyncio.wait_for(q.get(), 5.0)
        t.join()
        assert frame.type == "job" and frame.job.id == job_id
        for _ in range(5):  # a slow subscriber keeps only the newest frames
            sp.pause_printer("cartesian")
            sp.resume_printer("cartesian")
        await asyncio.sleep(0.05)
        assert q.qsize() == 2 and isinstance(q.get_nowait(), PrinterChanged)
        sp.broker.unsubscribe(q)
        snap = sp.snapshot()
        assert snap.type == "snapshot" and [p.name for p in snap.printers] == ["cartesian", "two-link"]
        assert [j.id for j in snap.jobs] == [job_id]

    asyncio.run(main())
