"""One print server's side of the fleet: its status out to the broker, dispatched jobs and commands in.

Client library: paho-mqtt 2.x. It acknowledges a message when told to (`manual_ack`), so a
dispatched job is acknowledged only once the spooler has committed it; its network thread and
its reconnect loop sit beside the spooler's own threads, whose operations block (a submission
plans the job). aiomqtt wraps the same library in asyncio without the manual acknowledgement.

Threads: paho's network thread reads the broker and hands work on at once (it must keep up with
keep-alives); dispatched jobs are taken one after the other on the `fleet-dispatch` thread (so a
key is checked and stored before the next message is looked at), commands on `fleet-cmd` (an
emergency stop never waits behind a job being planned). Status goes out from the server's event
loop: the spooler's live frames are read from its broker exactly as the websocket reads them.

Exactly once: mosquitto drops a QoS 1 message whose shared-subscription receiver disconnects
before acknowledging it (it does not hand it to another member, eclipse-mosquitto issue 2662),
so a sender that sees no claim on `jobs/<key>` within its timeout publishes again with the same
key (printctl does), and the key makes the second copy harmless. Two copies of one key that reach
two servers at once are settled by the order of their claims on `jobs/<key>`, which every server
sees the same: the first claim keeps the job, a later one cancels its copy. Jobs are stored held
and released only once that order is known, so a losing copy never starts.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import queue
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from pydantic import BaseModel, ValidationError

from printserver.api.auth import AuthError, Role, require_operator
from printserver.broker import PrinterChanged
from printserver.config import PrinterConfig
from printserver.contract import ACTIVE_STATES, EventFrame, JobFrame, JobState, ProgressFrame
from printserver.errors import Conflict, NotFound, SpoolError
from printserver.fleet import protocol as fp
from printserver.fleet.ledger import Ledger
from printserver.spooler import Spooler

log = logging.getLogger("printserver.fleet")

STATUS_PERIOD_T = 0.2  # s: a printer's status goes out at most 5 times a second
STATUS_POLL_T = 1.0  # s: looked at without a frame too (a worker's start sends none)
KEEPALIVE_T = 5  # s: the broker publishes the last will within 1.5 keep-alives of silence
RECONNECT_MIN_T, RECONNECT_MAX_T = 0.25, 4.0
REPUBLISH_T = 24 * 3600.0  # s: after a reconnect, ended dispatched jobs this recent are published again
REMEMBERED_JOBS = 10_000  # job resources kept from the frames, newest first
STOP_PUBLISH_T = 2.0  # s a clean shutdown waits for `online: false` to reach the broker
MAX_HOPS = 3  # times a dispatch is passed on towards a free printer before it queues
FORWARD_T = 2.0  # s the broker has to take a passed-on dispatch, else it queues here
ECHO_T = 5.0  # s a new claim may take to come back from the broker
MAX_QUEUED = 1000  # messages paho holds for a slow broker before it refuses more


class FleetNode:
    """Started and stopped by the app's lifespan, on the server's event loop."""

    def __init__(
        self,
        settings: fp.FleetSettings,
        spooler: Spooler,
        printers: list[PrinterConfig],
        tokens: Mapping[str, Role],
        data_dir: Path,
        *,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.settings, self.spooler, self.tokens = settings, spooler, tokens
        self.site = settings.site
        self._clock = clock
        self.ledger = Ledger(Path(data_dir) / "fleet.db")
        self._key_of: dict[int, str] = self.ledger.keys()  # job id -> dispatch key
        self._job_of: dict[str, int] = {k: i for i, k in self._key_of.items()}
        self._claims: dict[str, str] = {}  # key -> the site whose claim came first
        self._lost: set[str] = set()
        self._echoes: dict[str, threading.Event] = {}  # key -> set when our claim comes back
        self._pools: dict[str, list[str]] = {}
        self._pools_of: dict[str, list[str]] = {}
        for cfg in printers:
            self._pools_of[cfg.name] = list(cfg.spool.pools)
            for pool in cfg.spool.pools:
                self._pools.setdefault(pool, []).append(cfg.name)
        self._jobs: OrderedDict[int, dict[str, Any]] = OrderedDict()  # resources from the frames
        self._current: dict[str, dict[str, Any] | None] = {}  # printer -> its job resource
        self._published: dict[str, bytes] = {}  # retained topic -> payload
        self._fleet_status: dict[tuple[str, str], dict[str, Any]] = {}  # (site, printer) -> status
        self._online: dict[str, bool] = {}  # site -> its online flag
        self._wakes: dict[str, asyncio.Event] = {}
        self._tasks: list[asyncio.Task] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._frames: asyncio.Queue | None = None
        self._generation = 0  # connections so far: an acknowledgement belongs to one
        self.connected = threading.Event()
        self._threads: list[threading.Thread] = []
        self._dispatches: queue.SimpleQueue = queue.SimpleQueue()
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._client = self._make_client()

    # --- lifecycle ------------------------------------------------------------------------------

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        await asyncio.to_thread(self._load)
        self._frames = self.spooler.broker.subscribe(maxsize=100_000)
        for name in self.spooler.printer_names():
            self._wakes[name] = asyncio.Event()
            self._tasks.append(self._loop.create_task(self._status_loop(name), name=f"fleet-status-{name}"))
        self._tasks.append(self._loop.create_task(self._read_frames(), name="fleet-frames"))
        for inbox, name in ((self._dispatches, "fleet-dispatch"), (self._commands, "fleet-cmd")):
            self._threads.append(threading.Thread(target=self._serve, args=(inbox,), name=name, daemon=True))
            self._threads[-1].start()
        s = self.settings
        self._client.connect_async(s.host, s.port, keepalive=KEEPALIVE_T, clean_start=True)
        self._client.loop_start()
        log.info("fleet: site %s on %s:%d, pools %s", self.site, s.host, s.port, sorted(self._pools) or "none")

    async def stop(self) -> None:
        """After the spooler has stopped: its last frames (jobs aborted by the shutdown) go out,
        then `online: false`, then the connection closes."""
        await asyncio.sleep(0)  # the spooler's last frames reach our queue
        if self._frames is not None:
            while not self._frames.empty():
                self._frame(self._frames.get_nowait())
            self.spooler.broker.unsubscribe(self._frames)
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        self._dispatches.put(None)
        self._commands.put(None)
        for t in self._threads:  # a dispatch being stored finishes, claim and ledger row too
            await asyncio.to_thread(t.join, STOP_PUBLISH_T)
        if self.connected.is_set():
            for name in self.spooler.printer_names():
                self._publish_printer(name, await asyncio.to_thread(self._status, name))
            info = self._client.publish(fp.online_topic(self.site), b"false", qos=1, retain=True)
            with contextlib.suppress(RuntimeError, ValueError):
                await asyncio.to_thread(info.wait_for_publish, STOP_PUBLISH_T)
        self._client.disconnect()
        self._client.loop_stop()
        self.ledger.close()

    def _load(self) -> None:
        """The dispatched jobs to publish again after a (re)connect, and each printer's job."""
        recent = set(self.ledger.keys(since=self._clock() - REPUBLISH_T))
        active = {j.id for j in self.spooler.list_jobs(state=list(ACTIVE_STATES))}
        for job_id in sorted(recent | (active & set(self._key_of))):
            with contextlib.suppress(SpoolError):
                self._remember(_wire(self.spooler.get_job(job_id)))
        for name in self.spooler.printer_names():
            job_id = self.spooler.printer_view(name).job
            if job_id is not None:
                self._current[name] = self._remember(_wire(self.spooler.get_job(job_id)))

    # --- the broker connection (paho's thread) --------------------------------------------------

    def _make_client(self) -> mqtt.Client:
        s = self.settings
        c = mqtt.Client(CallbackAPIVersion.VERSION2, client_id=s.client_id, protocol=mqtt.MQTTv5, manual_ack=True)
        if s.username is not None:
            c.username_pw_set(s.username, s.password)
        if s.tls:
            c.tls_set(ca_certs=s.ca_file)
        c.will_set(fp.online_topic(self.site), b"false", qos=1, retain=True)
        c.reconnect_delay_set(RECONNECT_MIN_T, RECONNECT_MAX_T)  # type: ignore[arg-type]
        c.max_queued_messages_set(MAX_QUEUED)
        c.on_connect, c.on_disconnect, c.on_message = self._on_connect, self._on_disconnect, self._on_message
        return c

    def _on_connect(self, client, userdata, flags, reason, properties) -> None:
        if reason.is_failure:
            log.warning("fleet: the broker refused the connection: %s", reason)
            return
        self._generation += 1
        opts = mqtt.SubscribeOptions(qos=1)
        # The claims first: the broker sends their retained messages before any dispatch arrives.
        client.subscribe(
            [
                (fp.JOBS_FILTER, opts),
                (fp.CMD_FILTER.format(site=self.site), opts),
                (fp.STATUS_FILTER, opts),
                (fp.ONLINE_FILTER, opts),
            ]
        )
        if self._pools:
            client.subscribe([(fp.shared_dispatch_topic(pool), opts) for pool in sorted(self._pools)])
        client.publish(fp.online_topic(self.site), b"true", qos=1, retain=True)
        self.connected.set()
        self._call(self._republish)
        log.info("fleet: connected to the broker")

    def _on_disconnect(self, client, userdata, flags, reason, properties) -> None:
        self.connected.clear()
        log.warning("fleet: lost the broker (%s); reconnecting", reason)

    def _on_message(self, client, userdata, msg: mqtt.MQTTMessage) -> None:
        try:
            self._route(client, msg)
        except Exception:  # raised into paho, it would end the network thread and the connection
            log.exception("fleet: cannot read the message on %s", msg.topic)

    def _route(self, client: mqtt.Client, msg: mqtt.MQTTMessage) -> None:
        topic, generation = msg.topic, self._generation
        if topic.startswith(fp.dispatch_topic("")):
            self._dispatches.put((self._take_dispatch, topic.rpartition("/")[2], msg, generation))
            return
        client.ack(msg.mid, msg.qos)
        key = fp.key_of_job_topic(topic)
        if key is not None:
            self._claim_seen(key, msg.payload)
        elif topic.endswith("/cmd"):
            self._commands.put((self._take_command, topic.split("/")[-2], msg))
        else:
            self._fleet_seen(topic.split("/")[2:], msg.payload)

    def _fleet_seen(self, levels: list[str], payload: bytes) -> None:
        """The other sites' printers, to pass a job on to a free one (see `_dispatch`)."""
        try:
            data = json.loads(payload)
        except ValueError:
            return
        if levels[1:] == ["online"]:
            self._online[levels[0]] = data is True
        elif len(levels) == 3 and levels[2] == "status":
            if isinstance(data, dict):
                self._fleet_status[(levels[0], levels[1])] = data
            else:
                self._fleet_status.pop((levels[0], levels[1]), None)

    def _claim_seen(self, key: str, payload: bytes) -> None:
        try:
            data = json.loads(payload)
        except ValueError:
            return
        if not isinstance(data, dict) or "error" in data or not isinstance(data.get("site"), str):
            return  # an error or a cleared topic: no claim
        first = self._claims.setdefault(key, data["site"])
        job_id = self._job_of.get(key) if key not in self._lost else None
        if job_id is None:
            return
        echo = self._echoes.get(key)
        if echo is not None and data["site"] == self.site:
            echo.set()  # the dispatch thread releases the job, or (lost) leaves it to _give_up
        if first != self.site:
            self._lost.add(key)
            self._dispatches.put((self._give_up, key, job_id))
        elif data["site"] != self.site:
            self._call(self._restore_claim, key, job_id)

    def _restore_claim(self, key: str, job_id: int) -> None:
        """Ours came first, and the other's claim is on the topic now: ours goes back."""
        self._published.pop(fp.job_topic(key), None)
        self._publish_keyed(job_id)

    def _call(self, fn: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(fn, *args)

    def _publish(
        self, topic: str, obj: Any, *, retain: bool = True, qos: int = 1, properties: Properties | None = None
    ) -> None:
        if not self.connected.is_set():
            # Not queued while the broker is away (hours of status would pile up): a reconnect
            # publishes what is retained afresh, and events are not kept anyway.
            return
        payload = json.dumps(obj, separators=(",", ":")).encode()
        if retain:
            if self._published.get(topic) == payload:
                return
            self._published[topic] = payload
        self._client.publish(topic, payload, qos=qos, retain=retain, properties=properties)

    # --- status (the event loop) ----------------------------------------------------------------

    async def _read_frames(self) -> None:
        assert self._frames is not None
        while True:
            frame = await self._frames.get()
            try:
                self._frame(frame)
            except Exception:  # one frame we cannot read must not end the fleet's status
                log.exception("fleet: cannot publish the frame %r", frame)

    def _frame(self, frame: Any) -> None:
        if isinstance(frame, JobFrame):
            job = self._remember(_wire(frame.job))
            printer = job["printer"]
            current = self._current.get(printer)
            if frame.job.state in (JobState.PROCESSING, JobState.STOPPED) or (
                current is not None and current["id"] == job["id"]
            ):
                self._current[printer] = job
            self._publish_keyed(job["id"])
            self._wake(printer)
        elif isinstance(frame, ProgressFrame):
            job = self._jobs.get(frame.job)
            if job is not None and not JobState(job["state"]).ended:
                job["progress"] = frame.progress
            self._wake(frame.printer)
        elif isinstance(frame, PrinterChanged):
            self._wake(frame.printer)
        elif isinstance(frame, EventFrame) and frame.printer in self._wakes:
            self._publish(fp.printer_topic(self.site, frame.printer, "events"), _wire(frame), retain=False, qos=0)

    def _remember(self, job: dict[str, Any]) -> dict[str, Any]:
        self._jobs[job["id"]] = job
        self._jobs.move_to_end(job["id"])
        while len(self._jobs) > REMEMBERED_JOBS:
            self._jobs.popitem(last=False)
        for name, current in self._current.items():
            if current is not None and current["id"] == job["id"]:
                self._current[name] = job
        return job

    def _wake(self, printer: str) -> None:
        wake = self._wakes.get(printer)
        if wake is not None:
            wake.set()

    async def _status_loop(self, name: str) -> None:
        wake = self._wakes[name]
        while True:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(wake.wait(), STATUS_POLL_T)
            wake.clear()
            try:
                status = await asyncio.to_thread(self._status, name)
            except Exception:
                log.exception("fleet: cannot read printer %s", name)
            else:
                self._publish_printer(name, status)
            # Changes in the meantime set `wake` again: they go out together after the pause.
            await asyncio.sleep(STATUS_PERIOD_T)

    def _status(self, name: str) -> dict[str, Any]:
        return {**_wire(self.spooler.printer_view(name)), "site": self.site, "pools": self._pools_of[name]}

    def _publish_printer(self, name: str, status: dict[str, Any]) -> None:
        self._publish(fp.printer_topic(self.site, name, "status"), status)
        current = self._current.get(name)
        self._publish(fp.printer_topic(self.site, name, "job"), current)
        if current is not None:
            self._publish_keyed(current["id"])

    def _publish_keyed(self, job_id: int) -> None:
        key = self._key_of.get(job_id)
        job = self._jobs.get(job_id)
        if key is None or job is None or key in self._lost:
            return
        self._publish(fp.job_topic(key), {**job, "site": self.site, "key": key})

    def _republish(self) -> None:
        """After a (re)connect the broker may have lost what was retained: everything goes again."""
        self._published.clear()
        for job_id in list(self._jobs):
            self._publish_keyed(job_id)
        for name in self._wakes:
            self._wake(name)

    def _claimed(self, job_id: int, job: dict[str, Any]) -> None:
        if job_id not in self._jobs:  # its own frames, newer, may have come first
            self._remember(job)
        self._publish_keyed(job_id)  # when they did, the claim sent is older than they are

    # --- dispatched jobs and commands (their own threads) ---------------------------------------

    @staticmethod
    def _serve(inbox: queue.SimpleQueue) -> None:
        while (item := inbox.get()) is not None:
            handle, *args = item
            try:
                handle(*args)
            except Exception:  # a fault with one message must not stop the next ones
                log.exception("fleet: %s failed on %r", handle.__name__, args[:1])

    def _take_dispatch(self, pool: str, msg: Any, generation: int) -> None:
        try:
            self._dispatch(pool, msg)
        finally:
            # Acknowledged once the job is committed (or refused): a server that dies before this
            # leaves the message to the sender's retry. Not on a later connection: its ids are new.
            if generation == self._generation:
                self._client.ack(msg.mid, msg.qos)

    def _dispatch(self, pool: str, msg: Any) -> None:
        try:
            data = json.loads(msg.payload)
        except (ValueError, UnicodeDecodeError) as e:
            log.warning("fleet: dispatch/%s: a payload that is not JSON (%s): nowhere to answer", pool, e)
            return
        key = data.get("key") if isinstance(data, dict) else None
        if not fp.usable_key(key):
            log.warning("fleet: dispatch/%s: a payload without a usable key: nowhere to answer", pool)
            return
        try:
            d = fp.Dispatch.model_validate(data)
        except ValidationError as e:
            return self._refuse(key, f"the dispatch payload: {fp.problem(e)}")
        if pool not in self._pools:
            return self._refuse(key, f"pool {pool!r}: no printer of site {self.site} is in it")
        owner = self._claims.get(key) or (self.site if self.ledger.job_of(key) is not None else None)
        if owner is not None:
            # Not retained: the topic keeps the job the key was first given to.
            self._publish(
                fp.job_topic(key),
                {
                    "key": key,
                    "site": self.site,
                    "repeated": True,
                    "error": f"key {key!r} is taken already (by site {owner}): a key is queued once",
                },
                retain=False,
            )
            return
        try:
            self._check_token(d.token)
        except AuthError as e:
            return self._refuse(key, e.detail)
        printer = self._free(pool)
        if printer is None and self._free_elsewhere(pool) and self._pass_on(pool, msg):
            return
        printer = printer or self._choose(pool)
        try:
            document = d.job if d.job is not None else self._convert(d, printer)
            # Held until the broker's order of claims says the key is ours: a copy that lost
            # never starts.
            job, new = self.spooler.accept(document, printer=printer, priority=d.priority, hold=True)
        except SpoolError as e:
            return self._refuse(key, e.detail, **e.extra)
        except _Unconvertible as e:
            return self._refuse(key, str(e))
        if not new:
            # The document's own idempotency key names a job stored already, which is not this
            # dispatch's to claim, release or cancel.
            return self._refuse(
                key,
                f"key: the document's key names job {job.id}, queued already at site {self.site}; "
                "a dispatch queues a new job: give the document a new key or none",
                where="key",
                job=job.id,
            )
        # The claim goes out first, straight from this thread: a server killed after the spool's
        # commit and before its claim leaves a job that a retry will queue elsewhere too, so that
        # window is kept to the few microseconds of this call.
        echo = self._echoes[key] = threading.Event()
        self._key_of[job.id], self._job_of[key] = key, job.id
        claim = _wire(job)
        self._publish(fp.job_topic(key), {**claim, "site": self.site, "key": key})
        self._call(self._claimed, job.id, claim)
        self.ledger.add(key, job.id, self._clock())
        if not echo.wait(ECHO_T):
            log.warning("fleet: key %s: no echo of the claim within %g s; taking it", key, ECHO_T)
        self._echoes.pop(key, None)
        if self._claims.get(key, self.site) == self.site and not d.hold:
            self.spooler.release(job.id)
        log.info("fleet: key %s -> job %d on %s", key, job.id, printer)

    def _check_token(self, token: str | None) -> None:
        """The HTTP API's rule: with tokens configured, an operator's is needed (AuthError)."""
        if self.tokens and token is None:
            raise AuthError(401, 'token: this changes something: give an operator\'s token in "token"')
        try:
            require_operator(self.tokens, f"Bearer {token}")
        except AuthError as e:
            raise AuthError(e.status, f"token: {e.detail}") from None

    def _refuse(self, key: str, detail: str, **extra: Any) -> None:
        """Retained, so that a sender who subscribes late still reads why; nothing was stored."""
        log.warning("fleet: dispatch %s refused: %s", key, detail)
        self._publish(fp.job_topic(key), {"key": key, "site": self.site, "error": detail, **extra})

    def _free(self, pool: str) -> str | None:
        """The pool's first free printer here."""
        for name in self._pools[pool]:
            if _is_free(_wire(self.spooler.printer_view(name))):
                return name
        return None

    def _choose(self, pool: str) -> str:
        """The printer of the pool here whose queue is shortest, running ones first."""
        views = [_wire(self.spooler.printer_view(n)) for n in self._pools[pool]]
        return min(views, key=lambda v: (v["state"] == "stopped", v["queued"] + (v["job"] is not None)))["name"]

    def _free_elsewhere(self, pool: str) -> bool:
        return any(
            site != self.site and self._online.get(site) and pool in s.get("pools", ()) and _is_free(s)
            for (site, _), s in list(self._fleet_status.items())
        )

    def _pass_on(self, pool: str, msg: Any) -> bool:
        """No printer of the pool is free here but one is at another site: publish the dispatch
        again, for the shared subscription's next server; True once the broker has it. The
        `hops` user property bounds the rounds (the next server may be us again, or just busy)."""
        hops = dict(getattr(msg.properties, "UserProperty", None) or ()).get("hops", "0")
        hops = int(hops) if hops.isdigit() else MAX_HOPS
        if hops >= MAX_HOPS:
            return False
        props = Properties(PacketTypes.PUBLISH)
        props.UserProperty = [("hops", str(hops + 1))]
        info = self._client.publish(fp.dispatch_topic(pool), msg.payload, qos=1, properties=props)
        with contextlib.suppress(RuntimeError, ValueError):
            info.wait_for_publish(FORWARD_T)
        return info.is_published()

    def _convert(self, d: fp.Dispatch, printer: str) -> dict[str, Any]:
        """The program as a job document for `printer`, converted at the door as `POST /gcode`
        converts (a long program never holds the server's interpreter); Refused naming a line
        the converter cannot read, _Unconvertible for one the server cannot run."""
        view = self.spooler.printer_view(printer)
        feed_max = view.cartesian.feed_max if view.cartesian is not None else None
        job, diagnostics = self.spooler.door.run(
            "printserver.spooler:door_gcode",
            d.gcode or "",
            d.name or "gcode",
            printer,
            feed_max or 1000.0,
            view.driver == "xyzac",
            view.gcode.tolerance if view.gcode is not None else 0.0,
            view.cartesian.accel if view.cartesian is not None else None,
            view.cartesian.jerk if view.cartesian is not None else None,
            what="the G-code program",
        )
        errors = [
            f"line {x['line']}: {x['severity']}: {x['message']}: {x['text'].strip()!r}"
            for x in diagnostics
            if x["severity"] == "error"
        ]
        if errors:
            raise _Unconvertible("gcode: lines the server cannot run: " + "; ".join(errors[:20]))
        if not job["moves"]:
            raise _Unconvertible("gcode: the program has no moves")
        return job

    def _give_up(self, key: str, job_id: int) -> None:
        with contextlib.suppress(SpoolError):
            if not self.spooler.get_job(job_id).state.ended:
                self.spooler.cancel(job_id)
        log.warning("fleet: key %s went to site %s first: job %d canceled here", key, self._claims.get(key), job_id)

    def _take_command(self, printer: str, msg: Any) -> None:
        props = getattr(msg, "properties", None)
        try:
            result = self._command(printer, msg.payload)
            reply: dict[str, Any] = {"ok": True, "printer": printer, "result": result}
        except _CommandRefused as e:
            reply = {"ok": False, "printer": printer, "status": e.status, "error": e.detail}
            log.warning("fleet: command to %s refused (%d): %s", printer, e.status, e.detail)
            if printer in self._wakes:
                self._publish(
                    fp.printer_topic(self.site, printer, "events"),
                    {
                        "type": "event",
                        "printer": printer,
                        "job": None,
                        "kind": "command-refused",
                        "message": e.detail,
                        "data": {"status": e.status},
                    },
                    retain=False,
                    qos=0,
                )
        response = getattr(props, "ResponseTopic", None)
        if response:
            out = Properties(PacketTypes.PUBLISH)
            correlation = getattr(props, "CorrelationData", None)
            if correlation is not None:
                out.CorrelationData = correlation
            self._publish(response, reply, retain=False, properties=out)

    def _command(self, printer: str, payload: bytes) -> dict[str, Any]:
        try:
            c = fp.Command.model_validate_json(payload)
        except ValidationError as e:
            raise _CommandRefused(422, f"the command payload: {fp.problem(e)}") from None
        try:
            self._check_token(c.token)
        except AuthError as e:
            raise _CommandRefused(e.status, e.detail) from None
        s = self.spooler
        try:
            if c.command == "override":
                return _wire(s.set_override(printer, c.feed or 0.0))
            if c.command in ("estop", "pause-printer", "resume-printer"):
                return _wire(
                    {"estop": s.estop, "pause-printer": s.pause_printer, "resume-printer": s.resume_printer}[c.command](
                        printer
                    )
                )
            job_id = c.job if c.job is not None else s.printer_view(printer).job
            if job_id is None:
                raise _CommandRefused(409, f"printer {printer} has no job on the machine; name one with job")
            if s.get_job(job_id).printer != printer:
                raise _CommandRefused(409, f"job {job_id} is not printer {printer}'s")
            return _wire(getattr(s, c.command)(job_id))
        except SpoolError as e:
            # The HTTP API's statuses of these errors, so that a refusal reads the same either way.
            status = 404 if isinstance(e, NotFound) else 409 if isinstance(e, Conflict) else 422
            raise _CommandRefused(status, e.detail) from None


def _wire(resource: BaseModel) -> dict[str, Any]:
    """A resource as the HTTP API sends it."""
    return resource.model_dump(mode="json")


def _is_free(status: Mapping[str, Any]) -> bool:
    return (
        status.get("state") == "idle"
        and bool((status.get("worker") or {}).get("running"))
        and status.get("queued") == 0
    )


class _Unconvertible(Exception):
    """A G-code program the server will not queue; the message names the lines."""


class _CommandRefused(Exception):
    def __init__(self, status: int, detail: str) -> None:
        super().__init__(detail)
        self.status, self.detail = status, detail
