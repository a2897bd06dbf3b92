"""The HTTP layer on the real app (no workers: jobs wait in the queue): routes, resources, queue
operations and their 409s, auth, body limits, restart recovery, persistence of printer state.

Jobs are put in the spool the way an earlier run of the server left them (through the Store), so
these tests need no motion pipeline; submission itself is tested in test_spooler_submit.py.
"""

import json
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from printserver.api import Settings, create_app
from printserver.api.auth import Role, TokenError, parse_tokens, tokens_from_env
from printserver.api.serve import bind_host, max_body_from_env
from printserver.config import demo_printers
from printserver.contract import JobState
from printserver.store import Store

JOB_KEYS = {
    "id",
    "name",
    "printer",
    "state",
    "state_reason",
    "priority",
    "progress",
    "submitted_at",
    "started_at",
    "ended_at",
    "report",
}
PRINTER_KEYS = {"name", "driver", "state", "state_reason", "joints", "home", "position", "override"}
OP = {"Authorization": "Bearer op-secret"}
VIEW = {"Authorization": "Bearer view-secret"}


def _store_jobs(data: Path, jobs):
    """Leave jobs in the spool as an earlier run would have: (printer, priority, state) each."""
    s = Store(data / "spool.db")
    ids = [
        s.insert_job(
            name=f"job{i}",
            printer=printer,
            priority=prio,
            state=state,
            state_reason=None,
            document=json.dumps({"name": f"job{i}", "feed": 10.0, "moves": [{"type": "line", "to": [1.0, 0.0, 0.0]}]}),
            report=None,
            at=1000.0 + i,
        ).id
        for i, (printer, prio, state) in enumerate(jobs)
    ]
    s.close()
    return ids


def _client(data: Path, **kw) -> TestClient:
    return TestClient(
        create_app(Settings(printers=demo_printers(), data_dir=data, start_workers=False, **kw)),
        base_url="http://127.0.0.1",
    )


def test_openapi_lists_every_route_of_the_contract(tmp_path):
    with _client(tmp_path) as c:
        assert c.get("/docs").status_code == 200
        paths = c.get("/openapi.json").json()["paths"]
    want = {
        "/jobs": {"get", "post"},
        "/jobs/{job_id}": {"get", "delete"},
        "/printers": {"get"},
        "/printers/{name}": {"get"},
        "/printers/{name}/override": {"put"},
    }
    want |= {f"/jobs/{{job_id}}/{op}": {"post"} for op in ("cancel", "hold", "release", "pause", "resume")}
    want |= {f"/printers/{{name}}/{op}": {"post"} for op in ("pause", "resume", "estop")}
    for path, methods in want.items():
        assert methods <= set(paths[path]), path


def test_openapi_describes_the_websocket_frames_and_messages(tmp_path):
    """The frames and client messages of `WS /ws` are among the schemas, each kind by its model,
    and an example frame checks against the schema OpenAPI gives."""
    import jsonschema

    with _client(tmp_path) as c:
        doc = c.get("/openapi.json").json()
        snapshot = c.get("/printers").json()
    schemas = doc["components"]["schemas"]
    frames = schemas["WsFrame"]["discriminator"]["mapping"]
    assert set(frames) == {"progress", "job", "printer", "event", "snapshot", "validation", "error"}
    assert set(schemas["WsClientMessage"]["discriminator"]["mapping"]) == {"subscribe", "auth"}
    assert "live" in {t["name"] for t in doc["tags"]}
    frame = {
        "type": "snapshot",
        "printers": snapshot,
        "jobs": [],
        "subscription": {"printer": None, "job": None, "rate": None},
    }
    resolver = {"components": doc["components"], **schemas["WsFrame"]}
    jsonschema.validate(frame, resolver)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**frame, "printers": [{"name": "x"}]}, resolver)


def test_printer_resources_and_override_persist_across_restarts(tmp_path):
    with _client(tmp_path) as c:
        printers = c.get("/printers").json()
        assert [p["name"] for p in printers] == ["cartesian", "two-link", "xyzac", "ur5"]
        for p in printers:
            assert set(p) >= PRINTER_KEYS and p["state"] == "idle" and p["override"] == {"operator": 1.0}
        two = c.get("/printers/two-link").json()
        assert two["home"] == [0.0, 90.0]
        assert two["joints"][0] == {
            "name": "j1",
            "lower": -180.0,
            "upper": 90.0,
            "velocity": 229.18,
            "acceleration": 2291.8,
            "unit": "deg",
        }
        assert two["cartesian"] == {"feed_max": 1000.0, "accel": 3000.0, "jerk": 40000.0}
        units = {p["name"]: [j["unit"] for j in p["joints"]] for p in printers}
        assert units == {
            "cartesian": ["mm"] * 3,
            "two-link": ["deg"] * 2,
            "xyzac": ["mm"] * 3 + ["deg"] * 2,
            "ur5": ["deg"] * 6,
        }
        assert c.put("/printers/two-link/override", json={"feed": 0.5}).json()["override"] == {"operator": 0.5}
        for bad in ({"feed": 2.5}, {"feed": -0.1}, {"feed": "fast"}, {}, {"feed": 1, "x": 2}):
            r = c.put("/printers/two-link/override", json=bad)
            assert r.status_code == 422 and isinstance(r.json()["detail"], str), bad
        assert "feed" in c.put("/printers/two-link/override", json={"feed": 9}).json()["detail"]
        r = c.put("/printers/nope/override", json={"feed": 1})
        assert r.status_code == 404 and "nope" in r.json()["detail"]
        assert c.post("/printers/cartesian/pause").json()["state"] == "stopped"
    with _client(tmp_path) as c:
        assert c.get("/printers/two-link").json()["override"] == {"operator": 0.5}
        cart = c.get("/printers/cartesian").json()
        assert cart["state"] == "stopped" and "paused" in cart["state_reason"]
        assert c.post("/printers/cartesian/resume").json()["state"] == "idle"


def test_queue_order_filters_and_job_operations(tmp_path):
    P, H, D = JobState.PENDING, JobState.HELD, JobState.COMPLETED
    ids = _store_jobs(
        tmp_path,
        [
            ("cartesian", 50, P),
            ("cartesian", 90, P),
            ("cartesian", 50, H),
            ("two-link", 10, P),
            ("cartesian", 90, P),
            ("cartesian", 1, D),
        ],
    )
    with _client(tmp_path) as c:
        queue = [j["id"] for j in c.get("/printers/cartesian/queue").json()]
        assert queue == [ids[1], ids[4], ids[0]]
        assert c.get("/printers/cartesian").json()["queued"] == 3
        assert [j["id"] for j in c.get("/jobs").json()] == ids
        assert [j["id"] for j in c.get("/jobs", params={"state": "held"}).json()] == [ids[2]]
        both = c.get("/jobs", params=[("state", "held,completed"), ("printer", "cartesian")]).json()
        assert [j["id"] for j in both] == [ids[2], ids[5]]
        assert [j["id"] for j in c.get("/jobs", params={"printer": "two-link"}).json()] == [ids[3]]
        r = c.get("/jobs", params={"state": "finished"})
        assert r.status_code == 422 and "finished" in r.json()["detail"]
        assert c.get("/jobs", params={"printer": "nope"}).status_code == 404

        job = c.get(f"/jobs/{ids[0]}").json()
        assert set(job) == JOB_KEYS and job["state"] == "pending" and job["submitted_at"].endswith("Z")
        assert c.get(f"/jobs/{ids[0]}/document").json()["name"] == "job0"

        held = c.post(f"/jobs/{ids[0]}/hold").json()
        assert held["state"] == "held"
        r = c.post(f"/jobs/{ids[0]}/hold")
        assert r.status_code == 409 and r.json()["state"] == "held" and "cannot hold" in r.json()["detail"]
        assert [j["id"] for j in c.get("/printers/cartesian/queue").json()] == [ids[1], ids[4]]
        assert c.post(f"/jobs/{ids[0]}/release").json()["state"] == "pending"
        assert c.post(f"/jobs/{ids[0]}/release").status_code == 409
        for op in ("pause", "resume"):
            r = c.post(f"/jobs/{ids[0]}/{op}")
            assert r.status_code == 409 and r.json()["state"] == "pending"

        r = c.delete(f"/jobs/{ids[2]}")
        assert r.status_code == 409 and r.json()["state"] == "held"
        canceled = c.post(f"/jobs/{ids[2]}/cancel").json()
        assert canceled["state"] == "canceled" and canceled["ended_at"] is not None
        r = c.post(f"/jobs/{ids[2]}/cancel")
        assert r.status_code == 409 and r.json()["state"] == "canceled"
        history = c.get(f"/jobs/{ids[2]}/history").json()
        assert [h["state"] for h in history] == ["held", "canceled"]
        assert [h["state"] for h in c.get(f"/jobs/{ids[0]}/history").json()] == ["pending", "held", "pending"]
        assert c.delete(f"/jobs/{ids[2]}").status_code == 204
        assert c.get(f"/jobs/{ids[2]}").status_code == 404
        assert c.post(f"/jobs/{ids[2]}/cancel").status_code == 404
        assert c.delete(f"/jobs/{ids[5]}").status_code == 204
        for bad in ("0", "-3", str(2**63), "x"):
            assert c.get(f"/jobs/{bad}").status_code == 422


def test_restart_after_a_crash_aborts_the_interrupted_job_and_stops_its_printer(tmp_path):
    ids = _store_jobs(tmp_path, [("two-link", 50, JobState.PENDING)] * 3)
    s = Store(tmp_path / "spool.db")
    report = {
        "completed": True,
        "stop_reason": None,
        "duration_s": 1.5,
        "distance_mm": 20.0,
        "violations": {"position": 0, "velocity": 0, "acceleration": 0},
        "joints": [],
        "limiter": {"pulses": 0},
    }
    s.update_job(ids[0], at=2000.0, state=JobState.PROCESSING, started_at=2000.0, report=report)
    s.set_progress(ids[0], 0.37)
    s.close()
    with _client(tmp_path) as c:
        job = c.get(f"/jobs/{ids[0]}").json()
        assert job["state"] == "aborted" and "server stopped" in job["state_reason"]
        assert job["progress"] == 0.37 and job["report"] == report
        printer = c.get("/printers/two-link").json()
        assert printer["state"] == "stopped" and f"job {ids[0]}" in printer["state_reason"]
        assert [j["id"] for j in c.get("/printers/two-link/queue").json()] == ids[1:]
        assert c.get("/printers/cartesian").json()["state"] == "idle"
        assert c.post("/printers/two-link/resume").json()["state"] == "idle"
    with _client(tmp_path) as c:
        assert c.get("/printers/two-link").json()["state"] == "idle"


def test_tokens_guard_every_changing_request_and_reads_stay_open(tmp_path):
    ids = _store_jobs(tmp_path, [("cartesian", 50, JobState.PENDING)])
    tokens = parse_tokens("operator:op-secret,viewer:view-secret")
    with _client(tmp_path, tokens=tokens) as c:
        assert c.get("/jobs").status_code == 200 and c.get("/printers/cartesian").status_code == 200
        paths = c.get("/openapi.json").json()["paths"]
        changing = [(m, p) for p, ops in paths.items() for m in ops if m in ("post", "put", "delete")]
        assert len(changing) == 14
        for method, path in changing:
            url = (
                path.replace("{job_id}", str(ids[0])).replace("{name}", "cartesian").replace("{validation_id}", "abc1")
            )
            for headers, status in (
                ({}, 401),
                ({"Authorization": "Bearer wrong"}, 401),
                ({"Authorization": "Basic b3A6c2VjcmV0"}, 401),
                (VIEW, 403),
            ):
                r = c.request(method.upper(), url, headers=headers, json={"feed": 1.0})
                assert r.status_code == status, (method, path, headers)
                assert r.json()["detail"]
                if status == 401:
                    assert r.headers["www-authenticate"] == "Bearer"
        assert c.post(f"/jobs/{ids[0]}/hold", headers=OP).json()["state"] == "held"
        assert c.put("/printers/cartesian/override", headers=OP, json={"feed": 1.5}).status_code == 200
    with _client(tmp_path) as c:  # no tokens configured: nothing needs one
        assert c.post(f"/jobs/{ids[0]}/release").json()["state"] == "pending"


def test_token_lists_from_the_environment_and_files(tmp_path):
    assert parse_tokens("operator:a, viewer:b,operator:c") == {"a": Role.OPERATOR, "b": Role.VIEWER, "c": Role.OPERATOR}
    assert parse_tokens("operator:with:colon") == {"with:colon": Role.OPERATOR}
    f = tmp_path / "tokens"
    f.write_text("# the shop floor\noperator:one\nviewer:two  # the wall screen\n")
    assert tokens_from_env({"PRINTSERVER_TOKENS_FILE": str(f)}) == {"one": Role.OPERATOR, "two": Role.VIEWER}
    assert tokens_from_env({}) == {}
    for bad, why in (
        ("admin:x", "unknown role"),
        ("operator", "role:secret"),
        ("viewer:", "role:secret"),
        ("operator:x,viewer:x", "two roles"),
    ):
        with pytest.raises(TokenError, match=why):
            parse_tokens(bad)
    with pytest.raises(TokenError, match="cannot read"):
        tokens_from_env({"PRINTSERVER_TOKENS_FILE": str(tmp_path / "missing")})
    with pytest.raises(TokenError, match="not both"):
        tokens_from_env({"PRINTSERVER_TOKENS": "operator:a", "PRINTSERVER_TOKENS_FILE": str(f)})
    assert bind_host(None, {}) == "127.0.0.1"
    assert bind_host("0.0.0.0", {}) == "0.0.0.0"
    assert bind_host(None, {"a": Role.OPERATOR}) == "0.0.0.0"
    assert max_body_from_env({}) == 16 * 1024 * 1024
    assert max_body_from_env({"PRINTSERVER_MAX_BODY_MB": "0.5"}) == 512 * 1024
    for bad in ("0", "-1", "lots", "nan"):
        with pytest.raises(ValueError, match="PRINTSERVER_MAX_BODY_MB"):
            max_body_from_env({"PRINTSERVER_MAX_BODY_MB": bad})


def test_bodies_over_the_limit_are_refused_with_413(tmp_path):
    with _client(tmp_path, max_body_bytes=1000) as c:
        big = json.dumps({"name": "x" * 2000})
        r = c.post("/jobs", content=big, headers={"Content-Type": "application/json"})
        assert r.status_code == 413 and "1000 bytes" in r.json()["detail"]

        def chunks():  # no Content-Length: the limit holds while the body streams in
            for _ in range(20):
                yield b" " * 100

        r = c.post("/jobs", content=chunks(), headers={"Content-Type": "application/json"})
        assert r.status_code == 413
        assert c.put("/printers/cartesian/override", json={"feed": 0.7}).status_code == 200
        assert c.get("/jobs").json() == []


def test_jobs_of_a_printer_no_longer_served_can_still_be_handled(tmp_path):
    ids = _store_jobs(tmp_path, [("retired", 50, JobState.PENDING), ("retired", 50, JobState.HELD)])
    with _client(tmp_path) as c:
        assert [j["printer"] for j in c.get("/jobs").json()] == ["retired", "retired"]
        assert c.post(f"/jobs/{ids[0]}/hold").json()["state"] == "held"
        assert c.post(f"/jobs/{ids[1]}/release").json()["state"] == "pending"
        assert c.post(f"/jobs/{ids[1]}/cancel").json()["state"] == "canceled"
        assert c.get("/printers/retired").status_code == 404
