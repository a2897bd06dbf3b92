"""The operator's side (issue 13), on a real server on 127.0.0.1 with real workers: the safe
defaults at the door, program stops, validation as a resource, G-code uploads."""

from __future__ import annotations

import json
from importlib import resources

import httpx
import pytest

from live import LiveServer, line_job, wait_for
from printserver.config import PrinterConfig, parse_printer

ENDED = {"completed", "canceled", "aborted"}


def variant(demo: str, name: str, **spool) -> PrinterConfig:
    """A demo printer under another name, with its own [spool] section."""
    text = resources.files("printserver").joinpath("demo_printers", f"{demo}.toml").read_text()
    text = text.replace(f'name = "{demo}"', f'name = "{name}"')
    text += "\n[spool]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in spool.items())
    return parse_printer(text, source=name)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    printers = ("cartesian", variant("cartesian", "holding", position_limits="hold"),
                variant("cartesian", "running", position_limits="run"))
    with LiveServer(tmp_path_factory.mktemp("operator"), printers) as s:
        yield s


@pytest.fixture()
def client(server):
    with httpx.Client(base_url=server.url, timeout=30.0) as c:
        yield c


def _job(c: httpx.Client, job_id: int) -> dict:
    return c.get(f"/jobs/{job_id}").json()


# --- position limits at the door ---------------------------------------------------------------

FAR = line_job("far", length_d=9000.0)


def test_a_path_past_a_position_limit_is_refused_by_default_naming_move_joint_value_and_limit(client):
    r = client.post("/jobs", json=FAR)
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["detail"].startswith("moves[0]: joint x reaches 9000.000 mm, above its upper limit 500 mm")
    assert 'position_limits = "refuse"' in body["detail"]
    assert body["where"] == "moves[0]"
    assert body["limit"] == {"where": "moves[0]", "joint": "x", "value": 9000.0, "limit": 500.0, "side": "upper"}
    assert all(j["name"] != "far" for j in client.get("/jobs").json())
    # Below the lower limit, in a later move.
    low = line_job("low") | {"moves": [{"type": "line", "to": [10.0, 0.0, 0.0]},
                                       {"type": "line", "to": [10.0, 0.0, -200.0]}]}
    r = client.post("/jobs", json=low)
    assert r.status_code == 422 and r.json()["detail"].startswith(
        "moves[1]: joint z reaches -200.000 mm, below its lower limit -150 mm"), r.text


def test_hold_queues_such_a_job_held_with_the_reason_and_run_runs_it_to_the_limit_stop(client):
    held = client.post("/jobs", json=FAR | {"printer": "holding"})
    assert held.status_code == 201, held.text
    job = held.json()
    assert job["state"] == "held"
    assert job["state_reason"].startswith("held: moves[0]: joint x reaches 9000.000 mm, above its upper limit 500")
    client.post(f"/jobs/{job['id']}/cancel").raise_for_status()

    ran = client.post("/jobs", json=FAR | {"printer": "running"})
    assert ran.status_code == 201, ran.text
    job = wait_for(lambda: (j := _job(client, ran.json()["id"]))["state"] == "stopped" and j, 60.0, "the limit stop")
    assert job["state_reason"] == "position limit x"
    client.post(f"/jobs/{job['id']}/cancel").raise_for_status()
    client.post("/printers/running/resume").raise_for_status()


# --- a job without a printer ---------------------------------------------------------------------

def test_a_job_without_printer_is_refused_on_several_printers_and_goes_to_the_one_printer(client, tmp_path):
    bare = {k: v for k, v in line_job("bare").items() if k != "printer"}
    r = client.post("/jobs", json=bare)
    assert r.status_code == 422 and r.json()["where"] == "printer", r.text
    assert "names no printer" in r.json()["detail"] and "cartesian, holding, running" in r.json()["detail"]
    assert client.post("/jobs", params={"printer": "cartesian"}, json=bare | {"name": "named"}).status_code == 201
    with LiveServer(tmp_path, ("two-link",), workers=False) as one, httpx.Client(base_url=one.url) as c:
        two_link = bare | {"moves": [{"type": "line", "to": [400.0, 100.0, 0.0]}]}
        r = c.post("/jobs", json=two_link)
        assert r.status_code == 201 and r.json()["printer"] == "two-link", r.text


# --- program stops -------------------------------------------------------------------------------

def test_a_pause_move_stops_the_job_there_with_its_message_and_resume_goes_on(client):
    doc = line_job("stops", length_d=30.0) | {"moves": [
        {"type": "line", "to": [30.0, 0.0, 0.0]}, {"type": "pause", "message": "turn the part over"},
        {"type": "line", "to": [0.0, 0.0, 0.0]}]}
    job = client.post("/jobs", json=doc).json()
    paused = wait_for(lambda: (j := _job(client, job["id"]))["state"] == "stopped" and j, 60.0, "the program stop")
    assert paused["state_reason"] == "paused: turn the part over; resume it to go on"
    assert 0.45 <= paused["progress"] <= 0.55       # at the end of the first of two equal lines
    position = client.get("/printers/cartesian").json()["position"]
    assert position[0] == pytest.approx(30.0, abs=1e-3)
    client.post(f"/jobs/{job['id']}/resume").raise_for_status()
    done = wait_for(lambda: (j := _job(client, job["id"]))["state"] in ENDED and j, 60.0, "the job's end")
    assert done["state"] == "completed", done


# --- G-code wherever a job goes ------------------------------------------------------------------

PROGRAM = "G21 G90 G17\nG1 X10 F3000\nG1 Y10 M0 (look)\nG2 X20 Y0 I0 J-10\nG1 X0\nM2\n"


def test_post_gcode_takes_a_multipart_upload_from_curl(server, tmp_path):
    import subprocess

    part = tmp_path / "bracket.ngc"
    part.write_text(PROGRAM)
    out = subprocess.run(["curl", "-sS", "--fail-with-body", "-F", f"file=@{part}", "-F", "printer=cartesian",
                          f"{server.url}/gcode"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    job = json.loads(out.stdout)["job"]
    assert job["name"] == "bracket" and job["printer"] == "cartesian"
    assert [m["type"] for m in job["moves"]] == ["line", "line", "pause", "arc", "line"]
    assert job["moves"][2]["message"] == "M0 program stop (line 3): look"
    bad = httpx.post(f"{server.url}/gcode", files={"program": ("x.ngc", b"G1 X1")}, data={"printer": "cartesian"})
    assert bad.status_code == 422 and bad.json()["where"] == "file"


def test_printserver_simulate_converts_a_gcode_file(tmp_path):
    import subprocess
    import sys

    part = tmp_path / "bracket.ngc"
    part.write_text(PROGRAM)
    run = subprocess.run([sys.executable, "-m", "printserver.cli", "simulate", str(part), "--printer", "cartesian",
                          "--json"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout.splitlines()[-1])
    # The pause is not waited for; the arc and lines are all there (10 + 10 + quarter circle + 20).
    assert report["completed"] is True
    assert report["distance_mm"] == pytest.approx(10 + 10 + 0.5 * 3.14159265 * 10 + 20, rel=1e-3)
    no_printer = subprocess.run([sys.executable, "-m", "printserver.cli", "simulate", str(part)],
                                capture_output=True, text=True, timeout=300)
    assert no_printer.returncode == 2 and "give --printer" in no_printer.stderr
