"""The operator's side (issue 13), on a real server on 127.0.0.1 with real workers: the safe
defaults at the door, program stops, validation as a resource, G-code uploads."""

from __future__ import annotations

import json
import time
from importlib import resources

import httpx
import pytest

from printserver.config import PrinterConfig, parse_printer

from live import LiveServer, line_job, wait_for

ENDED = {"completed", "canceled", "aborted"}


def variant(demo: str, name: str, **spool) -> PrinterConfig:
    """A demo printer under another name, with its own [spool] section."""
    text = resources.files("printserver").joinpath("demo_printers", f"{demo}.toml").read_text()
    text = text.replace(f'name = "{demo}"', f'name = "{name}"')
    text += "\n[spool]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in spool.items())
    return parse_printer(text, source=name)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    printers = (
        "cartesian",
        variant("cartesian", "holding", position_limits="hold"),
        variant("cartesian", "running", position_limits="run"),
    )
    with LiveServer(tmp_path_factory.mktemp("operator"), printers) as s:
        yield s


@pytest.fixture()
def client(server):
    # The door plans a 9000 mm path: seconds on a loaded two-core host while the workers start.
    with httpx.Client(base_url=server.url, timeout=120.0) as c:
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
    low = line_job("low") | {
        "moves": [{"type": "line", "to": [10.0, 0.0, 0.0]}, {"type": "line", "to": [10.0, 0.0, -200.0]}]
    }
    r = client.post("/jobs", json=low)
    assert r.status_code == 422 and r.json()["detail"].startswith(
        "moves[1]: joint z reaches -200.000 mm, below its lower limit -150 mm"
    ), r.text


def test_hold_queues_such_a_job_held_with_the_reason_and_run_runs_it_to_the_limit_stop(client):
    held = client.post("/jobs", json=FAR | {"printer": "holding"})
    assert held.status_code == 201, held.text
    job = held.json()
    assert job["state"] == "held"
    assert job["state_reason"].startswith("held: moves[0]: joint x reaches 9000.000 mm, above its upper limit 500")
    client.post(f"/jobs/{job['id']}/cancel").raise_for_status()

    _limit_stop(client)


def _limit_stop(client):
    """The far line on the printer that runs it: it stops at x's limit; then it is canceled and
    the printer resumed."""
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
    doc = line_job("stops", length_d=30.0) | {
        "moves": [
            {"type": "line", "to": [30.0, 0.0, 0.0]},
            {"type": "pause", "message": "turn the part over"},
            {"type": "line", "to": [0.0, 0.0, 0.0]},
        ]
    }
    job = client.post("/jobs", json=doc).json()
    paused = wait_for(lambda: (j := _job(client, job["id"]))["state"] == "stopped" and j, 60.0, "the program stop")
    assert paused["state_reason"] == "paused: turn the part over; resume it to go on"
    assert 0.45 <= paused["progress"] <= 0.55  # at the end of the first of two equal lines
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
    out = subprocess.run(
        ["curl", "-sS", "--fail-with-body", "-F", f"file=@{part}", "-F", "printer=cartesian", f"{server.url}/gcode"],
        capture_output=True,
        text=True,
        timeout=60,
    )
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
    run = subprocess.run(
        [sys.executable, "-m", "printserver.cli", "simulate", str(part), "--printer", "cartesian", "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout.splitlines()[-1])
    # The pause is not waited for; the arc and lines are all there (10 + 10 + quarter circle + 20).
    assert report["completed"] is True
    assert report["distance_mm"] == pytest.approx(10 + 10 + 0.5 * 3.14159265 * 10 + 20, rel=1e-3)
    no_printer = subprocess.run(
        [sys.executable, "-m", "printserver.cli", "simulate", str(part)], capture_output=True, text=True, timeout=300
    )
    assert no_printer.returncode == 2 and "give --printer" in no_printer.stderr


# --- validation as a resource --------------------------------------------------------------------


def long_job(name: str, legs: int = 10) -> dict:
    """Back and forth along x at 20 mm/s: 20 s of motion per leg."""
    return {
        "name": name,
        "printer": "cartesian",
        "feed": 20.0,
        "moves": [{"type": "line", "to": [400.0 if i % 2 == 0 else 0.0, 0.0, 0.0]} for i in range(legs)],
    }


def test_a_validation_reports_progress_over_http_and_the_websocket_then_its_report(server, client):
    import threading

    from websockets.sync.client import connect

    frames: list[dict] = []
    with connect(f"{server.ws_url}?printer=cartesian") as ws:
        assert json.loads(ws.recv())["type"] == "snapshot"

        def read() -> None:
            while not frames or frames[-1]["state"] in ("queued", "running"):
                f = json.loads(ws.recv(timeout=120))
                if f["type"] == "validation" and f["validation"]["name"] == "long":
                    frames.append(f["validation"])

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        r = client.post("/validations", json=long_job("long", legs=2))
        assert r.status_code == 202, r.text
        v = r.json()
        assert r.headers["location"] == f"/validations/{v['id']}" and v["state"] in ("queued", "running")
        seen = [v]
        while seen[-1]["state"] in ("queued", "running"):
            time.sleep(0.2)
            seen.append(client.get(f"/validations/{v['id']}").json())
        reader.join(30)
    final = seen[-1]
    assert final["state"] == "done" and final["progress"] == 1.0 and final["report"]["completed"] is True
    assert final["report"]["duration_s"] > 40.0 and final["ended_at"] is not None
    assert any(0.0 < s["progress"] < 1.0 for s in seen), [s["progress"] for s in seen]
    progress = [f["progress"] for f in frames]
    assert any(0.0 < p < 1.0 for p in progress) and progress == sorted(progress) and frames[-1] == final
    assert all(j["name"] != "long" for j in client.get("/jobs").json())  # nothing was queued


def test_a_validation_nobody_asks_about_is_stopped_and_delete_stops_one(server, client):
    validations = server.app.state.spooler.validations
    idle, validations.idle_t = validations.idle_t, 1.0
    try:
        v = client.post("/validations", json=long_job("forgotten", legs=40)).json()
        ended = wait_for(lambda: (x := validations._entries[v["id"]].resource).state.ended and x, 60.0, "abandon")
        assert ended.state.value == "abandoned" and "nobody asked about it for 1 s" in ended.detail
        assert ended.progress < 1.0 and ended.report is None
    finally:
        validations.idle_t = idle
    v = client.post("/validations", json=long_job("dropped", legs=40)).json()
    gone = client.delete(f"/validations/{v['id']}").json()
    assert gone["state"] == "canceled" and gone["detail"] == "canceled by the client"
    assert client.get(f"/validations/{v['id']}").json()["state"] == "canceled"
    assert client.get("/validations/0123abcd").status_code == 404
    # The next validation runs at once: the stopped dry runs did not run on in the helper.
    quick = client.post("/validations", json=line_job("quick")).json()
    assert wait_for(lambda: client.get(f"/validations/{quick['id']}").json()["state"] == "done", 30.0, "quick")


# --- printctl and curl -----------------------------------------------------------------------------


def printctl(server, *argv: str, cwd=None):
    import subprocess
    import sys

    return subprocess.run(
        [sys.executable, "-m", "clients.printctl", *argv],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
        env={**__import__("os").environ, "PRINTSERVER_URL": server.url},
    )


def test_printctl_validate_exits_as_simulate_with_a_bar(server, tmp_path):
    good, far, stops = tmp_path / "good.json", tmp_path / "far.json", tmp_path / "stops.json"
    good.write_text(json.dumps(long_job("good", legs=1)))
    far.write_text(json.dumps(FAR))
    stops.write_text(json.dumps(FAR | {"printer": "running"}))
    ok = printctl(server, "validate", str(good))
    assert ok.returncode == 0, ok.stderr
    assert "good.json: completes" in ok.stdout and "[########################] 100.0 %  done" in ok.stderr
    refused = printctl(server, "validate", str(far))
    assert refused.returncode == 2 and "joint x reaches 9000.000 mm" in refused.stderr, refused.stderr
    stopped = printctl(server, "--json", "validate", str(stops))
    assert stopped.returncode == 3, stopped.stderr
    assert json.loads(stopped.stdout.splitlines()[-1])["stop_reason"] == "position limit x"


def test_printctl_history_queue_and_common_options_anywhere(server, client, tmp_path):
    part = tmp_path / "part.ngc"
    part.write_text("G21 G90\nG1 X5 F600\nG1 X0\nM2\n")
    conv = printctl(
        server, "--server", server.url, "gcode", str(part), "-o", str(tmp_path / "part.json"), "--printer", "cartesian"
    )
    assert conv.returncode == 0, conv.stderr
    assert json.loads((tmp_path / "part.json").read_text())["printer"] == "cartesian"
    client.post("/printers/holding/pause").raise_for_status()
    try:
        first = client.post("/jobs", json=line_job("first") | {"printer": "holding", "priority": 10}).json()
        second = client.post("/jobs", json=line_job("second") | {"printer": "holding", "priority": 90}).json()
        q = printctl(server, "queue", "holding", "--server", server.url)
        assert q.returncode == 0, q.stderr
        lines = q.stdout.splitlines()
        assert lines[0] == "holding: 2 pending:"
        assert f"job {second['id']} 'second' priority 90" in lines[1] and f"job {first['id']} 'first'" in lines[2]
        everyone = json.loads(printctl(server, "queue", "--json").stdout)
        assert [j["id"] for j in everyone["holding"]] == [second["id"], first["id"]] and everyone["cartesian"] == []
        client.post(f"/jobs/{first['id']}/cancel").raise_for_status()
    finally:
        client.post(f"/jobs/{second['id']}/cancel")
        client.post("/printers/holding/resume").raise_for_status()
    h = printctl(server, "history", "--printer", "holding")
    assert h.returncode == 0 and h.stdout.splitlines()[0].split()[:3] == ["ID", "OUTCOME", "DURATION"]
    assert any(line.split()[0] == str(first["id"]) and line.split()[1] == "canceled" for line in h.stdout.splitlines())
    one = printctl(server, "history", str(first["id"]), "--json")
    states = [e["state"] for e in json.loads(one.stdout) if e["state"]]
    assert states == ["pending", "canceled"], one.stdout


def test_a_put_without_json_content_type_is_told_so(server):
    import subprocess

    out = subprocess.run(
        ["curl", "-sS", "-X", "PUT", f"{server.url}/printers/cartesian/override", "-d", '{"feed": 0.5}'],
        capture_output=True,
        text=True,
        timeout=60,
    )
    body = json.loads(out.stdout)
    assert body["where"] == "body" and "Content-Type: application/json" in body["detail"]
    assert "application/x-www-form-urlencoded" in body["detail"]


# --- the server's log ------------------------------------------------------------------------------


def test_the_log_has_one_json_line_per_job_state_change_and_per_fault(server, client):
    _limit_stop(client)  # a fault of its own: the tests of this module may run on other workers
    doc = line_job("logged") | {
        "moves": [{"type": "line", "to": [10.0, 0.0, 0.0]}, {"type": "pause"}, {"type": "line", "to": [0.0, 0.0, 0.0]}]
    }
    job = client.post("/jobs", json=doc).json()
    wait_for(lambda: _job(client, job["id"])["state"] == "stopped", 60.0, "the program stop")
    client.post(f"/jobs/{job['id']}/resume").raise_for_status()
    wait_for(lambda: _job(client, job["id"])["state"] == "completed", 60.0, "the job's end")
    r = client.get("/log")
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/x-ndjson")
    lines = [json.loads(x) for x in r.text.splitlines()]
    mine = [x for x in lines if x["event"] == "job" and x["job"] == job["id"]]
    assert [(x["trigger"], x["state"]) for x in mine] == [
        ("submitted", "pending"),
        ("start", "processing"),
        ("paused", "stopped"),
        ("resumed", "processing"),
        ("completed", "completed"),
    ]
    assert mine[2]["reason"] == "paused: program stop (moves[1]); resume it to go on"
    assert all(x["at"].endswith("Z") and x["printer"] == "cartesian" and x["name"] == "logged" for x in mine)
    # The limit stop of the `running` printer's job: its fault line too.
    assert any(x["event"] == "position-limit" and x["printer"] == "running" for x in lines), lines[-20:]
