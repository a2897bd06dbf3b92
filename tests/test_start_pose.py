"""Issue 14, item 6: a job the door accepts does not fail on the machine for where it starts.

The door used to plan every job from `home` (or its `start`) while the machine runs it from where
it stands: the same circle job submitted twice was accepted twice and the second aborted ("moves[0].to:
zero-length line"); a job valid only from home was accepted wherever the machine stood. Now the door
plans from where the machine will stand when the job starts: where it stands, or where the last job
queued ahead leaves it. A first line to where the job starts is done already. The machine plans
each job again from where it really stands, so a guess that turned out wrong (a job ahead
canceled) never moves it anywhere the job did not say.

A real server (tests/live.py: uvicorn in a thread, the two-link printer's real worker process).
The two-link arm's home [0, 90] puts its tool at (300, 300).
"""

from __future__ import annotations

import math

import httpx
import pytest

from live import ENDED, LiveServer, wait_for

P = [400.0, 200.0, 0.0]  # where the circle job ends
CIRCLE = {"type": "arc", "to": P, "center": [350.0, 200.0, 0.0], "turns": 1}  # 50 mm radius, through P
CIRCLE_D = 2 * math.pi * 50.0


def job(name: str, *moves: dict, **extra) -> dict:
    return {"name": name, "printer": "two-link", "feed": 300.0, "moves": list(moves), **extra}


CIRCLE_JOB = job("circle", {"type": "line", "to": P}, CIRCLE)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("start-pose"), ("two-link",)) as s:
        yield s


def run(c: httpx.Client, doc: dict, state: str = "completed") -> dict:
    """Submit a job and wait for its end, which must be `state`."""
    r = c.post("/jobs", json=doc)
    assert r.status_code == 201, r.text
    ended = wait_for(lambda: (j := c.get(f"/jobs/{r.json()['id']}").json())["state"] in ENDED and j, 60.0, "its end")
    assert ended["state"] == state, ended
    return ended


def go_home(c: httpx.Client) -> None:
    """Bring the arm home, wherever the module's earlier tests (or none, on a fresh server) left
    it: a job whose only line ends where the machine stands goes nowhere, and is refused so."""
    r = c.post("/jobs", json=job("home", {"type": "line", "to": [300.0, 300.0, 0.0]}))
    if r.status_code == 422 and "no move that goes anywhere" in r.json()["detail"]:
        return
    assert r.status_code == 201, r.text
    ended = wait_for(lambda: (j := c.get(f"/jobs/{r.json()['id']}").json())["state"] in ENDED and j, 60.0, "home")
    assert ended["state"] == "completed", ended


def refused(c: httpx.Client, doc: dict, where: str, words: str) -> None:
    for validate in (False, True):
        r = c.post("/jobs", params={"validate": validate}, json=doc)
        assert r.status_code == 422, r.text
        assert r.json()["where"] == where and words in r.json()["detail"], r.json()


def test_the_same_circle_job_submitted_twice_runs_twice(c):
    first = run(c, CIRCLE_JOB)
    assert first["report"]["path_length_mm"] > CIRCLE_D + 100.0  # from home: the line, then the circle
    second = run(c, CIRCLE_JOB)  # was aborted: "moves[0].to: zero-length line"
    # Its first line is done already: the run is the circle alone, as its dry run said at the door.
    assert second["report"]["completed"] and second["report"]["path_length_mm"] == pytest.approx(CIRCLE_D, rel=1e-6)
    r = c.post("/jobs", params={"validate": True}, json=CIRCLE_JOB)
    assert r.status_code == 200 and r.json()["path_length_mm"] == pytest.approx(CIRCLE_D, rel=1e-6), r.text


def test_start_joints_outside_the_limits_are_refused_at_the_door(c):
    refused(c, job("offside", {"type": "line", "to": P}, start={"joints": [9999.0, 0.0]}), "start.joints", "j1")


def test_the_door_plans_from_where_the_machine_stands(c):
    run(c, CIRCLE_JOB)  # the machine stands at P
    # A full circle through home, and through nowhere near P: valid from home only. It was
    # accepted, then aborted on the machine.
    from_home = job("from home", {"type": "arc", "to": [300.0, 300.0, 0.0], "center": [250.0, 300.0, 0.0], "turns": 1})
    refused(c, from_home, "moves[0].center", "not equidistant")
    # A start that is not where the machine stands, with no job ahead: it would only abort.
    at_home = job("at home", {"type": "line", "to": [400.0, 250.0, 0.0]}, start={"joints": [0.0, 90.0]})
    refused(c, at_home, "start.joints", "not where the machine stands")
    # Held, it may run once the machine has gone there: the door cannot know, the machine checks.
    r = c.post("/jobs", json=at_home | {"hold": True})
    assert r.status_code == 201 and r.json()["state"] == "held", r.text
    c.post(f"/jobs/{r.json()['id']}/cancel")


def test_behind_a_job_the_door_plans_from_where_that_job_leaves_the_machine(c):
    go_home(c)
    ahead = c.post("/jobs", json=CIRCLE_JOB | {"feed": 50.0}).json()  # from home to P, then round: 9 s
    # The circle alone starts at P only: from home, where the machine stands now, it is refused.
    behind = c.post("/jobs", json=job("circle only", CIRCLE))
    assert behind.status_code == 201, behind.text
    assert c.get(f"/jobs/{ahead['id']}").json()["state"] in ("pending", "processing")
    ended = wait_for(lambda: (j := c.get(f"/jobs/{behind.json()['id']}").json())["state"] in ENDED and j, 60.0, "end")
    assert ended["state"] == "completed", ended
    assert c.get(f"/jobs/{ahead['id']}").json()["state"] == "completed"


def test_when_the_job_ahead_leaves_the_machine_elsewhere_the_machine_plans_from_there(c):
    go_home(c)
    slow = job("slow", {"type": "line", "to": P}, {"type": "line", "to": [300.0, 300.0, 0.0]}, feed=20.0)
    ahead = c.post("/jobs", json=slow).json()  # about 14 s, ending at home
    behind = c.post("/jobs", json=job("to P", {"type": "line", "to": P})).json()  # planned from home
    wait_for(lambda: 0.1 < c.get(f"/jobs/{ahead['id']}").json()["progress"] < 0.4, 30.0, "the job ahead under way")
    c.post(f"/jobs/{ahead['id']}/cancel")
    # It runs from where the canceled job stopped, between home and P: a shorter line than planned.
    ended = wait_for(lambda: (j := c.get(f"/jobs/{behind['id']}").json())["state"] in ENDED and j, 60.0, "its end")
    assert ended["state"] == "completed", ended
    assert 0.0 < ended["report"]["path_length_mm"] < math.dist(P, [300.0, 300.0, 0.0]) - 10.0, ended["report"]
