"""The fleet over a real mosquitto broker: two real `printserver serve --mqtt` processes (uvicorn,
worker processes) with different sites share one pool (issue 17); then a site through the
shipped ACL with passwords, and one over TLS with its own CA."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys

import httpx
import pytest
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from clients.fleet import BrokerUnreachable, FleetClient
from printserver.fleet.protocol import FleetError, FleetSettings

from fleet_live import POOL, Mosquitto, Watcher, dispatch, make_ca, pool_printer, site_server
from live import line_job, wait_for
from live_server import OPERATOR_TOKEN, REPO, LiveServer

ROOT = "partprinter/v1"
ENDED = {"completed", "canceled", "aborted"}
RUN_T = 120.0  # s: the bound of every wait for jobs to run


def job_topic(key: str) -> str:
    return f"{ROOT}/jobs/{key}"


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fleet")
    broker = Mosquitto(tmp).start()
    watcher = Watcher(broker)
    printer = pool_printer(tmp)
    servers = {}
    try:
        for site in ("alpha", "beta"):
            servers[site] = site_server(tmp, broker, site, [printer])
        for site in servers:
            watcher.wait(lambda s=site: watcher.retained.get(f"{ROOT}/{s}/online") is True, 30.0, f"{site} online")
        yield broker, watcher, servers, tmp
    finally:
        for s in servers.values():
            s.stop()
        watcher.close()
        broker.stop()


def claim(watcher: Watcher, key: str):
    p = watcher.retained.get(job_topic(key))
    return p if isinstance(p, dict) and "id" in p else None


def idle_status(watcher: Watcher, site: str) -> dict:
    """The site's printer's retained status once it is idle again: a job's end reaches the job's
    topic before the printer's next status does."""
    return watcher.wait(
        lambda: (st := watcher.retained.get(f"{ROOT}/{site}/cartesian/status")) and st["state"] == "idle" and st,
        30.0,
        f"{site}'s retained status to be idle",
    )


def spool_jobs(server) -> list[dict]:
    return httpx.get(f"{server.url}/jobs", timeout=10).json()


def test_twenty_jobs_to_one_pool_run_once_each_on_both_sites(fleet):
    broker, watcher, servers, _ = fleet
    keys = [f"twenty-{i}" for i in range(20)]
    for key in keys:
        watcher.publish(f"{ROOT}/dispatch/{POOL}", dispatch(key, line_job(key)))
    watcher.wait(
        lambda: all((c := claim(watcher, k)) and c["state"] in ENDED for k in keys),
        RUN_T,
        "the 20 retained job topics to end",
    )
    finals = {k: claim(watcher, k) for k in keys}
    assert {c["state"] for c in finals.values()} == {"completed"}, [
        c for c in finals.values() if c["state"] != "completed"
    ]
    assert {c["site"] for c in finals.values()} == {"alpha", "beta"}
    assert all(c["key"] == k and c["printer"] == "cartesian" for k, c in finals.items())
    # Exactly once: each key is one job of one spool, the one its topic names.
    stored = {
        site: {j["name"]: j for j in spool_jobs(s) if j["name"].startswith("twenty-")} for site, s in servers.items()
    }
    assert sorted(n for names in stored.values() for n in names) == sorted(keys)
    for key, c in finals.items():
        assert stored[c["site"]][key]["id"] == c["id"]
        assert stored[c["site"]][key]["state"] == "completed"
    # The printers' own topics carry the resources of the HTTP API, with site and pools.
    for site in servers:
        status = idle_status(watcher, site)
        assert status["site"] == site and status["pools"] == [POOL]
        watcher.wait(
            lambda s=site: (watcher.retained.get(f"{ROOT}/{s}/cartesian/job") or {}).get("state") == "completed",
            30.0,
            f"{site}'s printer job topic to show the last job completed",
        )


def test_a_busy_server_passes_a_job_on_to_a_free_printer(fleet):
    broker, watcher, servers, _ = fleet
    alpha = servers["alpha"]
    busy = httpx.post(
        f"{alpha.url}/jobs",
        json=line_job("busy", length_d=400.0, feed=100.0),
        headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"},
        timeout=30,
    ).json()
    try:
        watcher.wait(
            lambda: (watcher.retained.get(f"{ROOT}/alpha/cartesian/status") or {}).get("job") == busy["id"],
            30.0,
            "alpha's status to show its own job",
        )
        # The shared subscription alternates between the servers: without passing on, about every
        # other job would wait in alpha's queue.
        for i in range(4):
            watcher.wait(
                lambda: (watcher.retained.get(f"{ROOT}/beta/cartesian/status") or {}).get("state") == "idle",
                30.0,
                "beta to be free",
            )
            key = f"pass-{i}"
            watcher.publish(f"{ROOT}/dispatch/{POOL}", dispatch(key, line_job(key)))
            final = watcher.wait(lambda k=key: (c := claim(watcher, k)) and c["state"] in ENDED and c, RUN_T, key)
            assert final["site"] == "beta" and final["state"] == "completed", final
    finally:
        httpx.post(
            f"{alpha.url}/jobs/{busy['id']}/cancel", headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"}, timeout=30
        )
    wait_for(
        lambda: httpx.get(f"{alpha.url}/printers/cartesian", timeout=10).json()["state"] == "idle",
        60.0,
        "alpha to be idle again",
    )


def test_bad_payload_repeated_key_and_command_without_token_are_refused(fleet):
    broker, watcher, servers, _ = fleet
    # A job document without a feed: an error on its key's topic, nothing stored.
    watcher.publish(f"{ROOT}/dispatch/{POOL}", dispatch("bad-doc", {"name": "bad-doc", "moves": []}))
    err = watcher.wait(lambda: watcher.retained.get(job_topic("bad-doc")), 30.0, "the bad payload's error")
    assert "feed" in err["error"] and "id" not in err
    watcher.publish(f"{ROOT}/dispatch/{POOL}", {"key": "bad-field", "job": line_job("bad-field"), "colour": 3})
    err = watcher.wait(lambda: watcher.retained.get(job_topic("bad-field")), 30.0, "the unknown field's error")
    assert "colour" in err["error"]
    watcher.publish(f"{ROOT}/dispatch/{POOL}", dispatch("bad-token", line_job("bad-token"), token="guess"))
    err = watcher.wait(lambda: watcher.retained.get(job_topic("bad-token")), 30.0, "the bad token's error")
    assert "token" in err["error"]
    # A repeated key: the second dispatch is refused (not retained) and the first job stays the only one.
    watcher.publish(f"{ROOT}/dispatch/{POOL}", dispatch("twice", line_job("twice-1")))
    first = watcher.wait(lambda: claim(watcher, "twice"), 30.0, "the first claim of key twice")
    watcher.publish(f"{ROOT}/dispatch/{POOL}", dispatch("twice", line_job("twice-2")))
    refusal = watcher.wait(
        lambda: next((p for p in watcher.on(job_topic("twice")) if p.get("repeated")), None),
        30.0,
        "the repeated key's refusal",
    )
    assert "taken already" in refusal["error"]
    assert claim(watcher, "twice")["id"] == first["id"] and claim(watcher, "twice")["site"] == first["site"]
    names = [j["name"] for s in servers.values() for j in spool_jobs(s)]
    assert names.count("twice-1") == 1 and "twice-2" not in names
    assert not {"bad-doc", "bad-field", "bad-token"} & set(names)
    # Commands: without a token refused and nothing changes; with the operator's token done.
    cmd = f"{ROOT}/alpha/cartesian/cmd"
    replies = f"test/replies/{os.getpid()}"
    watcher.client.subscribe(replies, qos=1)

    def command(body: dict) -> dict:
        props = Properties(PacketTypes.PUBLISH)
        props.ResponseTopic = replies
        before = len(watcher.on(replies))
        watcher.publish(cmd, body, properties=props)
        watcher.wait(lambda: len(watcher.on(replies)) > before, 30.0, f"the reply to {body}")
        return watcher.on(replies)[before]

    alpha = servers["alpha"]
    for body in ({"command": "pause-printer"}, {"command": "estop", "token": "guess"}):
        refused = command(body)
        assert refused["ok"] is False and refused["status"] == 401 and "token" in refused["error"]
        assert httpx.get(f"{alpha.url}/printers/cartesian", timeout=10).json()["state"] == "idle"
    refused = command({"command": "override", "token": OPERATOR_TOKEN, "feed": 7})
    assert refused["ok"] is False and refused["status"] == 422 and "feed" in refused["error"]
    done = command({"command": "pause-printer", "token": OPERATOR_TOKEN})
    assert done["ok"] is True and done["result"]["state"] == "stopped"
    assert httpx.get(f"{alpha.url}/printers/cartesian", timeout=10).json()["state"] == "stopped"
    done = command({"command": "resume-printer", "token": OPERATOR_TOKEN})
    assert done["ok"] is True and done["result"]["state"] == "idle"
    assert alpha.log.read_text().count("refused (401)") == 2  # the refusals are logged


def test_a_dispatch_whose_document_key_names_a_stored_job_leaves_that_job_alone(fleet):
    """The document's own idempotency key (4.3) names a job an HTTP client queued held: the
    dispatch is refused on its key's topic, and that job is neither claimed, released nor canceled."""
    broker, watcher, servers, _ = fleet
    doc = line_job("keyed-by-http", key="http-key-1")
    body = json.dumps(doc, separators=(",", ":"))  # as the fleet stores a dispatched document
    held = {
        site: httpx.post(
            f"{s.url}/jobs",
            params={"hold": "true"},
            content=body,
            headers={"Authorization": f"Bearer {OPERATOR_TOKEN}", "Content-Type": "application/json"},
            timeout=60,
        )
        for site, s in servers.items()
    }
    assert all(r.status_code == 201 for r in held.values()), {k: r.text for k, r in held.items()}
    watcher.publish(f"{ROOT}/dispatch/{POOL}", dispatch("doc-key", doc))
    err = watcher.wait(lambda: watcher.retained.get(job_topic("doc-key")), 30.0, "the dispatch's refusal")
    assert "id" not in err and err["where"] == "key" and err["job"] == held[err["site"]].json()["id"], err
    for site, s in servers.items():
        jobs = [j for j in spool_jobs(s) if j["name"] == "keyed-by-http"]
        assert [(j["id"], j["state"]) for j in jobs] == [(held[site].json()["id"], "held")]


def test_a_dispatched_gcode_program_is_converted_at_the_door(fleet):
    broker, watcher, servers, _ = fleet
    program = "G21 G90 F600\nG1 X10 Y0\nG1 X0 Y0\n"
    watcher.publish(
        f"{ROOT}/dispatch/{POOL}", {"key": "gc-ok", "gcode": program, "name": "gc-ok", "token": OPERATOR_TOKEN}
    )
    final = watcher.wait(lambda: (c := claim(watcher, "gc-ok")) and c["state"] in ENDED and c, RUN_T, "gc-ok")
    assert final["state"] == "completed" and final["name"] == "gc-ok", final
    document = httpx.get(f"{servers[final['site']].url}/jobs/{final['id']}/document", timeout=10).json()
    assert [m["to"][0] for m in document["moves"] if m["type"] == "line"][-2:] == [10.0, 0.0]
    watcher.publish(
        f"{ROOT}/dispatch/{POOL}",
        {"key": "gc-bad", "gcode": "G21 G90\nG1 X10 Y10\n", "name": "gc-bad", "token": OPERATOR_TOKEN},
    )
    err = watcher.wait(lambda: watcher.retained.get(job_topic("gc-bad")), 30.0, "the bad program's error")
    assert "id" not in err and err["error"].startswith("line 2"), err


def test_printctl_over_the_broker(fleet):
    broker, watcher, servers, tmp = fleet
    env = {**os.environ, "PYTHONPATH": str(REPO), "PRINTSERVER_TOKEN": OPERATOR_TOKEN}
    out = subprocess.run(
        [sys.executable, "-m", "clients.printctl", "--broker", broker.url, "fleet", "--json"],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    sites = json.loads(out.stdout.splitlines()[-1])
    assert {s: v["online"] for s, v in sites.items() if s in servers} == {"alpha": True, "beta": True}
    assert sites["alpha"]["printers"]["cartesian"]["status"]["name"] == "cartesian"
    program = tmp / "part.ngc"
    program.write_text("G21 G90\nG1 X20 F6000\nG1 X0\nM2\n")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "clients.printctl",
            "--broker",
            broker.url,
            "submit",
            str(program),
            "--pool",
            POOL,
            "--wait",
            "--json",
            "--key",
            "printctl-ngc",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    final = json.loads(out.stdout.splitlines()[-1])
    assert final["state"] == "completed" and final["key"] == "printctl-ngc" and final["name"] == "part"
    # The same key again: the job it was given, nothing queued.
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "clients.printctl",
            "--broker",
            broker.url,
            "submit",
            str(program),
            "--pool",
            POOL,
            "--json",
            "--key",
            "printctl-ngc",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert out.returncode == 0 and json.loads(out.stdout.splitlines()[-1])["id"] == final["id"]
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "clients.printctl",
            "--broker",
            broker.url,
            "submit",
            str(program),
            "--pool",
            "nobody",
            "--claim-timeout",
            "0.5",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert out.returncode == 4 and "unclaimed" in out.stderr


def test_broker_restart_while_a_job_runs(fleet):
    broker, watcher, servers, _ = fleet
    connects = watcher.connects
    watcher.publish(f"{ROOT}/dispatch/{POOL}", dispatch("restart", line_job("restart", length_d=400.0, feed=100.0)))
    running = watcher.wait(
        lambda: (c := claim(watcher, "restart")) and c["state"] == "processing" and c, RUN_T, "the long job to run"
    )
    server = servers[running["site"]]
    broker.stop()
    # While the broker is away the job goes on.
    broker.start()
    watcher.wait(lambda: watcher.connects > connects, 30.0, "the watcher's reconnect")
    final = watcher.wait(
        lambda: (c := claim(watcher, "restart")) and c["state"] in ENDED and c,
        RUN_T,
        "the job's end on its topic after the restart",
    )
    assert final["state"] == "completed", final
    assert httpx.get(f"{server.url}/jobs/{final['id']}", timeout=10).json()["state"] == "completed"
    # Retained state is current again: both sites online, their printers' status as over HTTP.
    for site, s in servers.items():
        watcher.wait(lambda s=site: watcher.retained.get(f"{ROOT}/{s}/online") is True, 30.0, f"{site} online")
        status = idle_status(watcher, site)
        view = httpx.get(f"{s.url}/printers/cartesian", timeout=10).json()
        assert view["state"] == "idle" and status["position"] == view["position"]


def test_server_killed_mid_dispatch(fleet):
    broker, watcher, servers, tmp = fleet
    victim = site_server(tmp, broker, "gamma", [pool_printer(tmp)])
    try:
        watcher.wait(lambda: watcher.retained.get(f"{ROOT}/gamma/online") is True, 30.0, "gamma online")
        keys = [f"kill-{i}" for i in range(20)]
        jobs = {k: line_job(k) for k in keys}
        for key in keys:
            watcher.publish(f"{ROOT}/dispatch/{POOL}", dispatch(key, jobs[key]))
        watcher.wait(
            lambda: any((c := claim(watcher, k)) and c["site"] == "gamma" for k in keys), 30.0, "gamma to take a job"
        )
        unclaimed = [k for k in keys if claim(watcher, k) is None]
        victim.proc.send_signal(signal.SIGKILL)
        victim.proc.wait(10)
        watcher.wait(lambda: watcher.retained.get(f"{ROOT}/gamma/online") is False, 10.0, "gamma's last will")
        # The sender's part: every key is sent again until some server has it (a repeat is harmless).
        with FleetClient(broker.url) as f:
            claims = {k: f.submit(POOL, job=jobs[k], key=k, token=OPERATOR_TOKEN, claim_timeout=10.0) for k in keys}
    finally:
        victim.stop()
    survivors = {c["key"] for c in claims.values() if c["site"] != "gamma"}
    watcher.wait(
        lambda: all((c := claim(watcher, k)) and c["state"] in ENDED for k in survivors), RUN_T, "the survivors' jobs"
    )
    rows = {site: [(j["name"], j["state"], j["started_at"]) for j in spool_jobs(s)] for site, s in servers.items()}
    with sqlite3.connect(tmp / "gamma" / "spool" / "spool.db") as db:
        rows["gamma"] = list(db.execute("SELECT name, state, started_at FROM jobs"))
    # A retry that overtook a slow first server makes a second copy: the later claim cancels it
    # before it starts. Every other copy is the one job of its key.
    copies = [(n, state, started) for r in rows.values() for n, state, started in r if n.startswith("kill-")]
    kept = sorted(n for n, state, started in copies if not (state == "canceled" and started is None))
    assert kept == sorted(keys), copies  # none lost, none run twice
    for key, c in claims.items():
        assert key in [n for n, *_ in rows[c["site"]]]
        if c["site"] != "gamma":
            assert claim(watcher, key)["state"] == "completed", claim(watcher, key)
    assert any(c["site"] == "gamma" for c in claims.values())
    assert unclaimed  # it was killed while dispatches were still going round


def test_the_first_claim_of_a_key_keeps_it(fleet):
    broker, watcher, servers, tmp = fleet
    watcher.publish(f"{ROOT}/dispatch/{POOL}", dispatch("first", line_job("first")))
    mine = watcher.wait(lambda: (c := claim(watcher, "first")) and c["state"] in ENDED and c, RUN_T, "key first")
    # Another site's claim lands on the topic later: the owner puts its own back.
    watcher.publish(job_topic("first"), {**mine, "site": "zeta", "id": 999}, retain=True)
    watcher.wait(
        lambda: (
            any(p.get("site") == "zeta" for p in watcher.on(job_topic("first")))
            and claim(watcher, "first")["site"] == mine["site"]
        ),
        30.0,
        "the owner's claim back",
    )
    assert claim(watcher, "first") == mine
    # A server that comes back holding a key whose topic names another site cancels its copy.
    data = tmp / "delta"
    data.mkdir()
    args = {
        "printer_files": [pool_printer(tmp, pools=("solo",))],
        "extra_args": ("--mqtt", broker.url, "--site", "delta"),
    }
    delta = LiveServer(data, **args)
    try:
        watcher.publish(f"{ROOT}/dispatch/solo", dispatch("solo-1", line_job("solo-1"), hold=True))
        held = watcher.wait(lambda: claim(watcher, "solo-1"), 30.0, "delta's claim")
        assert (held["site"], held["state"]) == ("delta", "held")
        delta.stop()
        watcher.publish(job_topic("solo-1"), {**held, "site": "zeta", "id": 7}, retain=True)
        delta = LiveServer(data, **args)
        job = wait_for(
            lambda: (j := httpx.get(f"{delta.url}/jobs/{held['id']}", timeout=10).json())["state"] == "canceled" and j,
            60.0,
            "delta to cancel its copy",
        )
        assert job["state_reason"] == "canceled by the operator"
    finally:
        delta.stop()


def test_fleet_settings_from_the_command_line():
    s = FleetSettings.from_cli(
        "mqtts://broker.example:8884", "hall-2", {"PRINTSERVER_MQTT_USER": "u", "PRINTSERVER_MQTT_PASSWORD": "p"}
    )
    assert (s.host, s.port, s.tls, s.site, s.username, s.password) == ("broker.example", 8884, True, "hall-2", "u", "p")
    assert FleetSettings.from_cli("mqtt://h", "a", {}).port == 1883
    for url, site, why in (
        ("http://h", "a", "mqtt://"),
        ("mqtt://h:99999", "a", "port"),
        ("mqtt://h", "a/b", "--site"),
        ("mqtt://h/x", "a", "path"),
        ("mqtt://h", "jobs", "jobs"),
    ):
        with pytest.raises(FleetError, match=why):
            FleetSettings.from_cli(url, site, {})
    with pytest.raises(FleetError, match="PRINTSERVER_MQTT_CA"):
        FleetSettings.from_cli("mqtts://h", "a", {"PRINTSERVER_MQTT_CA": "/no/such/ca.pem"})


def test_serve_refuses_a_bad_broker_url(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "printserver.cli", "serve", "--mqtt", "tcp://x", "--data", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert out.returncode == 2 and "mqtt://HOST" in out.stderr


def test_the_documented_acl(tmp_path):
    """docker/mosquitto/acl, as shipped: a site's server, a sender and a dashboard each do their
    part, and nobody but the servers reads the payloads that carry tokens."""
    users = {"hall-1": "pw-hall", "mes": "pw-mes", "dashboard": "pw-dash"}
    broker = Mosquitto(tmp_path, users=users, acl=REPO / "docker" / "mosquitto" / "acl").start()
    server = None
    watchers = []
    try:
        server = site_server(tmp_path, broker, "hall-1", [pool_printer(tmp_path)], password=users["hall-1"])
        mes = Watcher(broker, filters=(f"{ROOT}/replies/mes/#", f"{ROOT}/+/online"), user=("mes", users["mes"]))
        watchers.append(mes)
        mes.wait(lambda: mes.retained.get(f"{ROOT}/hall-1/online") is True, 30.0, "hall-1 online")
        allowed = (f"{ROOT}/+/+/status", f"{ROOT}/jobs/#")
        secret = (f"{ROOT}/+/+/cmd", f"{ROOT}/dispatch/#", f"{ROOT}/replies/mes/#")
        dash = Watcher(broker, filters=allowed + secret, user=("dashboard", users["dashboard"]))
        watchers.append(dash)
        with FleetClient(broker.url, username="mes", password=users["mes"]) as f:
            claimed = f.submit(POOL, job=line_job("acl-1"), key="acl-1", token=OPERATOR_TOKEN)
            assert f.follow("acl-1", timeout=RUN_T)["state"] == "completed"
            assert f.snapshot()["hall-1"]["printers"]["cartesian"]["status"]["site"] == "hall-1"
        assert claimed["site"] == "hall-1"
        props = Properties(PacketTypes.PUBLISH)
        props.ResponseTopic = f"{ROOT}/replies/mes/1"
        mes.publish(
            f"{ROOT}/hall-1/cartesian/cmd",
            {"command": "override", "feed": 0.5, "token": OPERATOR_TOKEN},
            properties=props,
        )
        reply = mes.wait(lambda: next(iter(mes.on(f"{ROOT}/replies/mes/1")), None), 30.0, "the command's reply")
        assert reply["ok"] is True and reply["result"]["override"]["operator"] == 0.5
        # What the dashboard reads came from the server after the dispatch and the command had
        # passed the broker: had it been let read those, it would have them by now.
        dash.wait(
            lambda: (dash.retained.get(f"{ROOT}/hall-1/cartesian/status") or {}).get("override") == {"operator": 0.5},
            30.0,
            "the status the dashboard reads",
        )
        assert (dash.retained.get(job_topic("acl-1")) or {}).get("state") == "completed"
        assert not [t for t, *_ in dash.messages if t.endswith("/cmd") or "/dispatch/" in t or "/replies/" in t]
        # It may not send jobs either: the broker says so in its PUBACK.
        assert dash.publish(f"{ROOT}/dispatch/{POOL}", dispatch("acl-2", line_job("acl-2"))).is_failure
    finally:
        for w in watchers:
            w.close()
        if server is not None:
            server.stop()
        broker.stop()


def test_tls_with_the_sites_own_ca(tmp_path):
    ca, cert, key = make_ca(tmp_path)
    broker = Mosquitto(tmp_path, tls=(cert, key)).start()
    server = None
    try:
        server = site_server(
            tmp_path, broker, "tls-site", [pool_printer(tmp_path)], env={"PRINTSERVER_MQTT_CA": str(ca)}
        )
        with FleetClient(broker.url, ca_file=str(ca)) as f:
            claimed = f.submit(POOL, job=line_job("tls-1"), key="tls-1", token=OPERATOR_TOKEN, claim_timeout=30.0)
            assert claimed["site"] == "tls-site"
            assert f.follow("tls-1", timeout=RUN_T)["state"] == "completed"
            assert f.snapshot()["tls-site"]["online"] is True
        # Without the site's CA the broker's certificate is not trusted.
        with pytest.raises(BrokerUnreachable, match="certificate"):
            FleetClient(broker.url)
    finally:
        if server is not None:
            server.stop()
        broker.stop()
