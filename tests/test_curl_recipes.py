"""The README's curl section, run line for line against a live server (with tokens, so the
Authorization lines are needed): the whole job life cycle must succeed and leave what it says."""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest

from clients.client import Client, JobState, NotFound

from live_server import OPERATOR_TOKEN, LiveServer

REPO = Path(__file__).resolve().parent.parent
HEADING = "## The job life cycle with curl"
SCRIPT = REPO / "clients" / "examples" / "lifecycle.sh"
USER_PATH = "/usr/local/bin:/usr/bin:/bin"


def readme_block() -> tuple[Path, str]:
    """The first ```sh block under the heading in README.md."""
    path = REPO / "README.md"
    text = path.read_text()
    assert HEADING in text, f"no {HEADING!r} section in README.md"
    section = text.split(HEADING, 1)[1]
    m = re.search(r"^```sh\n(.*?)^```", section, re.S | re.M)
    assert m, f"{path}: no ```sh block under {HEADING!r}"
    return path, m.group(1)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = LiveServer(tmp_path_factory.mktemp("curl"))
    yield s
    s.stop()


def test_the_readme_quotes_the_example_script():
    path, block = readme_block()
    assert block == SCRIPT.read_text(), f"{path} and {SCRIPT} differ"


def test_the_curl_life_cycle_runs_against_a_live_server(server, tmp_path):
    # A user's PATH: the system's python3 (no project packages), not the venv's.
    env = {**os.environ, "PRINTSERVER_URL": server.url, "PRINTSERVER_TOKEN": OPERATOR_TOKEN, "PATH": USER_PATH}
    env.pop("VIRTUAL_ENV", None)
    env.pop("PYTHONPATH", None)
    out = subprocess.run(["bash", str(SCRIPT)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, f"stdout:\n{out.stdout}\nstderr:\n{out.stderr}"
    answers = [d for d in map(_json, out.stdout.splitlines()) if isinstance(d, dict)]
    square = [a for a in answers if a.get("name") == "square" and "state" in a]
    states = [a["state"] for a in square]
    # held, then the job followed: processing, paused (stopped), processing again, completed.
    assert states[0] == "held" and "completed" in states, states
    paused = states.index("stopped")
    assert "processing" in states[:paused] and "processing" in states[paused:], states
    assert any(a.get("name") == "cartesian" and a.get("override", {}).get("operator") == 0.5 for a in answers)
    with Client(server.url) as c:
        done = c.jobs(state="completed")
        assert [j.name for j in done] == ["square"] and done[0].progress == 1.0
        states = [h["state"] for h in c.history(done[0].id) if h["state"]]
        changes = [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]
        assert changes == ["held", "pending", "processing", "stopped", "processing", "completed"], states
        canceled = c.jobs(state="canceled")
        assert canceled == []  # the script deleted it
        with pytest.raises(NotFound):
            c.job(done[0].id + 1)
        p = c.printer("cartesian")
        assert p.override_operator == 1.0 and p.state.value == "idle"
        assert not c.jobs(state=[s for s in JobState if not s.ended])


def test_the_script_stops_at_the_first_failure(tmp_path):
    # No server there: the first curl fails, and nothing after it runs.
    env = {**os.environ, "PRINTSERVER_URL": "http://127.0.0.1:9", "PATH": USER_PATH}
    out = subprocess.run(["bash", str(SCRIPT)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and not (tmp_path / "square.json").exists(), out.stdout


def _json(line: str):
    try:
        return json.loads(line)
    except ValueError:
        return None
