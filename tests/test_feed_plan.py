"""The feed plan (printserver.motion.feed_plan): the S-curve following it keeps every limit on
seeded random jobs, no plan beats TOPP-RA, a submitted job is planned once, and overrides and a
pause mid-plan break nothing."""

import math
import os
import statistics

import numpy as np
import pytest
from experiments import planned_run, random_job, topp3_time, topp_bound
from fastapi.testclient import TestClient

import printserver.motion.feed_plan as feed_plan
import printserver.worker.machine as machine_mod
from printserver.api import Settings, create_app
from printserver.config import PrinterConfig, demo_printer, demo_printers
from printserver.jobdoc import JobError, parse_job
from printserver.motion.run_state import RunOutcome, StopKind, StopReason

ZERO = {"position": 0, "velocity": 0, "acceleration": 0}


def random_dh_robot(rng: np.random.Generator, k: int) -> PrinterConfig:
    """The ur5's shape with its links stretched or shrunk by up to 30 % and random joint limits."""
    d = demo_printer("ur5").model_dump()
    d["printer"]["name"] = f"dh-{k}"
    d["driver"]["dh"] = [
        [a * rng.uniform(0.7, 1.3), dd * rng.uniform(0.7, 1.3), alpha, theta]
        for a, dd, alpha, theta in d["driver"]["dh"]
    ]
    for j in d["joints"]:
        j["velocity"] = float(rng.uniform(90.0, 270.0))
        j["acceleration"] = float(rng.uniform(180.0, 720.0))
    return PrinterConfig.model_validate(d)


def short_job(printer: PrinterConfig, rng: np.random.Generator) -> dict:
    """Two moves near home (lines, arcs, NURBS of some 10 to 40 mm) at feeds up to the maximum:
    every kind of move and speed in a few hundred steps."""
    from printserver.drivers.registry import make_driver

    home = np.asarray(make_driver(printer).forward(printer.printer.home).xyz, dtype=float)
    planar = printer.printer.driver == "two-link"
    flat = np.array([1.0, 1.0, 0.0 if planar else 1.0])
    cur = home.copy()
    moves: list[dict] = []
    for _ in range(2):
        kind = rng.choice(["line", "arc", "nurbs"])
        feed = float(rng.uniform(0.2, 1.0) * printer.cartesian.feed_max)
        if kind == "line":
            cur = cur + rng.uniform(-40.0, 40.0, 3) * flat
            moves.append({"type": "line", "to": cur.tolist(), "feed": feed})
        elif kind == "arc":
            r, phi, turn = rng.uniform(5.0, 20.0), rng.uniform(0.0, 2 * math.pi), rng.uniform(0.5, 2 * math.pi)
            centre = cur + r * np.array([math.cos(phi), math.sin(phi), 0.0])
            a0 = math.atan2(cur[1] - centre[1], cur[0] - centre[0])
            cur = np.array([centre[0] + r * math.cos(a0 + turn), centre[1] + r * math.sin(a0 + turn), cur[2]])
            moves.append({"type": "arc", "to": cur.tolist(), "center": centre.tolist(), "feed": feed})
        else:
            pts = [cur]
            for _ in range(3):
                pts.append(pts[-1] + rng.uniform(-15.0, 15.0, 3) * flat)
            moves.append({"type": "nurbs", "degree": 3, "points": [p.tolist() for p in pts], "feed": feed})
            cur = pts[-1]
        if printer.name == "xyzac" and rng.random() < 0.5:
            a, c = math.radians(rng.uniform(5.0, 20.0)), math.radians(rng.uniform(-60.0, 60.0))
            moves[-1]["axis"] = [math.sin(a) * math.sin(c), math.sin(a) * math.cos(c), math.cos(a)]
    doc = {"name": "short", "feed": float(printer.cartesian.feed_max), "moves": moves}
    if printer.name == "xyzac":
        doc["start"] = {"joints": [0.0, 0.0, 0.0, 10.0, 0.0]}
    return doc


def _finish(r, max_t=60.0):
    cart = r.printer.cartesian
    while r.outcome is RunOutcome.RUNNING:
        smp = r.step()
        # The tool: the S-curve never goes above feed_max nor beyond its acceleration.
        assert smp.speed <= cart.feed_max * (1 + 1e-9) and abs(smp.accel) <= cart.accel * (1 + 1e-9)
        assert r.t < max_t, "the run did not end"
    return r


@pytest.mark.slow
def test_seeded_random_jobs_keep_every_joint_and_tool_limit():
    """500 jobs of two moves: 100 per demo printer, 100 on 20 random DH robots."""
    rng = np.random.default_rng(2026)
    printers = [(p, 100) for p in demo_printers()] + [(random_dh_robot(rng, k), 5) for k in range(20)]
    counts = {"completed": 0, "stopped": 0, "refused": 0}
    for printer, n in printers:
        for _ in range(n):
            doc = short_job(printer, rng)
            try:
                r = planned_run(printer, parse_job(doc))
            except JobError as e:
                assert e.where.startswith(("moves[", "start")) and e.reason
                counts["refused"] += 1
                continue
            _finish(r)
            rep = r.report()
            assert rep["violations"] == ZERO, (printer.name, doc)
            if r.outcome is RunOutcome.STOPPED:
                assert isinstance(r.stop, StopReason) and r.stop.kind in StopKind and rep["stop_reason"] == str(r.stop)
            else:
                assert r.outcome is RunOutcome.COMPLETED and r.stop is None
            counts[r.outcome.value] += 1
    assert sum(counts.values()) == 500 and counts["completed"] >= 250, counts


@pytest.mark.parametrize("name", ["two-link", "ur5", "xyzac", "cartesian"])
def test_a_plan_crosses_processes_as_it_was(name):
    """Pickled as columns (door -> server -> dry run), a plan comes back field for field, its path
    segment for segment and pose for pose, to the last bit."""
    import pickle

    from printserver.drivers.registry import make_driver

    printer = demo_printer(name)
    driver = make_driver(printer)
    doc = random_job(printer, np.random.default_rng(12), n_moves=8)
    if name == "ur5":  # the flange turning a little on every other move
        q = driver.forward(printer.printer.home).quat
        for k, m in enumerate(doc["moves"][::2]):
            t = 0.02 * (k + 1)
            m["orientation"] = (math.cos(t) * q + math.sin(t) * np.array([-q[1], q[0], -q[3], q[2]])).tolist()
    plan = feed_plan.plan_job(printer, parse_job(doc), driver)
    back = pickle.loads(pickle.dumps(plan))
    for f in ("scan_s", "scan_q", "probe_s", "probe_q", "speed"):
        np.testing.assert_array_equal(getattr(back, f), getattr(plan, f))
    for f in ("start_joints", "end_d", "end_reason", "poles", "junctions", "zones", "feeds", "pieces", "job"):
        assert getattr(back, f) == getattr(plan, f), f
    assert back.path.zones() == plan.path.zones() and back.path.move_bounds() == plan.path.move_bounds()
    s = np.linspace(0.0, plan.path.length_d, 501)
    for a, b in zip((plan.path.pose(x) for x in s), (back.path.pose(x) for x in s)):
        for f in ("xyz", "axis", "quat"):
            assert (getattr(a, f) is None) == (getattr(b, f) is None)
            if getattr(a, f) is not None:
                np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


@pytest.mark.parametrize("name", ["two-link", "ur5", "xyzac", "cartesian"])
def test_the_door_plan_from_its_file_steps_as_the_plan_made_here(name, tmp_path):
    """Through its file (printserver.worker.plans: zones, stretches and segments as columns, made
    as the run reaches them), a plan moves the machine as the plan it was made from, step for
    step to the last bit, an override change and a pause on the way included."""
    from printserver.drivers.registry import make_driver
    from printserver.motion.job_run import JobRun
    from printserver.worker import plans

    printer = demo_printer(name)
    doc = random_job(printer, np.random.default_rng(21), n_moves=6)
    plan = feed_plan.plan_job(printer, parse_job(doc), make_driver(printer))
    plans.write_plan(tmp_path / "job.plan", plan)
    read = plans.read_plan(tmp_path / "job.plan", printer)
    assert read is not None and read[1] is (plan.job.start is not None)
    runs = [JobRun(p, make_driver(printer)) for p in (plan, read[0])]
    trace: list[list] = [[], []]
    for run, out in zip(runs, trace):
        while run.outcome is RunOutcome.RUNNING and run.steps < 60_000:
            if run.steps == 400:
                run.set_override(0.6)
            elif run.steps == 900:
                run.pause()
            elif run.steps == 1500:
                run.resume()
            smp = run.step()
            out.append((smp.t, smp.s, smp.speed, smp.accel, *smp.joints.tolist()))
    assert runs[0].outcome is not RunOutcome.RUNNING and len(trace[0]) > 1500
    assert trace[0] == trace[1] and runs[0].report() == runs[1].report()


@pytest.mark.parametrize("name", ["two-link", "ur5", "xyzac", "cartesian"])
def test_no_plan_is_faster_than_the_toppra_bound(name):
    """The plan's own traversal time (no jerk) against TOPP-RA's optimum for the same path and
    relaxed limits: never below it, and close to it (the plan is that algorithm)."""
    printer = demo_printer(name)
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(6):
        try:
            r = planned_run(printer, parse_job(random_job(printer, rng, n_moves=2)))
        except JobError:
            continue
        bound = topp_bound(r, r.plan.end_d)
        assert r.plan.motion_t >= bound * (1 - 1e-3), (r.plan.motion_t, bound)
        assert r.plan.motion_t <= 1.5 * bound
        checked += 1
    assert checked >= 3


# What the runs may take over TOPP3's timing, at most and at the median of a printer's jobs. On
# these jobs: at most 1.10 (ur5), medians 1.003 to 1.057; on the planner bench's corpus, 1.09 at most.
RUN_TO_TOPP3 = 1.12
RUN_TO_TOPP3_MEDIAN = 1.07


@pytest.mark.parametrize("name", ["two-link", "ur5", "xyzac", "cartesian"])
def test_runs_come_close_to_a_jerk_limited_time_optimal_timing(name):
    """The run, which keeps the tool's jerk, against copp-py's jerk-limited time-optimal timing of
    the same path (TOPP3): within RUN_TO_TOPP3 of it. TOPP3 itself is no faster than the
    jerk-free optimum, a check of both oracles."""
    printer = demo_printer(name)
    rng = np.random.default_rng(5)
    ratios = []
    for _ in range(5):
        try:
            r = planned_run(printer, parse_job(random_job(printer, rng, n_moves=2)))
        except JobError:
            continue
        while r.outcome is RunOutcome.RUNNING:
            r.step()
        t3 = topp3_time(r, r.profile.state.s)
        if t3 is None:
            continue
        assert t3 >= topp_bound(r, r.profile.state.s) * (1 - 1e-2)
        assert r.t <= RUN_TO_TOPP3 * t3, (r.t, t3)
        ratios.append(r.t / t3)
    assert len(ratios) >= 3
    assert statistics.median(ratios) <= RUN_TO_TOPP3_MEDIAN, ratios


# Counts the parses and plans of the job named "arc" in every process that starts with it on its
# path: the door's checks run in helper processes, where a monkeypatch of this one cannot reach.
_COUNTING = """
import os

import printserver.jobdoc as jobdoc
import printserver.motion.feed_plan as feed_plan

_out = os.environ["PRINTSERVER_TEST_COUNTS"]


def _note(what):
    with open(_out, "a") as f:
        f.write(what + "\\n")


def _counted(what, real, name_of):
    def counted(*a, **k):
        out = real(*a, **k)
        if name_of(a, out) == "arc":
            _note(what)
        return out

    return counted


feed_plan.plan_job = _counted("plan", feed_plan.plan_job, lambda a, out: a[1].name)
jobdoc.parse_job = _counted("parse", jobdoc.parse_job, lambda a, out: out.name)
"""


def _count_in_every_process(tmp_path, monkeypatch):
    """The file every process started from now on notes its parses and plans of "arc" in."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_COUNTING)
    counts = tmp_path / "counts"
    counts.write_text("")
    monkeypatch.setenv("PRINTSERVER_TEST_COUNTS", str(counts))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(site), os.environ.get("PYTHONPATH")])))
    return counts


def _wait_state(c, url: str, state: str, timeout_t: float = 60.0) -> dict:
    import time

    deadline = time.monotonic() + timeout_t
    while (job := c.get(url).json())["state"] != state:
        assert time.monotonic() < deadline and job["state"] not in ("aborted", "stopped", "completed"), job
        time.sleep(0.05)
    return job


def test_a_job_whose_door_plan_no_longer_fits_is_planned_again_by_its_worker(tmp_path, monkeypatch):
    """Planned at the door from where the job ahead would leave the machine, a job whose job
    ahead is canceled on the way starts elsewhere: its worker plans it again from there (a second
    parse and plan, in the worker), and it runs from where the machine stands to its end."""
    import time

    counts = _count_in_every_process(tmp_path, monkeypatch)
    printer = demo_printer("cartesian")
    ahead = {"name": "ahead", "feed": 20.0, "moves": [{"type": "line", "to": [200.0, 0.0, 0.0]}]}
    arc = {
        "name": "arc",
        "feed": 300.0,
        "moves": [
            {"type": "line", "to": [40.0, 0.0, 0.0]},
            {"type": "arc", "to": [0.0, 0.0, 0.0], "center": [20.0, 0.0, 0.0]},
        ],
    }
    app = create_app(Settings(printers=[printer], data_dir=tmp_path / "spool"))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        deadline = time.monotonic() + 60.0
        while c.get(f"/printers/{printer.name}").json()["position"] is None:
            assert time.monotonic() < deadline, "no worker within 60 s"
            time.sleep(0.05)
        first = c.post("/jobs", json=ahead).json()["id"]
        second = c.post("/jobs", json=arc).json()["id"]
        while c.get(f"/jobs/{first}").json()["progress"] < 0.05:
            assert time.monotonic() < deadline, "the job ahead does not move"
            time.sleep(0.05)
        assert c.post(f"/jobs/{first}/cancel").status_code == 200
        stopped_at = _wait_state(c, f"/jobs/{first}", "canceled")["report"]["distance_mm"]
        assert 5.0 < stopped_at < 190.0
        job = _wait_state(c, f"/jobs/{second}", "completed")
    report = job["report"]
    assert report["completed"] and report["violations"] == ZERO
    # From where the first stopped: a line back to x = 40 and the half circle, not 160 mm of line.
    assert report["distance_mm"] == pytest.approx(abs(stopped_at - 40.0) + 20.0 * math.pi, abs=1e-3)
    assert sorted(counts.read_text().split()) == ["parse", "parse", "plan", "plan"]


@pytest.mark.parametrize("route", ["strict", "accepted", "validation", "worker"])
def test_a_submitted_job_is_parsed_and_planned_once(tmp_path, monkeypatch, route):
    """The document is parsed once and planned once (in the door's helper process, none in the
    server's), and the dry run steps that same plan: at the door of a printer that needs the whole
    dry run first, in the dry-run helper after an ordinary printer accepted the job, and in a
    validation's; and so does the real worker that runs it (its plan file, then, is gone)."""
    import time
    from importlib import resources

    from printserver.config import parse_printer

    counts = _count_in_every_process(tmp_path, monkeypatch)
    here = {"plan": 0, "parse": 0}
    real_plan, real_parse = feed_plan.plan_job, parse_job
    import printserver.spooler as spooler_mod

    def counted_plan(*a, **k):
        here["plan"] += 1
        return real_plan(*a, **k)

    def counted_parse(*a, **k):
        here["parse"] += 1
        return real_parse(*a, **k)

    monkeypatch.setattr(feed_plan, "plan_job", counted_plan)
    monkeypatch.setattr(machine_mod, "plan_job", counted_plan)
    monkeypatch.setattr(spooler_mod, "parse_job", counted_parse)
    text = resources.files("printserver").joinpath("demo_printers", "cartesian.toml").read_text()
    if route == "strict":
        text = text.replace('name = "cartesian"', 'name = "strict"') + "\n[spool]\nrefuse_position_stops = true\n"
    printer = parse_printer(text, source="printer")
    doc = {
        "name": "arc",
        "feed": 300.0,
        "printer": printer.name,
        "moves": [
            {"type": "line", "to": [40.0, 0.0, 0.0]},
            {"type": "arc", "to": [0.0, 0.0, 0.0], "center": [20.0, 0.0, 0.0]},
        ],
    }
    app = create_app(Settings(printers=[printer], data_dir=tmp_path / "spool", start_workers=route == "worker"))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        if route == "worker":
            # Where the machine stands is known at the door once its worker has said so.
            deadline = time.monotonic() + 60.0
            while c.get(f"/printers/{printer.name}").json()["position"] is None:
                assert time.monotonic() < deadline, "no worker within 60 s"
                time.sleep(0.05)
        if route == "validation":
            r = c.post("/validations", json=doc)
            assert r.status_code == 202, r.text
            url = r.headers["Location"]
        else:
            r = c.post("/jobs", json=doc)
            assert r.status_code == 201, r.text
            url = f"/jobs/{r.json()['id']}"
        deadline = time.monotonic() + 60.0
        while (report := c.get(url).json()["report"]) is None:
            assert time.monotonic() < deadline, "no report within 60 s"
            time.sleep(0.05)
        assert report["completed"] is True
        if route == "worker":
            _wait_state(c, url, "completed")
            # The job's plan file goes when it ends, the dry run's when that is done.
            while any((tmp_path / "spool" / "plans").iterdir()):
                assert time.monotonic() < deadline, list((tmp_path / "spool" / "plans").iterdir())
                time.sleep(0.05)
    assert here == {"plan": 0, "parse": 0}
    assert sorted(counts.read_text().split()) == ["parse", "plan"]


def _ur5_nurbs():
    p = demo_printer("ur5")
    from printserver.drivers.registry import make_driver

    x0 = [float(v) for v in make_driver(p).forward(p.printer.home).xyz]
    pts = [
        x0,
        [x0[0] + 50, x0[1] + 40, x0[2] - 40],
        [x0[0] + 110, x0[1] - 30, x0[2] - 60],
        [x0[0] + 170, x0[1] + 40, x0[2] - 10],
        [x0[0] + 210, x0[1] - 10, x0[2] + 10],
    ]
    return p, parse_job({"name": "n", "feed": 400.0, "moves": [{"type": "nurbs", "degree": 3, "points": pts}]})


def _circle():
    p = demo_printer("two-link")
    from experiments import circle

    return p, circle().job


def _tilt():
    p = demo_printer("xyzac")
    a, c = math.radians(15.0), math.radians(40.0)
    axis = [math.sin(a) * math.sin(c), math.sin(a) * math.cos(c), math.cos(a)]
    return p, parse_job(
        {
            "name": "t",
            "feed": 300.0,
            "start": {"joints": [0.0, 0.0, 0.0, 10.0, 0.0]},
            "moves": [
                {"type": "line", "to": [100.0, 60.0, -20.0], "axis": axis},
                {"type": "line", "to": [-60.0, 80.0, 0.0]},
            ],
        }
    )


@pytest.mark.parametrize("make", [_ur5_nurbs, _circle, _tilt])
def test_override_changes_and_a_pause_mid_plan_break_no_limit(make):
    printer, job = make()
    ref = _finish(planned_run(printer, job))
    assert ref.report()["violations"] == ZERO
    r = planned_run(printer, job)
    events = {
        int(0.15 * ref.steps): lambda: r.set_override(2.0),
        int(0.3 * ref.steps): lambda: r.set_override(0.3),
        int(0.4 * ref.steps): r.pause,
        int(0.4 * ref.steps) + 1500: r.resume,
        int(0.5 * ref.steps) + 1500: lambda: r.set_override(1.0),
    }
    paused = False
    while r.outcome is RunOutcome.RUNNING:
        act = events.get(r.steps)
        if act is not None:
            act()
        smp = r.step()
        paused |= smp.state.value == "paused"
        assert r.t < 120.0
    rep = r.report()
    assert rep["violations"] == ZERO and rep["completed"], rep
    assert paused and rep["distance_mm"] == pytest.approx(ref.report()["distance_mm"])
