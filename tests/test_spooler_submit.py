"""Submission through the real app (no workers, so accepted jobs wait in the queue): the document
and the dry run at the door, IPP's Validate-Job, priorities and hold, and refusals that say where
and why and store nothing."""

import json
import time
from importlib import resources

from fastapi.testclient import TestClient

from printserver.api import Settings, create_app
from printserver.config import PrinterConfig, demo_printer, demo_printers, parse_printer
from printserver.contract import JobState
from printserver.store import Store


def _line_job(name="bracket", length_d=20.0, **extra):
    return {
        "name": name,
        "feed": 100.0,
        "moves": [{"type": "line", "to": [length_d, 0.0, 0.0]}, {"type": "line", "to": [0.0, 0.0, 0.0]}],
        **extra,
    }


def _variant(demo: str, name: str, **spool) -> PrinterConfig:
    """A demo printer under another name, with its own [spool] section."""
    text = resources.files("printserver").joinpath("demo_printers", f"{demo}.toml").read_text()
    text = text.replace(f'name = "{demo}"', f'name = "{name}"')
    text += "\n[spool]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in spool.items())
    return parse_printer(text, source=name)


# Around the two-link arm's base: joint 1 meets its 90 degree limit on the way.
ARC_PAST_J1 = {
    "name": "sweep",
    "feed": 300.0,
    "moves": [
        {"type": "line", "to": [400.0, 100.0, 0.0]},
        {"type": "arc", "to": [400.0, 100.0, 0.0], "center": [0.0, 0.0, 0.0], "turns": 1},
    ],
}


def _with_report(c, job_id, timeout=30.0):
    """The job once the dry run that follows its acceptance has reported."""
    end = time.monotonic() + timeout
    while (job := c.get(f"/jobs/{job_id}").json())["report"] is None:
        assert time.monotonic() < end, "no dry-run report"
        time.sleep(0.02)
    return job


def _client(tmp_path, printers=None, default="cartesian"):
    """The app without workers; a job that names no printer goes to `default`."""
    printers = printers or demo_printers()
    return TestClient(
        create_app(Settings(printers=printers, data_dir=tmp_path, start_workers=False, default_printer=default)),
        base_url="http://127.0.0.1",
    )


def test_submit_queues_the_document_with_its_dry_run_report(tmp_path):
    with _client(tmp_path) as c:
        r = c.post("/jobs", json=_line_job())
        assert r.status_code == 201, r.text
        job = r.json()
        assert r.headers["location"] == f"/jobs/{job['id']}"
        assert (job["name"], job["printer"], job["state"], job["priority"], job["progress"]) == (
            "bracket",
            "cartesian",
            "pending",
            50,
            0.0,
        )
        assert job["started_at"] is None and job["ended_at"] is None
        assert c.get(f"/jobs/{job['id']}/document").json() == _line_job()
        done = _with_report(c, job["id"])
        assert done["report"]["completed"] is True and done["report"]["distance_mm"] > 39.0
        assert done["state_reason"] is None and done["state"] == "pending"


def test_priority_and_hold_come_from_the_document_or_the_query(tmp_path):
    with _client(tmp_path) as c:
        a = c.post("/jobs", json=_line_job("a")).json()
        b = c.post("/jobs", json=_line_job("b", priority=80)).json()
        d = c.post("/jobs", params={"priority": 90}, json=_line_job("d", priority=10)).json()
        e = c.post("/jobs", json=_line_job("e", hold=True)).json()
        f = c.post(
            "/jobs",
            params={"hold": "true", "printer": "two-link"},
            json=_line_job("f", length_d=10.0) | {"moves": [{"type": "line", "to": [400.0, 100.0, 0.0]}]},
        )
        assert f.status_code == 201, f.text
        assert (b["priority"], d["priority"], e["state"], f.json()["state"], f.json()["printer"]) == (
            80,
            90,
            "held",
            "held",
            "two-link",
        )
        assert [j["id"] for j in c.get("/printers/cartesian/queue").json()] == [d["id"], b["id"], a["id"]]
        assert c.post("/jobs", params={"priority": 101}, json=_line_job()).status_code == 422
        r = c.post("/jobs", json=_line_job(priority=0))
        assert r.status_code == 422 and "priority" in r.json()["detail"]


def test_validate_answers_the_simulate_report_and_queues_nothing(tmp_path):
    with _client(tmp_path) as c:
        r = c.post("/jobs", params={"validate": "true"}, json=_line_job())
        assert r.status_code == 200
        report = r.json()
        assert {"completed", "stop_reason", "duration_s", "distance_mm", "violations", "joints", "limiter"} <= set(
            report
        )
        assert report["completed"] is True and [j["name"] for j in report["joints"]] == ["x", "y", "z"]
        assert c.get("/jobs").json() == []
        assert c.post("/jobs", params={"validate": "true"}, json={"name": "x"}).status_code == 422


def test_refusals_name_the_place_and_store_nothing(tmp_path):
    bad_docs = [
        (b'{"name": "x", "feed": 10, "moves": [', "(document)", "malformed JSON"),
        (
            json.dumps(_line_job() | {"moves": [{"type": "line", "to": [1, 0, 0], "speed": 3}]}),
            "moves[0].speed",
            "unknown field",
        ),
        (json.dumps(_line_job() | {"moves": [{"type": "spiral"}]}), "moves[0].type", "spiral"),
        (b'{"name": "x", "feed": NaN, "moves": [{"type": "line", "to": [1, 0, 0]}]}', "feed", "finite"),
        (
            json.dumps(_line_job(printer="two-link") | {"moves": [{"type": "line", "to": [700.0, 0, 0]}]}),
            "moves[0].to",
            "cannot reach",
        ),
        (json.dumps(_line_job(printer="nope")), "printer", "nope"),
        (b"[1, 2]", "(document)", "JSON object"),
        ("\xff".encode("latin-1"), "(document)", "UTF-8"),
    ]
    with _client(tmp_path) as c:
        for body, where, why in bad_docs:
            r = c.post("/jobs", content=body, headers={"Content-Type": "application/json"})
            assert r.status_code == 422, (body, r.text)
            detail = r.json()["detail"]
            assert isinstance(detail, str) and detail.startswith(where) and why in detail, (body, detail)
            assert r.json()["where"].startswith(where.split("[")[0].split(".")[0])
        assert c.get("/jobs").json() == []
    assert Store(tmp_path / "spool.db").list_jobs() == []


def test_more_moves_than_the_printer_accepts_is_refused(tmp_path):
    small = _variant("cartesian", "small", max_moves=3)
    with _client(tmp_path, [small, demo_printer("cartesian")], default="small") as c:
        four = _line_job() | {"moves": [{"type": "line", "to": [float(i + 1), 0.0, 0.0]} for i in range(4)]}
        r = c.post("/jobs", json=four)
        assert r.status_code == 422 and r.json()["detail"].startswith("moves") and "3" in r.json()["detail"]
        r = c.post("/jobs", json=four | {"printer": "small"})
        assert r.status_code == 422 and "3" in r.json()["detail"]
        assert c.post("/jobs", json=four | {"printer": "cartesian"}).status_code == 201
        assert c.post("/jobs", json=_line_job()).json()["state"] == JobState.PENDING.value


def test_a_dry_run_that_stops_at_a_position_limit_is_refused_or_queued_with_a_warning(tmp_path):
    # Printers that let such paths through the door's position-limit rule, to reach the dry run.
    lenient = _variant("two-link", "lenient", position_limits="run")
    strict = _variant("two-link", "strict", refuse_position_stops=True, position_limits="run")
    with _client(tmp_path, [lenient, strict], default="lenient") as c:
        report = c.post("/jobs", params={"validate": "true"}, json=ARC_PAST_J1).json()
        assert report["completed"] is False and report["stop_reason"] == "position limit j1"
        r = c.post("/jobs", json=ARC_PAST_J1 | {"printer": "strict"})
        assert r.status_code == 422 and "position limit j1" in r.json()["detail"]
        assert r.json()["report"]["stop_reason"] == "position limit j1"
        assert c.get("/jobs").json() == []
        job = _with_report(c, c.post("/jobs", json=ARC_PAST_J1).json()["id"])
        assert job["state"] == "pending" and job["state_reason"].startswith("warning")
        assert "position limit j1" in job["state_reason"] and job["report"]["completed"] is False
        assert [h["kind"] for h in c.get(f"/jobs/{job['id']}/history").json()] == ["state", "dry-run"]


def test_a_dead_dry_run_helper_is_reported_and_not_restarted_per_job(tmp_path):
    from printserver.dry_runs import DryRuns
    from printserver.spooler import Spooler

    sp = Spooler([demo_printer("cartesian")], Store(tmp_path / "spool.db"))
    # A respawn interval no loaded host outlasts: the helper's first dry run may take seconds.
    sp._dry_runs = DryRuns(sp._dry_run_done, respawn_t=600.0)
    first = sp.submit(json.dumps(_line_job("first")))
    deadline = time.monotonic() + 30.0
    while sp.get_job(first.id).report is None:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    helper = sp._dry_runs._helper
    helper._proc.kill()
    helper._proc.join(5.0)
    later = [sp.submit(json.dumps(_line_job(f"j{i}"))) for i in range(3)]
    assert sp._dry_runs._helper is helper  # no new helper within the respawn interval
    for job in later:
        job = sp.get_job(job.id)
        assert job.report is None and "helper process" in job.state_reason
    sp.stop()


def test_the_dry_run_helper_runs_the_plan_file_it_is_handed_and_plans_a_document_sent_alone(tmp_path):
    """The door's plan file is run as it is and removed once its dry run is done; a file made for
    another configuration of the printer is no plan: the document is planned again."""
    import queue

    from printserver.drivers.registry import make_driver
    from printserver.dry_runs import DryRuns
    from printserver.jobdoc import parse_job
    from printserver.motion.feed_plan import plan_job
    from printserver.worker import plans

    cfg = demo_printer("cartesian")
    assert cfg.limiter.enabled
    text = json.dumps(_line_job())
    # A plan made without the limiter: a helper that planned the document again would turn it on.
    plan = plan_job(cfg, parse_job(text), make_driver(cfg), limiter=False)
    planned, other = tmp_path / "planned.plan", tmp_path / "other.plan"
    plans.write_plan(planned, plan)
    slower = cfg.model_copy(update={"cartesian": cfg.cartesian.model_copy(update={"feed_max": 100.0})})
    plans.write_plan(other, plan_job(slower, parse_job(text), make_driver(slower), limiter=False))
    done: queue.SimpleQueue = queue.SimpleQueue()
    runs = DryRuns(lambda key, report, error: done.put((key, report, error)))
    try:
        runs.submit("planned", cfg, text, str(planned))
        runs.submit("other", cfg, text, str(other))
        runs.submit("alone", cfg, text)
        got = {key: (report, error) for key, report, error in (done.get(timeout=120) for _ in range(3))}
    finally:
        runs.close()
    assert all(error is None for _, error in got.values()), got
    assert got["planned"][0]["limiter"]["enabled"] is False
    assert got["other"][0]["limiter"]["enabled"] is True
    assert got["alone"][0]["limiter"]["enabled"] is True
    assert all(report["completed"] for report, _ in got.values())
    assert not planned.exists() and not other.exists()


def test_a_dry_run_that_ends_after_the_run_leaves_the_runs_report(tmp_path):
    """A job stopped early (an e-stop) has its run's report before its dry run may be done: the
    dry run's prediction, when it comes, does not replace what happened."""
    from printserver.spooler import Spooler

    sp = Spooler([demo_printer("cartesian")], Store(tmp_path / "spool.db"))
    job = sp.submit(json.dumps(_line_job("estopped")))
    ran = {"completed": False, "stop_reason": "emergency stop", "duration_s": 0.2}
    sp.store.update_job(job.id, at=time.time(), report=ran)
    sp._dry_run_done(job.id, {"completed": True, "stop_reason": None, "duration_s": 1.0}, None)
    assert sp.get_job(job.id).report == ran
    sp.stop()
