"""The README's curl section, run line for line against a live server (with tokens, so the
Authorization lines are needed): the whole job life cycle must succeed and leave what it says."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from clients.client import Client, JobState, NotFound

from live_server import OPERATOR_TOKEN, LiveServer

REPO = Path(__file__).resolve().parent.parent
HEADING = "## The job life cycle with curl"
SCRIPT = REPO / "clients" / "examples" / "lifecycle.sh"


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
    _, block = readme_block()
    # python3 must be the interpreter that has the project's packages (websockets).
    env = {
        **os.environ,
        "PRINTSERVER_URL": server.url,
        "PRINTSERVER_TOKEN": OPERATOR_TOKEN,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
    }
    out = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", block], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, f"stdout:\n{out.stdout}\nstderr:\n{out.stderr}"
    frames = [d for d in map(_json, out.stdout.splitlines()) if isinstance(d, dict) and "type" in d]
    assert frames[0]["type"] == "snapshot"
    ended = [f["job"] for f in frames if f["type"] == "job" and f["job"]["state"] == "completed"]
    assert ended and ended[-1]["name"] == "square"
    assert any(f["type"] == "progress" and f["override"]["operator"] == 0.5 for f in frames)
    with Client(server.url) as c:
        done = c.jobs(state="completed")
        assert [j.name for j in done] == ["square"] and done[0].progress == 1.0
        canceled = c.jobs(state="canceled")
        assert canceled == []  # the script deleted it
        with pytest.raises(NotFound):
            c.job(done[0].id + 1)
        p = c.printer("cartesian")
        assert p.override_operator == 1.0 and p.state.value == "idle"
        assert not c.jobs(state=[s for s in JobState if not s.ended])


def _json(line: str):
    try:
        return json.loads(line)
    except ValueError:
        return None
