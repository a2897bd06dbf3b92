"""`printctl` against a real `printserver serve` subprocess: exit statuses 0/1/2/3, the final state
and the live bar of `submit --wait` and `watch`, G-code on the fly, refusals naming file and line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from clients.client import Client, Conflict, JobState, PrinterState
from clients.printctl import main

from live_server import OPERATOR_TOKEN, REPO, LiveServer, free_port

SQUARE = {
    "name": "square",
    "printer": "cartesian",
    "feed": 50.0,
    "moves": [
        {"type": "line", "to": p} for p in ([10.0, 0.0, 0.0], [10.0, 10.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 0.0])
    ],
}
GCODE = """(a 10 mm square and a quarter circle)
G21 G90 G17
G1 X10 F3000
G1 Y10
G2 X20 Y0 I0 J-10
G1 X0
M2
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = LiveServer(tmp_path_factory.mktemp("printctl"))
    yield s
    s.stop()


@pytest.fixture
def ctl(server, capsys, monkeypatch):
    """Run printctl in this process: (exit status, stdout, stderr)."""
    monkeypatch.setenv("PRINTSERVER_URL", server.url)
    monkeypatch.setenv("PRINTSERVER_TOKEN", OPERATOR_TOKEN)

    def run(*argv: str) -> tuple[int, str, str]:
        capsys.readouterr()
        rc = main(list(argv))
        out, err = capsys.readouterr()
        return rc, out, err

    yield run
    with Client(server.url, OPERATOR_TOKEN) as c:
        for j in c.jobs(state=["pending", "held", "processing", "stopped"]):
            try:
                c.cancel(j.id)
            except Conflict:
                pass  # it ended in the meantime
        c.set_override("cartesian", 1.0)


@pytest.fixture
def square(tmp_path) -> Path:
    p = tmp_path / "square.json"
    p.write_text(json.dumps(SQUARE))
    return p


def test_submit_wait_exits_0_with_the_final_state_and_a_progress_bar(ctl, square):
    rc, out, err = ctl("submit", str(square), "--wait")
    assert rc == 0, err
    assert out.strip().splitlines()[-1].endswith(": completed")
    assert "100.0 %" in err and "[########################]" in err and "override 1.00" in err


def test_submit_wait_json_prints_the_job_resource_last(ctl, square):
    rc, out, _ = ctl("--json", "submit", str(square), "--wait")
    job = json.loads(out.strip().splitlines()[-1])
    assert rc == 0 and job["state"] == "completed" and job["progress"] == 1.0 and job["report"]["completed"]


def test_refused_job_exits_2_with_the_servers_reason(ctl, tmp_path):
    bad = tmp_path / "far.json"
    bad.write_text(json.dumps({**SQUARE, "printer": "two-link", "moves": [{"type": "line", "to": [0.0, 9999.0, 0.0]}]}))
    rc, out, err = ctl("submit", str(bad), "--wait")
    assert rc == 2 and out == ""
    assert "refused (422)" in err and "moves[0]" in err and "Traceback" not in err


def test_bad_json_file_exits_2_naming_the_file_and_the_line(ctl, tmp_path):
    bad = tmp_path / "broken.json"
    bad.write_text('{"name": "x",\n  "moves": [1,,]}\n')
    rc, _, err = ctl("submit", str(bad))
    assert rc == 2 and f"{bad}: line 2, column" in err
    rc, _, err = ctl("submit", str(tmp_path / "missing.json"))
    assert rc == 2 and "missing.json: cannot read" in err


def test_gcode_is_converted_on_the_fly(ctl, tmp_path):
    ngc = tmp_path / "part.ngc"
    ngc.write_text(GCODE)
    rc, out, err = ctl("--json", "submit", str(ngc), "--printer", "cartesian", "--feed-max", "400", "--wait")
    job = json.loads(out.strip().splitlines()[-1])
    assert rc == 0, err
    assert (job["name"], job["printer"], job["state"]) == ("part", "cartesian", "completed")
    # 10 + 10 + a quarter circle of radius 10 + 20 mm, from the machine's origin
    assert job["report"]["distance_mm"] == pytest.approx(40.0 + 5.0 * 3.141592653589793, rel=1e-3)


def test_gcode_rapids_run_at_the_printers_feed_max_from_the_server(ctl, server, tmp_path):
    """Without --feed-max, G0 takes the printer resource's cartesian.feed_max (500 mm/s here)."""
    ngc = tmp_path / "rapid.ngc"
    ngc.write_text("G21 G90\nG0 X20\nG1 X0 F600\nM2\n")
    rc, out, err = ctl("--json", "submit", str(ngc), "--printer", "cartesian", "--wait")
    assert rc == 0, err
    job = json.loads(out.strip().splitlines()[-1])
    with Client(server.url) as c:
        feed_max = c.printer("cartesian").extra["cartesian"]["feed_max"]
        document = c._request("GET", f"/jobs/{job['id']}/document")
    assert feed_max == 500.0
    assert [m.get("feed", document["feed"]) for m in document["moves"]] == [feed_max, 10.0]
    assert job["state"] == "completed"


def test_gcode_errors_and_refusals_name_the_gcode_line(ctl, tmp_path):
    ngc = tmp_path / "broken.ngc"
    ngc.write_text("G21 G90\nG1 X10 F600\nG2 X20\n")  # an arc with no centre
    rc, _, err = ctl("submit", str(ngc), "--printer", "cartesian", "--feed-max", "400")
    assert rc == 2 and f"{ngc}: line 3" in err and "Traceback" not in err
    far = tmp_path / "far.ngc"
    far.write_text("G21 G90\nG1 X400 Y0 F600\nG1 X9999\n")  # the arm reaches 600 mm
    rc, _, err = ctl("submit", str(far), "--printer", "two-link", "--feed-max", "400")
    assert rc == 2 and "moves[1]" in err and f"({far} line 3)" in err


def test_gcode_command_writes_a_job_document(ctl, tmp_path):
    ngc, out_json = tmp_path / "part.ngc", tmp_path / "part.json"
    ngc.write_text(GCODE)
    rc, _, err = ctl("gcode", str(ngc), "-o", str(out_json))
    job = json.loads(out_json.read_text())
    assert rc == 0 and job["name"] == "part" and [m["type"] for m in job["moves"]] == ["line", "line", "arc", "line"]
    rc, _, err = ctl("gcode", str(tmp_path / "none.ngc"))
    assert rc == 2 and "none.ngc" in err


def test_queue_operations_list_and_status(ctl, square):
    rc, out, _ = ctl("--json", "submit", str(square), "--hold")
    job_id = str(json.loads(out)["id"])
    assert rc == 0
    rc, out, _ = ctl("list", "--state", "held", "--json")
    assert rc == 0 and [j["id"] for j in json.loads(out)] == [int(job_id)]
    rc, out, _ = ctl("list")
    assert rc == 0 and out.splitlines()[0].split()[:3] == ["ID", "STATE", "PROGRESS"] and "held" in out
    rc, out, _ = ctl("status", job_id)
    assert rc == 0 and "state         held" in out
    assert ctl("release", job_id)[0] == 0
    rc, out, err = ctl("watch", job_id)
    assert rc == 0 and out.strip().endswith(": completed") and "%" in err
    rc, _, err = ctl("cancel", job_id)
    assert rc == 2 and "refused (409)" in err and "completed" in err
    rc, _, err = ctl("status", "999999")
    assert rc == 2 and "refused (404)" in err
    assert ctl("delete", job_id)[0] == 0
    rc, out, _ = ctl("--json", "list", "--state", "completed")
    assert int(job_id) not in [j["id"] for j in json.loads(out)]
    rc, _, err = ctl("list", "--state", "finished")
    assert rc == 2 and "finished" in err


def test_hold_pause_resume_through_printctl(ctl, square, server):
    with Client(server.url, OPERATOR_TOKEN) as c:
        assert ctl("printer", "cartesian", "pause")[0] == 0
        assert c.printer("cartesian").state is PrinterState.STOPPED
        rc, out, _ = ctl("--json", "submit", str(square))
        job_id = str(json.loads(out)["id"])
        rc, out, _ = ctl("hold", job_id)
        assert rc == 0 and ": held" in out
        assert ctl("release", job_id)[0] == 0
        assert c.job(int(job_id)).state is JobState.PENDING
        assert ctl("printer", "cartesian", "resume")[0] == 0
        assert c.wait(int(job_id), timeout=30).state is JobState.COMPLETED
        assert ctl("pause", job_id)[0] == 2  # a completed job cannot be paused


def test_override(ctl, server):
    rc, out, _ = ctl("override", "cartesian", "0.25")
    assert rc == 0 and "feed override 0.25" in out
    rc, out, _ = ctl("--json", "printer", "cartesian")
    assert json.loads(out)["override"] == {"operator": 0.25}
    rc, out, _ = ctl("--json", "printers")
    assert [p["override"]["operator"] for p in json.loads(out)] == [0.25, 1.0]
    with pytest.raises(SystemExit) as e:
        main(["override", "cartesian", "2.5"])
    assert e.value.code == 2
    rc, _, err = ctl("override", "nowhere", "0.5")
    assert rc == 2 and "404" in err


def test_validate_prints_the_report(ctl, square):
    rc, out, _ = ctl("--json", "validate", str(square))
    report = json.loads(out)
    assert rc == 0 and report["completed"] and report["distance_mm"] == pytest.approx(40.0, rel=1e-3)


def test_unreachable_server_exits_1_with_a_clear_message(ctl, square):
    url = f"http://127.0.0.1:{free_port()}"
    rc, out, err = ctl("--server", url, "submit", str(square))
    assert rc == 1 and out == "" and f"cannot reach the print server at {url}" in err and "Traceback" not in err
    rc, _, err = ctl("list", "--server", url)
    assert rc == 1 and url in err


def test_wrong_token_exits_2(ctl, square):
    rc, _, err = ctl("--token", "nope", "submit", str(square))
    assert rc == 2 and "refused (401)" in err


def test_watch_of_a_canceled_job_exits_3(server, square):
    """The console command in its own process, watching while another client cancels the job."""
    with Client(server.url, OPERATOR_TOKEN) as c:
        c.set_override("cartesian", 0.05)
        job = c.submit(square)
        env = {**os.environ, "PYTHONPATH": str(REPO), "PRINTSERVER_URL": server.url}
        watch = subprocess.Popen(
            [sys.executable, "-m", "clients.printctl", "watch", str(job.id)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            end = time.monotonic() + 20
            while c.job(job.id).state is not JobState.PROCESSING and time.monotonic() < end:
                time.sleep(0.05)
            c.cancel(job.id)
            out, err = watch.communicate(timeout=30)
        finally:
            if watch.poll() is None:
                watch.kill()
            c.set_override("cartesian", 1.0)
    assert watch.returncode == 3, err
    assert "canceled" in out.strip().splitlines()[-1]
