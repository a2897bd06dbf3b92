"""`printserver simulate --realtime` and `--inject`, end to end through the command line."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _job(tmp_path: Path, side: float = 30.0, feed: float = 100.0) -> Path:
    pts = [[side, 0.0, 0.0], [side, side, 0.0], [0.0, side, 0.0], [0.0, 0.0, 0.0]]
    doc = {"name": "square", "printer": "cartesian", "feed": feed, "moves": [{"type": "line", "to": p} for p in pts]}
    p = tmp_path / "square.json"
    p.write_text(json.dumps(doc))
    return p


def _simulate(*args: str) -> tuple[int, dict, str]:
    r = subprocess.run(
        [sys.executable, "-m", "printserver.cli", "simulate", *args, "--json"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
    )
    lines = r.stdout.strip().splitlines()
    report = json.loads(lines[-1]) if lines and lines[-1].startswith("{") else {}
    return r.returncode, report, r.stderr


def test_realtime_run_completes_and_reports_timing(tmp_path):
    code, rep, err = _simulate(str(_job(tmp_path)), "--realtime")
    assert code == 0, err
    assert rep["completed"] is True and rep["stop_reason"] is None
    t = rep["timing"]
    assert t["cycles"] >= round(rep["duration_s"] / 0.001) - 1
    assert 0 <= t["overruns"] <= t["cycles"]
    assert 0.0 <= t["lateness_us"]["p50"] <= t["lateness_us"]["p99"] <= t["lateness_us"]["max"]
    for j in rep["joints"]:
        assert j["peak_following_error"] >= 0.0


def test_realtime_and_dry_run_agree_on_the_motion(tmp_path):
    job = str(_job(tmp_path))
    _, rt, _ = _simulate(job, "--realtime")
    _, dry, _ = _simulate(job)
    # motion is stepped in trajectory time: wall-clock pacing changes nothing of it
    assert rt["duration_s"] == dry["duration_s"]
    assert rt["distance_mm"] == dry["distance_mm"]
    assert [j["peak_velocity"] for j in rt["joints"]] == [j["peak_velocity"] for j in dry["joints"]]


def test_injected_fault_stops_the_dry_run_with_exit_3(tmp_path):
    trace = tmp_path / "t.csv"
    code, rep, err = _simulate(str(_job(tmp_path)), "--inject", "drive-fault:y@0.3", "--trace", str(trace))
    assert code == 3, err
    assert rep["completed"] is False
    assert "y" in rep["stop_reason"] and "fault" in rep["stop_reason"]
    assert rep["duration_s"] < 1.2
    with trace.open() as f:
        header = next(csv.reader(f))
    assert {"x_actual", "y_actual", "z_actual"} <= set(header)


def test_injected_fault_stops_the_realtime_run_with_exit_3_as_in_the_dry_run(tmp_path):
    job = str(_job(tmp_path))
    code, rt, err = _simulate(job, "--realtime", "--inject", "frame-loss:x@0.3")
    assert code == 3, err
    assert rt["completed"] is False and "lost frames" in rt["stop_reason"]
    assert "timing" in rt
    # faults are timed in motion time, so the real-time run stops exactly as the dry run does
    code, dry, err = _simulate(job, "--inject", "frame-loss:x@0.3")
    assert code == 3, err
    for key in ("stop_reason", "duration_s", "distance_mm", "joints"):
        assert rt[key] == dry[key], key


def test_bad_inject_spec_is_refused_with_a_clear_error(tmp_path):
    code, _, err = _simulate(str(_job(tmp_path)), "--inject", "meteor@1")
    assert code == 2
    assert "meteor" in err
