"""The monitor page in Debian's Chromium (Playwright), against a real server with real workers:
submit a job file, watch it progress, pause, resume, complete; the plots and the path view get
their points; G-code goes through the server's conversion; the token is entered once.
Screenshots land in the test's tmp dir."""

from __future__ import annotations

import json
import os
import re
import shutil
import time

import httpx
import pytest
from playwright.sync_api import expect, sync_playwright

from printserver.api.auth import Role
from printserver.config import demo_printer

from live import LiveServer, wait_for


def chromium() -> str:
    """Debian's Chromium: $CHROMIUM, else the first chromium on PATH."""
    path = os.environ.get("CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if not path:
        pytest.fail(
            "the monitor's browser tests need Chromium: `apt-get install -y chromium` "
            "(Debian's build; Playwright's own download is not used), or set CHROMIUM=/path/to/it"
        )
    return path


CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("monitor")) as s:
        yield s


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium(), args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture
def page(browser):
    page = browser.new_page(viewport={"width": 1400, "height": 1100})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    yield page
    page.close()
    assert not errors, errors


def square_job() -> dict:
    """A 40 mm square with a half circle, about 4 s at 50 mm/s on the cartesian printer."""
    return {
        "name": "square",
        "printer": "cartesian",
        "feed": 50.0,
        "moves": [
            {"type": "line", "to": [40.0, 0.0, 0.0]},
            {"type": "line", "to": [40.0, 40.0, 0.0]},
            {"type": "arc", "to": [0.0, 40.0, 0.0], "center": [20.0, 40.0, 0.0], "normal": [0, 0, 1]},
            {"type": "line", "to": [0.0, 0.0, 0.0]},
        ],
    }


def set_override(page, server, feed: float) -> None:
    """The feed-override slider, moved by the operator, reaches the printer."""
    page.eval_on_selector(
        "#printer-cartesian .override", f"el => {{ el.value = '{feed}'; el.dispatchEvent(new Event('change')); }}"
    )
    expect(page.locator("#printer-cartesian output")).to_have_text(f"{round(100 * feed)} %")
    page.wait_for_function(f"() => window.monitor.printers.get('cartesian').override.operator === {feed}")
    with httpx.Client(base_url=server.url) as c:
        assert c.get("/printers/cartesian").json()["override"]["operator"] == feed


def points(page, selector: str) -> int:
    return int(page.get_attribute(selector, "data-points"))


def test_submit_watch_pause_resume_complete(server, page, tmp_path):
    job_file = tmp_path / "square.json"
    job_file.write_text(json.dumps(square_job()))
    page.goto(server.url + "/")
    expect(page.locator("#conn")).to_have_text("live")
    expect(page.locator("#printer-cartesian .badge").first).to_have_text("idle")
    expect(page.locator("#printer-two-link")).to_be_visible()
    # At a fifth of its feed the 4 s job lasts 20 s, so it cannot end before the operator's steps
    # below, however slowly a loaded host lets this test go; it finishes at 150 % after the resume.
    set_override(page, server, 0.2)

    page.set_input_files("#job-file", str(job_file))
    page.select_option("#job-printer", "cartesian")
    page.click("#submit-form button[type=submit]")
    row = page.locator("#printer-cartesian tbody tr").first
    expect(row).to_have_attribute("data-state", "processing")
    job_id = int(row.get_attribute("id").removeprefix("job-"))
    page.wait_for_function(f"() => window.monitor.jobs.get({job_id}).progress > 0.05")
    expect(row.locator(".eta")).not_to_have_text("")
    page.screenshot(path=tmp_path / "running.png", full_page=True)
    set_override(page, server, 0.3)

    row.locator("button[data-op=pause]").click()
    expect(row).to_have_attribute("data-state", "stopped")
    expect(page.locator("#printer-cartesian .badge").first).to_have_text("stopped")
    # A frame from the hold itself (not one still on its way from before it) shows the machine at
    # rest, and the page's progress then agrees with the server's resource.
    page.wait_for_function(
        "() => { const f = window.monitor.live.figures; return f && f.state === 'stopped' && f.speed === 0; }"
    )
    with httpx.Client(base_url=server.url) as c:
        held_at = c.get(f"/jobs/{job_id}").json()["progress"]
    assert page.evaluate(f"() => window.monitor.jobs.get({job_id}).progress") == held_at < 1.0
    row.locator("button[data-op=resume]").click()
    expect(row).to_have_attribute("data-state", "processing")
    set_override(page, server, 1.5)
    expect(row).to_have_attribute("data-state", "completed", timeout=30_000)
    expect(row.locator(".pct")).to_have_text("100%")
    expect(page.locator("#printer-cartesian .badge").first).to_have_text("idle")

    # Every plot got the job's frames, the path view its preview, and the tool ended at the start.
    n_speed = points(page, "#plot-speed")
    assert n_speed > 100
    assert points(page, "#plot-override") == n_speed
    joint_plots = page.locator("#joint-plots .plot")
    expect(joint_plots).to_have_count(9)
    # The units come from the printer resource (the cartesian driver's joints are prismatic).
    expect(joint_plots.nth(0).locator(".u-title")).to_have_text("x position (mm)")
    expect(joint_plots.nth(1).locator(".u-title")).to_have_text("x speed (mm/s)")
    assert all(int(joint_plots.nth(i).get_attribute("data-points")) == n_speed for i in range(9))
    assert points(page, "#path") > 100
    live = page.evaluate(
        "() => ({s: window.monitor.live.s, position: window.monitor.live.position,"
        " length: window.monitor.live.path.length_d})"
    )
    assert live["s"] == pytest.approx(live["length"], abs=1e-3)
    assert live["position"] == pytest.approx([0.0, 0.0, 0.0], abs=1e-3)
    limiter = page.evaluate("() => Math.min(...window.monitor.live.override[2])")
    assert 0.0 <= limiter <= 1.0
    page.wait_for_timeout(100)  # the next animation frame has drawn the last state
    page.screenshot(path=tmp_path / "completed.png", full_page=True)
    page.select_option("#path-view", "iso")
    page.wait_for_function("() => window.monitor.live.proj.view.axes === null")
    page.locator("#path").screenshot(path=tmp_path / "path-iso.png")
    with httpx.Client(base_url=server.url) as c:
        c.put("/printers/cartesian/override", json={"feed": 1.0})


def test_gcode_is_converted_by_the_server_then_held_released_canceled(server, page, test_data, tmp_path):
    page.goto(server.url + "/")
    expect(page.locator("#conn")).to_have_text("live")
    page.set_input_files("#job-file", str(test_data / "gcode" / "51MeanderAve.ngc"))
    page.select_option("#job-printer", "cartesian")
    page.check("#job-hold")
    page.fill("#job-priority", "70")
    page.click("#submit-form button[type=submit]")
    row = page.locator("#printer-cartesian tbody tr[data-state=held]")
    expect(row).to_have_count(1, timeout=30_000)
    expect(row.locator("td").first).to_contain_text("51MeanderAve")
    expect(row.locator("td").nth(4)).to_have_text("70")
    job_id = int(row.get_attribute("id").removeprefix("job-"))
    # The spooler answers before the dry run: its report (130 s of motion, 10 to 30 s of dry run
    # with the suite's load) comes later in a job frame, and the ETA follows from it.
    page.wait_for_function(f"() => window.monitor.jobs.get({job_id}).report !== null", timeout=120_000)
    assert page.evaluate(f"() => window.monitor.jobs.get({job_id}).report.duration_s") > 60.0
    expect(row.locator(".eta")).to_contain_text("≈")
    expect(row.locator(".eta")).to_contain_text("min")
    row.locator("button[data-op=release]").click()
    mine = page.locator(f"#job-{job_id}")
    expect(mine).to_have_attribute("data-state", "processing")
    page.wait_for_function("() => window.monitor.live && window.monitor.live.path")
    mine.locator("button[data-op=cancel]").click()
    expect(mine).to_have_attribute("data-state", "canceled", timeout=20_000)
    assert points(page, "#path") > 1000
    page.screenshot(path=tmp_path / "gcode.png", full_page=True)


def test_the_token_is_entered_once(browser, tmp_path_factory):
    with LiveServer(
        tmp_path_factory.mktemp("monitor-auth"),
        ("cartesian",),
        workers=False,
        tokens={"op-secret": Role.OPERATOR, "view-secret": Role.VIEWER},
    ) as guarded:
        page = browser.new_page()
        page.goto(guarded.url + "/")
        expect(page.locator("#conn")).to_contain_text("no access")
        page.fill("#token", "view-secret")
        page.click("#token-form button")
        expect(page.locator("#conn")).to_have_text("live")
        # A viewer may watch but not change: the refusal is shown, not swallowed.
        page.click("#printer-cartesian button[data-op=pause-printer]")
        expect(page.locator("#toast")).to_contain_text("403")
        page.reload()
        expect(page.locator("#conn")).to_have_text("live")
        assert page.input_value("#token") == "view-secret"
        page.fill("#token", "op-secret")
        page.click("#token-form button")
        page.click("#printer-cartesian button[data-op=pause-printer]")
        expect(page.locator("#printer-cartesian .badge").first).to_have_text("stopped")
        page.close()


def test_the_history_shows_ended_jobs_after_a_reload_and_reruns_one(server, page, tmp_path):
    with httpx.Client(base_url=server.url, timeout=30.0) as c:
        done = c.post("/jobs", json=square_job() | {"name": "kept"}).json()
        dropped = c.post("/jobs", json=square_job() | {"name": "dropped", "hold": True}).json()
        c.post(f"/jobs/{dropped['id']}/cancel").raise_for_status()
        end = time.monotonic() + 120
        while c.get(f"/jobs/{done['id']}").json()["state"] != "completed":
            assert time.monotonic() < end, "the job did not complete"
            time.sleep(0.1)
    page.goto(server.url)  # a fresh page: the history comes from the server
    row = page.locator(f"#history-{done['id']}")
    expect(row.locator(".badge")).to_have_text("completed")
    expect(row.locator(".duration")).not_to_have_text("")
    expect(page.locator(f"#history-{dropped['id']} .badge")).to_have_text("canceled")
    report = json.loads(
        __import__("urllib.parse").parse.unquote(row.locator("a.report").get_attribute("href").split(",", 1)[1])
    )
    assert report["completed"] is True
    assert row.locator("a.document").get_attribute("href") == f"/jobs/{done['id']}/document"
    # The trace is the worker's record of the run: one row per step, ending where the job ended.
    assert row.locator("a.trace").get_attribute("href") == f"/jobs/{done['id']}/trace"
    expect(page.locator(f"#history-{dropped['id']} a.trace")).to_have_count(0)  # it never ran
    trace = httpx.get(server.url + row.locator("a.trace").get_attribute("href"))
    assert trace.status_code == 200 and trace.headers["content-type"].startswith("text/csv")
    lines = trace.text.splitlines()
    assert lines[0] == "t,s,speed,override,x,y,z,x_actual,y_actual,z_actual"
    rows = [[float(v) for v in line.split(",")] for line in lines[1:]]
    assert len(rows) == report["steps"]
    assert rows[0][0] == pytest.approx(0.001) and rows[-1][0] == pytest.approx(report["duration_s"], abs=1e-3)
    assert rows[-1][1] == pytest.approx(report["distance_mm"], abs=1e-2)
    assert rows[-1][4:7] == pytest.approx([0.0, 0.0, 0.0], abs=1e-3)
    assert max(r[4] for r in rows) == pytest.approx(40.0, abs=1e-3)  # the square's far side
    assert httpx.get(f"{server.url}/jobs/{dropped['id']}/trace").status_code == 404
    page.screenshot(path=str(tmp_path / "history.png"), full_page=True)
    page.locator("#history-panel").screenshot(path="/tmp/monitor-history.png")
    row.locator("button[data-rerun]").click()
    with httpx.Client(base_url=server.url) as c:
        end = time.monotonic() + 60
        while (rerun := max(c.get("/jobs").json(), key=lambda j: j["id"]))["id"] <= dropped["id"]:
            assert time.monotonic() < end, "no re-run was submitted"
            time.sleep(0.1)
        assert rerun["name"] == "kept"
        assert c.get(f"/jobs/{rerun['id']}/document").json() == c.get(f"/jobs/{done['id']}/document").json()


def test_docs_render_without_the_internet(server, page):
    outside: list[str] = []

    def only_local(route):
        if route.request.url.startswith(server.url):
            route.continue_()
        else:
            outside.append(route.request.url)
            route.abort()

    page.route("**/*", only_local)
    page.goto(f"{server.url}/docs")
    expect(page.locator(".opblock-summary-path", has_text="/validations").first).to_be_visible(timeout=30_000)
    assert outside == []


def test_a_faulted_job_offers_cancel_and_reset_and_the_live_panel_follows_the_working_printer(server, browser):
    # Its own page: the refused action below makes the browser log the 409 it gets.
    page = browser.new_page(viewport={"width": 1400, "height": 1100})
    page.goto(server.url)
    expect(page.locator("#conn")).to_have_text("live")
    # On the first printer, with the last job it ran if an earlier test of this module's server
    # ran one there (which earlier tests share this server depends on how xdist splits the module).
    expect(page.locator("#live-title")).to_have_text(re.compile(r"^cartesian(: job \d+ .*)?$"))
    with httpx.Client(base_url=server.url, timeout=30.0) as c:
        arm = {
            "name": "reach",
            "printer": "two-link",
            "feed": 20.0,
            "moves": [{"type": "line", "to": [400.0, 100.0, 0.0]}, {"type": "line", "to": [350.0, 50.0, 0.0]}],
        }
        job = c.post("/jobs", json=arm).json()
        # The two-link arm works, the cartesian printer does not: the live panel goes there.
        expect(page.locator("#live-title")).to_have_text(f"two-link: job {job['id']} reach", timeout=60_000)
        c.post("/printers/two-link/estop").raise_for_status()
        row = page.locator(f"#job-{job['id']}")
        expect(row.locator(".badge")).to_have_text("stopped", timeout=30_000)
        expect(row.locator("button[data-op=resume]")).to_have_count(0)
        # An action the server refuses leaves an error notice ...
        page.locator("#printer-two-link button[data-op=resume-printer]").click()
        expect(page.locator("#toast.error")).to_be_visible()
        # ... which the next action that succeeds takes down.
        row.locator("button[data-op=cancel-reset]").click()
        expect(page.locator("#toast")).to_have_text(f"job {job['id']} canceled, two-link reset")
        expect(page.locator("#toast.error")).to_have_count(0)
        assert c.get(f"/jobs/{job['id']}").json()["state"] == "canceled"
        expect(page.locator("#printer-two-link .badge").first).to_have_text("idle", timeout=30_000)


def test_limiter_events_are_one_line_per_job_with_the_real_slow_downs(browser, tmp_path_factory):
    from experiments import circle, with_limiter

    # The paper's rule on its 800 mm/s circle: the limiter cuts the feed to nothing some hundred
    # times. The machine gets to the circle's start from home by a slow line first.
    arc = circle().job.moves[0]
    arm = with_limiter(demo_printer("two-link"), mode="paper")
    doc = {
        "name": "circle",
        "printer": "two-link",
        "feed": 800.0,
        "moves": [{"type": "line", "to": list(arc.to), "feed": 100.0}, arc.model_dump(exclude_none=True)],
    }
    with LiveServer(tmp_path_factory.mktemp("monitor-limiter"), (arm,)) as s:
        page = browser.new_page(viewport={"width": 1400, "height": 1100})
        page.goto(s.url)
        expect(page.locator("#conn")).to_have_text("live")
        with httpx.Client(base_url=s.url, timeout=30.0) as c:
            job = c.post("/jobs", json=doc).json()
            wait_for(lambda: c.get(f"/jobs/{job['id']}").json()["state"] == "completed", 120.0, "the circle")
            pulses = c.get(f"/jobs/{job['id']}").json()["report"]["limiter"]["pulses"]
            seen = [h for h in c.get(f"/jobs/{job['id']}/history").json() if h["kind"] == "limiter"]
        assert pulses > 50 and len(seen) == pulses
        slow = sum(h["data"]["override"] < 0.95 for h in seen)
        line = page.locator(f"#limiter-{job['id']}")
        expect(line).to_have_attribute("data-count", str(pulses))
        expect(page.locator("#events li.limiter")).to_have_count(1)
        expect(line).to_have_attribute("data-slow", str(slow))
        low = min(seen, key=lambda h: h["data"]["override"])["data"]
        expect(line).to_contain_text(f"limiter engaged {pulses} ×, {slow} real slow-downs")
        expect(line).to_contain_text(f"lowest {round(100 * low['override'])} % at s = {low['s']:.1f} mm")
        # Numbers of two digits and more stay inside the list's box (an outside marker was clipped).
        inside = page.evaluate(
            """() => { const ol = document.querySelector('#events'), li = ol.firstElementChild;
                return getComputedStyle(li).listStylePosition === 'inside'
                    && li.getBoundingClientRect().left >= ol.getBoundingClientRect().left
                    && ol.scrollWidth <= ol.clientWidth; }"""
        )
        assert inside
        page.close()


RAPIDS = "G21 G90 G64 P0.01\nG0 X30 Y10 Z5\nG1 Z0 F1200\nG1 X60\nG1 Y40\nG0 Z10\nG0 X0 Y0\nG1 Z0 F1200\n"


def test_at_400_px_the_readout_follows_the_machine_and_rapids_are_drawn_apart(server, browser):
    page = browser.new_page(viewport={"width": 400, "height": 1400})
    page.goto(server.url)
    expect(page.locator("#conn")).to_have_text("live")
    with httpx.Client(base_url=server.url, timeout=30.0) as c:
        doc = c.post("/gcode", params={"printer": "cartesian", "name": "rapids"}, content=RAPIDS).json()["job"]
        job = c.post("/jobs", json=doc).json()
        expect(page.locator(f"#job-{job['id']}")).to_have_attribute("data-state", "completed", timeout=60_000)
        path = c.get(f"/jobs/{job['id']}/path").json()
        at_rest = c.get("/printers/cartesian").json()["position"]
    page.wait_for_function(f"() => window.monitor.live && window.monitor.live.job === {job['id']}")
    page.wait_for_function("() => window.monitor.live.drawn")
    page.wait_for_timeout(100)  # the next animation frame has drawn the last frame
    # The readout shows the last progress frame's position and joints: where the server says it is.
    last = page.evaluate("() => window.monitor.live.figures")
    xyz = [page.locator(f"#readout td[data-axis={a}]").inner_text() for a in "xyz"]
    assert xyz == [f"{v:.3f}" for v in last["position"]]
    assert [float(v) for v in xyz] == pytest.approx(at_rest, abs=1e-3)
    assert [float(v) for v in xyz] == pytest.approx([0.0, 0.0, 0.0], abs=1e-3)
    joints = page.locator("#readout td.q")
    expect(joints).to_have_count(3)
    assert [joints.nth(i).inner_text() for i in range(3)] == [f"{q:.3f}" for q in last["joints"]]
    expect(page.locator("#readout tbody.joints tr").first).to_contain_text("x (mm)")
    # Rapids and feed moves are drawn in styles of their own, the rapids where the route says.
    drawn = page.evaluate("() => window.monitor.live.drawn")
    kinds = {d["kind"] for d in drawn}
    assert kinds == {"rapid", "feed"}
    rapid = next(d for d in drawn if d["kind"] == "rapid")
    feed = next(d for d in drawn if d["kind"] == "feed")
    assert (rapid["color"], rapid["dash"]) != (feed["color"], feed["dash"]) and rapid["dash"]
    got = [[d["from"], d["to"]] for d in drawn if d["kind"] == "rapid"]
    assert len(got) == len(path["rapids"]) == 2
    for (a0, a1), (b0, b1) in zip(got, path["rapids"], strict=True):
        assert a0 == pytest.approx(b0, abs=0.5) and a1 == pytest.approx(b1, abs=0.5)
    # Nothing is wider than the screen.
    assert page.evaluate("() => document.documentElement.scrollWidth") <= 400
    assert page.evaluate("() => document.body.scrollWidth") <= 400
    page.screenshot(path="/tmp/monitor-400.png", full_page=True)
    page.close()
