"""The fleet over an MQTT broker, from the client's side: every printer of every site, and jobs sent
to a pool (the server's side and the topics: printserver/fleet; contract: "Fleet over MQTT").

    from clients.fleet import FleetClient
    with FleetClient("mqtt://broker:1883") as f:
        for site in f.snapshot().values(): ...
        job = f.submit("5axis", gcode=open("part.ngc").read(), name="part", token="SECRET")
        final = f.follow(job["key"], on_update=print)

The topic names are written here again, not imported: the client speaks the wire contract only
and imports nothing of the server (as `clients.client.JobState`).

Delivery: a dispatch that no server claims within `claim_timeout` is published again with the
same key (a server that died holding it unacknowledged lost it: mosquitto does not pass it on);
the key keeps a repeat from being queued twice. After `tries` the job is reported `Unclaimed`.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from typing import Any
from urllib.parse import unquote, urlsplit

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion

from clients.client import Job

ROOT = "partprinter/v1"
DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}
CLAIM_TIMEOUT_T = 10.0
TRIES = 3
CONNECT_TIMEOUT_T = 10.0
_SYNCED = object()  # in the inbox: every retained message of the filters before it is in


class BrokerUnreachable(Exception):
    """The broker cannot be reached or refused us; the message says which."""


class DispatchRefused(Exception):
    """A server refused the dispatched job: `error` is its message on `jobs/<key>`."""

    def __init__(self, message: Mapping[str, Any]) -> None:
        super().__init__(f"site {message.get('site')}: {message.get('error')}")
        self.message = dict(message)


class Unclaimed(Exception):
    """No server with a printer of the pool took the job in time."""


class FleetClient:
    def __init__(
        self,
        url: str,
        *,
        username: str | None = None,
        password: str | None = None,
        ca_file: str | None = None,
        connect_timeout: float = CONNECT_TIMEOUT_T,
        environ: Mapping[str, str] = os.environ,
    ) -> None:
        parts = urlsplit(url)
        if parts.scheme not in DEFAULT_PORTS or not parts.hostname:
            raise ValueError(f"broker {url!r}: give mqtt://HOST[:PORT] or mqtts://HOST[:PORT]")
        self.url = url
        self._inbox: queue.Queue = queue.Queue()
        self._connected = threading.Event()
        self._refused: str | None = None
        c = self._c = mqtt.Client(CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
        username = (
            username or environ.get("PRINTSERVER_MQTT_USER") or (unquote(parts.username) if parts.username else None)
        )
        password = (
            password
            or environ.get("PRINTSERVER_MQTT_PASSWORD")
            or (unquote(parts.password) if parts.password else None)
        )
        if username:
            c.username_pw_set(username, password)
        if parts.scheme == "mqtts":
            c.tls_set(ca_certs=ca_file or environ.get("PRINTSERVER_MQTT_CA") or None)
        c.on_connect, c.on_message, c.on_subscribe = self._on_connect, self._on_message, self._on_subscribe
        self._sync_mids: set[int] = set()
        self._sync_lock = threading.Lock()  # a SUBACK may come back before subscribe() has
        try:
            c.connect(parts.hostname, parts.port or DEFAULT_PORTS[parts.scheme], keepalive=30)
        except (OSError, ValueError) as e:  # ssl.SSLError is an OSError
            raise BrokerUnreachable(f"broker {url}: {e}") from None
        c.loop_start()
        if not self._connected.wait(connect_timeout) or self._refused:
            self.close()
            raise BrokerUnreachable(f"broker {url}: {self._refused or f'no answer within {connect_timeout:g} s'}")

    def close(self) -> None:
        self._c.disconnect()
        self._c.loop_stop()

    def __enter__(self) -> FleetClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- paho's thread ----------------------------------------------------------------------------

    def _on_connect(self, client, userdata, flags, reason, properties) -> None:
        if reason.is_failure:
            self._refused = f"refused the connection: {reason}"
        self._connected.set()

    def _on_message(self, client, userdata, msg) -> None:
        try:
            payload = json.loads(msg.payload)
        except ValueError:
            return
        self._inbox.put((msg.topic, payload, msg.retain))

    def _on_subscribe(self, client, userdata, mid, reason_codes, properties) -> None:
        with self._sync_lock:
            synced = mid in self._sync_mids
        if synced:
            self._inbox.put(_SYNCED)

    def _subscribe(self, *filters: str) -> None:
        """Subscribe, then wait until the broker has sent what it retains for them: a second
        SUBACK comes after the retained messages of the first subscription (QoS 0: none wait)."""
        self._c.subscribe([(f, 0) for f in filters])
        # Under jobs/, where a sender may read (docker/mosquitto/acl); two levels: never a key.
        with self._sync_lock:
            _, mid = self._c.subscribe(f"{ROOT}/jobs/{uuid.uuid4().hex}/sync", 0)
            self._sync_mids.add(mid)

    def _next(self, deadline: float | None) -> Any:
        try:
            return self._inbox.get(timeout=None if deadline is None else max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            return None

    # --- the fleet --------------------------------------------------------------------------------

    def snapshot(self) -> dict[str, dict[str, Any]]:
        """site -> {"online": bool | None, "printers": {name: {"status": ..., "job": ...}}}, from what
        the broker retains."""
        self._subscribe(f"{ROOT}/+/online", f"{ROOT}/+/+/status", f"{ROOT}/+/+/job")
        sites: dict[str, dict[str, Any]] = {}
        deadline = time.monotonic() + CONNECT_TIMEOUT_T
        while (item := self._next(deadline)) is not _SYNCED:
            if item is None:
                raise BrokerUnreachable(f"broker {self.url}: it did not answer a subscription")
            topic, payload, _ = item
            levels = topic.split("/")[2:]
            if levels[0] in ("jobs", "dispatch", "replies"):
                continue
            site = sites.setdefault(levels[0], {"online": None, "printers": {}})
            if levels[1:] == ["online"]:
                site["online"] = payload is True
            elif len(levels) == 3:
                site["printers"].setdefault(levels[1], {"status": None, "job": None})[levels[2]] = payload
        return sites

    def submit(
        self,
        pool: str,
        *,
        job: Mapping[str, Any] | None = None,
        gcode: str | None = None,
        name: str | None = None,
        key: str | None = None,
        token: str | None = None,
        priority: int | None = None,
        hold: bool | None = None,
        claim_timeout: float = CLAIM_TIMEOUT_T,
        tries: int = TRIES,
    ) -> dict[str, Any]:
        """Dispatch a job to `pool`; the job resource (with "site" and "key") once a server has
        taken it. A key already taken returns that job: submitting again is safe."""
        key = key or uuid.uuid4().hex
        topic = f"{ROOT}/jobs/{key}"
        self._subscribe(topic)
        while (item := self._next(time.monotonic() + CONNECT_TIMEOUT_T)) is not _SYNCED:
            if item is None:
                raise BrokerUnreachable(f"broker {self.url}: it did not answer a subscription")
            if item[0] == topic and "id" in item[1]:
                return item[1]  # taken before: this is a repeat
        body: dict[str, Any] = {
            "key": key,
            "job": job,
            "gcode": gcode,
            "name": name,
            "token": token,
            "priority": priority,
            "hold": hold,
        }
        payload = json.dumps({k: v for k, v in body.items() if v is not None})
        claimed: dict[str, Any] | None = None
        for _ in range(tries):
            self._c.publish(f"{ROOT}/dispatch/{pool}", payload, qos=1).wait_for_publish(claim_timeout)
            deadline = time.monotonic() + claim_timeout
            while (item := self._next(deadline)) is not None:
                if item is _SYNCED or item[0] != topic:
                    continue
                message = item[1]
                if "error" in message and claimed is None:
                    raise DispatchRefused(message)
                if "id" in message:
                    # A server claims a job held, and releases it once its claim proved first.
                    claimed = message
                    if hold or message.get("state") != "held":
                        return message
            if claimed is not None:
                return claimed
        raise Unclaimed(
            f"no server with a printer in pool {pool!r} took job key {key} within {claim_timeout:g} s ({tries} tries)"
        )

    def follow(
        self, key: str, *, on_update: Callable[[dict[str, Any]], None] | None = None, timeout: float | None = None
    ) -> dict[str, Any]:
        """The job of `key` until it has finished (ended, or stopped by a limit or a fault), from
        its retained topic; each update is handed to `on_update`."""
        topic = f"{ROOT}/jobs/{key}"
        self._subscribe(topic)
        deadline = None if timeout is None else time.monotonic() + timeout
        last: dict[str, Any] | None = None
        while True:
            item = self._next(deadline)
            if item is None:
                raise TimeoutError(f"job key {key}: not finished within {timeout:g} s")
            if item is _SYNCED or item[0] != topic or "id" not in item[1]:
                continue
            last = item[1]
            if on_update is not None:
                on_update(last)
            if Job.from_json(last).finished:
                return last
