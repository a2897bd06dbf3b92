"""Issue 14, item 2: every job the door takes costs bounded work, and a retry makes no duplicate.

A real uvicorn server on 127.0.0.1 (tests/live.py) without workers: accepted jobs wait in the
queue, which is all these checks need. Each bound answers 422 naming the field, never 500 and never
a 201 for work that would not end (`feed: 1e-320` once got 201 and a dry run that ran forever);
a check that still runs too long is cut at the door's time limit with 503; a submission retried
with its Idempotency-Key (or the document's `key`) returns the job stored the first time.
"""

from __future__ import annotations

import json
import time
from importlib import resources

import httpx
import pytest

from printserver.api import Settings, create_app
from printserver.config import demo_printer, parse_printer

from live import LiveServer, free_port, line_job, long_check_job, wait_for


def short_printer():
    """The cartesian demo printer accepting at most 10 s of motion per job."""
    text = resources.files("printserver").joinpath("demo_printers", "cartesian.toml").read_text()
    text = text.replace('name = "cartesian"', 'name = "short"') + "\n[spool]\nmax_motion_t = 10.0\n"
    return parse_printer(text, source="short")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("bounds"), ("cartesian", short_printer()), workers=False) as s:
        yield s


def arc(turns) -> dict:
    return {
        "name": "coil",
        "printer": "cartesian",
        "feed": 100.0,
        "moves": [
            {"type": "line", "to": [10.0, 0.0, 0.0]},
            {"type": "arc", "to": [10.0, 0.0, 0.0], "center": [0.0, 0.0, 0.0], "turns": turns},
        ],
    }


@pytest.mark.parametrize(
    "doc,where,words",
    [
        (line_job("far") | {"moves": [{"type": "line", "to": [1e308, 0.0, 0.0]}]}, "moves[0].to[0]", "1000000"),
        (line_job("far") | {"moves": [{"type": "line", "to": [0.0, -2e6, 0.0]}]}, "moves[0].to[1]", "-1000000"),
        (arc(10**12), "moves[1].turns", "100"),
        (arc(101), "moves[1].turns", "100"),
        (line_job("crawl", feed=1e-320), "feed", "0.001"),
        (
            line_job("crawl") | {"moves": [{"type": "line", "to": [5.0, 0.0, 0.0], "feed": 1e-6}]},
            "moves[0].feed",
            "0.001",
        ),
        (line_job("offside") | {"start": {"joints": [9999.0, 0.0, 0.0]}}, "start.joints", "outside its limits"),
        (line_job("nul\u0000name"), "name", "control characters"),
        (line_job("escape\u001b[2Jname"), "name", "control characters"),
        (line_job("long", 200.0, 10.0) | {"printer": "short"}, "moves", "max_motion_t"),
        (
            {"name": "wait", "printer": "short", "feed": 10.0, "moves": [{"type": "dwell", "seconds": 11.0}]},
            "moves",
            "max_motion_t",
        ),
    ],
)
@pytest.mark.parametrize("validate", [False, True])
def test_unbounded_work_is_refused_at_once_with_the_field_named(c, doc, where, words, validate):
    t0 = time.monotonic()
    r = c.post("/jobs", params={"validate": validate}, json=doc)
    assert r.status_code == 422, r.text
    assert r.json()["where"] == where and words in r.json()["detail"], r.json()
    # Refused from the document alone: no planning, let alone a dry run, was started.
    assert time.monotonic() - t0 < 20.0
    assert not [j for j in c.get("/jobs").json() if j["name"] == doc["name"]]


def test_a_job_within_the_bounds_is_still_taken(c):
    assert c.post("/jobs", json=arc(3)).status_code == 201
    assert c.post("/jobs", json=line_job("slow", 4.0, 1.0) | {"printer": "short"}).status_code == 201


def test_a_retried_submission_returns_the_same_job(c):
    doc = line_job("retried")
    first = c.post("/jobs", json=doc, headers={"Idempotency-Key": "cam-42"})
    again = c.post("/jobs", json=doc, headers={"Idempotency-Key": "cam-42"})
    assert (first.status_code, again.status_code) == (201, 200)
    assert again.json()["id"] == first.json()["id"]
    assert again.headers["location"] == f"/jobs/{first.json()['id']}"
    other = c.post("/jobs", json=line_job("retried", 5.0), headers={"Idempotency-Key": "cam-42"})
    assert other.status_code == 409 and other.json()["job"] == first.json()["id"], other.text
    keyed = line_job("keyed") | {"key": "cam-43"}
    a, b = c.post("/jobs", json=keyed), c.post("/jobs", json=keyed)
    assert (a.status_code, b.status_code) == (201, 200) and a.json()["id"] == b.json()["id"]
    both = c.post("/jobs", json=keyed, headers={"Idempotency-Key": "cam-44"})
    assert both.status_code == 422 and both.json()["where"] == "key", both.text
    bad = c.post("/jobs", json=doc, headers={"Idempotency-Key": "a\tb"})
    assert bad.status_code == 422, bad.text
    names = [j["name"] for j in c.get("/jobs").json()]
    assert names.count("retried") == 1 and names.count("keyed") == 1


def test_the_key_survives_a_restart(tmp_path):
    doc = line_job("durable")
    with LiveServer(tmp_path, ("cartesian",), workers=False) as s:
        first = httpx.post(f"{s.url}/jobs", json=doc, headers={"Idempotency-Key": "k1"}, timeout=60.0)
    with LiveServer(tmp_path, ("cartesian",), workers=False) as s:
        again = httpx.post(f"{s.url}/jobs", json=doc, headers={"Idempotency-Key": "k1"}, timeout=60.0)
    assert (first.status_code, again.status_code) == (201, 200)
    assert first.json()["id"] == again.json()["id"]


def test_a_check_that_runs_too_long_is_cut_at_the_door_limit(tmp_path):
    import threading

    import uvicorn

    # A printer whose checks may take 1 s, and a job whose planning takes far longer: many short
    # lines on a loaded machine. The answer comes at the limit, and the door serves the next job.
    app = create_app(
        Settings(printers=[demo_printer("cartesian")], data_dir=tmp_path, start_workers=False, door_timeout_t=1.0)
    )
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{port}"
        wait_for(lambda: _up(url), 20.0, "the server")
        body = json.dumps(long_check_job())
        t0 = time.monotonic()
        r = httpx.post(
            f"{url}/jobs",
            content=body,
            headers={"Content-Type": "application/json"},
            timeout=60.0,
        )
        took_t = time.monotonic() - t0
        assert r.status_code == 503 and "limit of 1 s" in r.json()["detail"], r.text
        assert r.headers["retry-after"]
        assert took_t < 20.0, took_t
        # The helper that was cut is replaced: a small job goes through once it is up.
        wait_for(
            lambda: httpx.post(f"{url}/jobs", json=line_job("small"), timeout=60.0).status_code == 201,
            60.0,
            "a replacement helper",
        )
    finally:
        server.should_exit = True
        thread.join(15)


def _up(url: str) -> bool:
    try:
        return httpx.get(f"{url}/printers", timeout=5.0).status_code == 200
    except httpx.TransportError:
        return False
