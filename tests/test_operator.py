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
