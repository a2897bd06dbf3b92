"""The monitor's HTTP routes on the real app (no workers: jobs stay queued): the page and its
static files, a job's path preview, G-code conversion and their refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from printserver.api import Settings, create_app
from printserver.config import GcodeConfig, demo_printer, demo_printers
from printserver.jobdoc import parse_job


@pytest.fixture
def client(tmp_path: Path):
    with TestClient(
        create_app(Settings(printers=demo_printers(), data_dir=tmp_path, start_workers=False)),
        base_url="http://127.0.0.1",
    ) as c:
        yield c


def test_the_page_and_its_files_are_served_and_nothing_else(client):
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    for ref in (
        "/monitor/app.js",
        "/monitor/app.css",
        "/monitor/vendor/uPlot.iife.min.js",
        "/monitor/vendor/uPlot.min.css",
    ):
        assert ref in page.text
        r = client.get(ref)
        assert r.status_code == 200 and r.content, ref
    assert client.get("/monitor/app.js").headers["content-type"].startswith("text/javascript")
    for bad in (
        "/monitor/nothing.js",
        "/monitor/../../printserver/spooler.py",
        "/monitor/%2e%2e/__init__.py",
        "/monitor/vendor/LICENSE",
        "/monitor/vendor",
    ):
        r = client.get(bad)
        assert r.status_code == 404, bad
        assert r.json()["detail"]


def test_the_path_preview_follows_the_job_from_its_start(client):
    doc = {
        "name": "arm",
        "printer": "two-link",
        "feed": 200.0,
        "start": {"joints": [0.0, 90.0]},
        "moves": [
            {"type": "line", "to": [400.0, 100.0, 0.0]},
            {"type": "arc", "to": [400.0, 100.0, 0.0], "center": [350.0, 100.0, 0.0], "normal": [0, 0, 1], "turns": 1},
        ],
    }
    job = client.post("/jobs", json=doc)
    assert job.status_code == 201, job.text
    path = client.get(f"/jobs/{job.json()['id']}/path", params={"points": 300}).json()
    pts, s = np.array(path["points"]), np.array(path["s"])
    assert path["printer"] == "two-link" and len(pts) == len(s) <= 300
    # Joints (0, 90) of 300 mm links put the tool at (300, 300): the approach line starts there.
    assert pts[0] == pytest.approx([300.0, 300.0, 0.0], abs=1e-3)
    assert pts[-1] == pytest.approx([400.0, 100.0, 0.0], abs=1e-3)
    assert s[0] == 0.0 and np.all(np.diff(s) > 0) and s[-1] == pytest.approx(path["length_d"])
    approach = np.hypot(100.0, 200.0)
    assert path["length_d"] == pytest.approx(approach + 2 * np.pi * 50.0, rel=1e-4)
    on_circle = pts[s > approach + 1.0]
    assert np.hypot(on_circle[:, 0] - 350.0, on_circle[:, 1] - 100.0) == pytest.approx(50.0, abs=1e-3)


def test_path_preview_refusals(client):
    assert client.get("/jobs/99/path").status_code == 404
    job = client.post(
        "/jobs",
        json={"name": "x", "printer": "cartesian", "feed": 50.0, "moves": [{"type": "line", "to": [10.0, 0.0, 0.0]}]},
    ).json()
    for points in (1, 0, 10**6):
        r = client.get(f"/jobs/{job['id']}/path", params={"points": points})
        assert r.status_code == 422 and "points" in r.json()["detail"]


def test_gcode_is_converted_for_the_printer_and_nothing_is_queued(client, test_data):
    text = (test_data / "gcode" / "51MeanderAve.ngc").read_text()
    r = client.post("/gcode", params={"printer": "cartesian", "name": "meander"}, content=text)
    assert r.status_code == 200, r.text
    out = r.json()
    job = out["job"]
    assert job["name"] == "meander" and job["printer"] == "cartesian" and len(job["moves"]) > 100
    assert job["feed"] <= 500.0  # the cartesian printer's feed_max
    assert all(d["severity"] in ("info", "warning", "error") and d["line"] >= 1 for d in out["diagnostics"])
    assert client.get("/jobs").json() == []
    # The document is one the server accepts (test_monitor_browser submits this very file).
    assert parse_job(json.dumps(job)).moves[0].type == job["moves"][0]["type"]


def test_gcode_is_converted_at_the_door_with_the_printers_tolerance(tmp_path, test_data):
    """... and its path limits, which blend the rapids' corners where that costs no time."""
    from gcode import convert

    smooth = demo_printer("cartesian").model_copy(update={"gcode": GcodeConfig(tolerance=0.05)})
    text = (test_data / "gcode" / "tort.ngc").read_text()
    app = create_app(Settings(printers=[smooth], data_dir=tmp_path, start_workers=False))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        r = c.post("/gcode", params={"name": "tort"}, content=text)
    assert r.status_code == 200, r.text
    cart = smooth.cartesian
    want = convert(
        text,
        name="tort",
        printer="cartesian",
        feed_max=cart.feed_max,
        tolerance=0.05,
        accel_a=cart.accel,
        jerk_j=cart.jerk,
    )
    assert r.json()["job"] == want.job and want.blended > 0
    assert want.job != convert(text, name="tort", printer="cartesian", feed_max=cart.feed_max).job


def test_gcode_refusals_name_the_line(client):
    r = client.post("/gcode", params={"printer": "cartesian"}, content="G21 G90\nG1 X10 Y10\n")
    assert r.status_code == 422 and r.json()["detail"].startswith("line 2")
    r = client.post("/gcode", content=b"G1 X\xff\n")
    assert r.status_code == 422 and "UTF-8" in r.json()["detail"]
    assert client.post("/gcode", params={"printer": "nowhere"}, content="G0 X1").status_code == 404


def test_the_path_preview_says_which_stretches_are_rapids(client):
    program = "G21 G90 G64 P0.01\nG0 X10 Y0 Z5\nG1 X30 F600\nG1 Y20\nG0 Z20\nG0 X0 Y0\n"
    doc = client.post("/gcode", params={"printer": "cartesian", "name": "rapids"}, content=program).json()["job"]
    job = client.post("/jobs", json=doc).json()
    path = client.get(f"/jobs/{job['id']}/path").json()
    first = np.hypot(10.0, 5.0)  # the first G0, from home at the origin, and half its corner's blend
    back = 15.0 + np.hypot(30.0, 20.0)  # the last two G0, one stretch
    assert len(path["rapids"]) == 2
    assert doc["moves"][1]["type"] == "nurbs" and doc["moves"][1]["feed"] == 500.0  # the blend's rapid half
    # the blend shortens the corner by less than P
    assert path["rapids"][0] == pytest.approx([0.0, first], abs=0.01)
    assert path["rapids"][1] == pytest.approx([path["length_d"] - back, path["length_d"]], abs=1e-3)
    # The G1 moves between them are feed moves, and both ends of every rapid are among the points
    # (their `s` is the chord length scaled to the path's: the G64 blend's curve makes it a hair off).
    assert path["rapids"][1][0] - path["rapids"][0][1] > 20.0
    s = np.array(path["s"])
    for s0, s1 in path["rapids"]:
        assert min(abs(s - s0)) < 0.01 and min(abs(s - s1)) < 0.01


def test_a_job_that_never_ran_has_no_trace(client):
    assert client.get("/jobs/99/trace").status_code == 404
    job = client.post(
        "/jobs",
        json={"name": "x", "printer": "cartesian", "feed": 50.0, "moves": [{"type": "line", "to": [10.0, 0.0, 0.0]}]},
    ).json()
    r = client.get(f"/jobs/{job['id']}/trace")
    assert r.status_code == 404 and "has no trace" in r.json()["detail"] and "pending" in r.json()["detail"]
