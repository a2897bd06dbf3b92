"""A real mosquitto broker on a free loopback port, print servers that share it, and a watcher that
records every message of the fleet, for the fleet tests and benchmark."""

from __future__ import annotations

import getpass
import json
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion

from live import free_port
from live_server import OPERATOR_TOKEN, REPO, LiveServer

MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"  # Debian puts it in sbin
MOSQUITTO_PASSWD = shutil.which("mosquitto_passwd") or "/usr/bin/mosquitto_passwd"
BROKER_START_T = 10.0
POOL = "line"


class Mosquitto:
    """`mosquitto -c CONF` with a config written here: one loopback listener, no persistence (so
    a restart loses what was retained, and the servers must publish it again)."""

    def __init__(
        self,
        tmp: Path,
        users: dict[str, str] | None = None,
        acl: Path | None = None,
        tls: tuple[Path, Path] | None = None,
    ) -> None:
        """`users` (name -> password) and `acl`: no anonymous clients, that ACL file; `tls`: the
        listener's certificate and key (the URL is then mqtts://)."""
        self.port = free_port()
        self.url = f"{'mqtts' if tls else 'mqtt'}://127.0.0.1:{self.port}"
        self.conf = tmp / "mosquitto.conf"
        # Run as whoever runs the tests: as root mosquitto would switch to its own user, who may
        # not read the test's folder.
        conf = f"listener {self.port} 127.0.0.1\npersistence false\nuser {getpass.getuser()}\n"
        if users:
            passwords = tmp / "mosquitto.passwd"
            for n, (user, password) in enumerate(users.items()):
                subprocess.run(
                    [MOSQUITTO_PASSWD, *(["-c"] if n == 0 else []), "-b", str(passwords), user, password],
                    check=True,
                    capture_output=True,
                )
            conf += f"allow_anonymous false\npassword_file {passwords}\n"
        else:
            conf += "allow_anonymous true\n"
        if acl is not None:
            conf += f"acl_file {acl}\n"
        if tls is not None:
            conf += f"certfile {tls[0]}\nkeyfile {tls[1]}\n"
        self.conf.write_text(conf)
        self.log = tmp / "mosquitto.log"
        self.proc: subprocess.Popen | None = None

    def start(self) -> Mosquitto:
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)], stdout=log, stderr=subprocess.STDOUT)
        end = time.monotonic() + BROKER_START_T
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"mosquitto exited with {self.proc.returncode}:\n{self.log.read_text()}")
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=1.0).close()
                return self
            except OSError:
                if time.monotonic() > end:
                    raise RuntimeError(f"mosquitto did not listen within {BROKER_START_T} s") from None
                time.sleep(0.02)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)


def pool_printer(tmp: Path, pools: tuple[str, ...] = (POOL,)) -> Path:
    """The demo cartesian printer in `pools`."""
    path = tmp / f"cartesian-{'-'.join(pools)}.toml"
    text = (REPO / "printserver" / "demo_printers" / "cartesian.toml").read_text()
    path.write_text(text + f"\n[spool]\npools = {json.dumps(list(pools))}\n")
    return path


def site_server(
    tmp: Path,
    broker: Mosquitto,
    site: str,
    printers: list[Path],
    password: str | None = None,
    env: dict[str, str] | None = None,
) -> LiveServer:
    """A server of `site`; with `password`, it logs in to the broker as the user named like the site."""
    data = tmp / site
    data.mkdir()
    env = dict(env or {})
    if password is not None:
        env.update(PRINTSERVER_MQTT_USER=site, PRINTSERVER_MQTT_PASSWORD=password)
    return LiveServer(data, printer_files=printers, extra_args=("--mqtt", broker.url, "--site", site), extra_env=env)


def make_ca(tmp: Path) -> tuple[Path, Path, Path]:
    """(CA certificate, the broker's certificate for 127.0.0.1, its key), made by openssl."""
    ca, ca_key, cert, key, csr = (tmp / n for n in ("ca.pem", "ca.key", "broker.crt", "broker.key", "broker.csr"))
    ext = tmp / "san.cnf"
    ext.write_text("subjectAltName=IP:127.0.0.1\n")
    for args in (
        [
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            ca_key,
            "-out",
            ca,
            "-days",
            "2",
            "-subj",
            "/CN=partprinter test CA",
        ],
        ["req", "-newkey", "rsa:2048", "-nodes", "-keyout", key, "-out", csr, "-subj", "/CN=127.0.0.1"],
        [
            "x509",
            "-req",
            "-in",
            csr,
            "-CA",
            ca,
            "-CAkey",
            ca_key,
            "-CAcreateserial",
            "-out",
            cert,
            "-days",
            "2",
            "-extfile",
            ext,
        ],
    ):
        subprocess.run(["openssl", *map(str, args)], check=True, capture_output=True)
    return ca, cert, key


class Watcher:
    """A real MQTT client on `partprinter/#` (retained messages included, again after every
    reconnect); `wait` is woken by each message."""

    def __init__(
        self, broker: Mosquitto, filters: tuple[str, ...] = ("partprinter/#",), user: tuple[str, str] | None = None
    ) -> None:
        self.filters = filters
        self.subacks: list[list[Any]] = []  # the reason codes of each SUBACK, in order
        self.pubacks: dict[int, Any] = {}  # message id -> the broker's reason code
        self.messages: list[tuple[str, Any, bool]] = []
        self.retained: dict[str, Any] = {}  # topic -> the latest retained-topic payload
        self.cond = threading.Condition()
        self.connects = 0
        c = self.client = mqtt.Client(CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
        c.on_connect, c.on_message = self._on_connect, self._on_message
        c.on_subscribe, c.on_publish = self._on_subscribe, self._on_publish
        if user is not None:
            c.username_pw_set(*user)
        c.reconnect_delay_set(1, 1)
        c.connect("127.0.0.1", broker.port)
        c.loop_start()
        self.wait(lambda: self.connects, 10.0, "the watcher's connection")

    def _on_connect(self, client, userdata, flags, reason, properties) -> None:
        # Retain as published: a live message keeps its publisher's retain flag, so that `retained`
        # is what the broker retains, and a refusal sent unretained is told apart.
        opts = mqtt.SubscribeOptions(qos=1, retainAsPublished=True)
        client.subscribe([(f, opts) for f in self.filters])
        with self.cond:
            self.connects += 1
            self.cond.notify_all()

    def _on_subscribe(self, client, userdata, mid, reason_codes, properties) -> None:
        with self.cond:
            self.subacks.append(list(reason_codes))
            self.cond.notify_all()

    def _on_publish(self, client, userdata, mid, reason_code, properties) -> None:
        with self.cond:
            self.pubacks[mid] = reason_code
            self.cond.notify_all()

    def _on_message(self, client, userdata, msg) -> None:
        try:
            payload = json.loads(msg.payload)
        except ValueError:
            payload = msg.payload
        with self.cond:
            self.messages.append((msg.topic, payload, msg.retain))
            if msg.retain:
                self.retained[msg.topic] = payload
            self.cond.notify_all()

    def wait(self, pred: Callable[[], Any], timeout: float, what: str) -> Any:
        with self.cond:
            out = self.cond.wait_for(pred, timeout)
        if not out:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        return out

    def on(self, topic: str) -> list[Any]:
        with self.cond:
            return [p for t, p, _ in self.messages if t == topic]

    def publish(self, topic: str, obj: Any, properties=None, retain: bool = False) -> Any:
        """The broker's reason code of its PUBACK."""
        payload = obj if isinstance(obj, bytes) else json.dumps(obj)
        info = self.client.publish(topic, payload, qos=1, properties=properties, retain=retain)
        self.wait(lambda: info.mid in self.pubacks, 10.0, f"the PUBACK on {topic}")
        with self.cond:
            return self.pubacks.pop(info.mid)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def dispatch(key: str, job: dict, **extra: Any) -> dict:
    return {"key": key, "job": job, "token": OPERATOR_TOKEN, **extra}
