"""`WS /ws`: live frames for the monitor and other watchers (contract section 4).

On connect a client gets a `snapshot` (printers, the jobs not yet ended), then frames as they
happen: `progress` (about 50 per second and printer while a job runs), `job` (every state change:
the whole job resource), `printer` (the printer resource, after every change of a printer or of
the job on it) and `event` (limiter pulses, position-limit stops, bus state changes, faults,
emergency stops). The frames are defined once, in printserver.contract; the spooler's service
layer builds the `progress`, `job` and `event` frames, and this module adds to `progress` frames the
joints' speed
and acceleration (`joint_v`, `joint_a`: deg/s, deg/s^2 or mm/s, mm/s^2; finite differences of the
commanded joints over the frame interval, `null` on a job's first frame).

Choosing what to watch, by query parameters and, at any time, by a message:
- `?printer=NAME` (repeatable), `?job=ID`: only frames of those printers, of that job;
- `?rate=HZ` (0.1 .. 1000): at most that many `progress` frames per second and printer. The
  latest frame wins; the one just before a `job` frame of the same printer is sent ahead of it,
  so a state change is never seen before the motion that led to it.
- `{"type": "subscribe", "printer": [..] | "NAME" | null, "job": ID | null, "rate": HZ | null}`
  replaces the selection; the answer is a new snapshot of that selection.

A slow client never holds up the others, the spooler or the workers: each client has its own
writer, `progress` frames are coalesced per printer (latest wins) and other frames wait in a
bounded queue; when that overflows the client gets a fresh snapshot (`"resync": true`) instead
of the frames it missed. A client whose send does not complete within `SEND_TIMEOUT_T` is dropped.

Auth: when tokens are configured, watching needs a token of either role, as `?token=` or as
the first message `{"type": "auth", "token": "..."}` (browsers cannot set headers on a
websocket; a client without `?token=` is told so at once by an `error` frame); a missing or
unknown token closes the socket with code 4401 and the reason.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field

from fastapi import APIRouter, FastAPI, WebSocket, WebSocketDisconnect
from pydantic import ValidationError

from printserver.api.auth import AuthError, Role, token_role
from printserver.broker import PrinterChanged, Published
from printserver.contract import (
    CLIENT_MESSAGE,
    AuthMessage,
    ErrorFrame,
    EventFrame,
    Frame,
    JobFrame,
    PrinterFrame,
    ProgressFrame,
    SnapshotFrame,
    SubscribeMessage,
    Subscription,
)
from printserver.spooler import Spooler

router = APIRouter(tags=["live"])
log = logging.getLogger(__name__)

CLOSE_AUTH = 4401  # like HTTP 401: no token, or an unknown one
CLOSE_POLICY = 1008  # a client that keeps sending what we cannot read
AUTH_WAIT_T = 10.0  # s a client without ?token= has to send its auth message
SEND_TIMEOUT_T = 10.0  # s one send may take before the client is dropped
MAX_QUEUED = 256  # ordered frames waiting per client before it is resynchronised
MAX_BAD_MESSAGES = 20  # unreadable messages a client may send before it is closed


# --- what a client watches -------------------------------------------------------------------


def _printer_of(frame: Frame) -> str | None:
    if isinstance(frame, JobFrame):
        return frame.job.printer
    return getattr(frame, "printer", None)


def wants(sub: Subscription, frame: Frame) -> bool:
    """Whether a client watching `sub` gets `frame`."""
    if isinstance(frame, ErrorFrame):
        return True
    if sub.printer is not None and _printer_of(frame) not in sub.printer:
        return False
    if sub.job is not None and isinstance(frame, (ProgressFrame, JobFrame, EventFrame)):
        job = frame.job.id if isinstance(frame, JobFrame) else frame.job
        if job != sub.job:
            return False
    return True


def _problem(e: ValidationError) -> str:
    return "; ".join(
        f"{'.'.join(str(x) for x in err['loc']) or '(message)'}: {err['msg']}" for err in e.errors(include_url=False)
    )


# --- joint speed and acceleration --------------------------------------------------------------


@dataclass(slots=True)
class _JointRates:
    """Finite differences of one printer's commanded joints, frame to frame of one job."""

    job: int | None = None
    t: float = 0.0
    q: list[float] = field(default_factory=list)
    t_mid: float = 0.0  # the middle of the interval the last speed belongs to
    v: list[float] | None = None

    def add(self, frame: ProgressFrame) -> ProgressFrame:
        """The frame with the joints' speed and acceleration."""
        t, q = frame.t, frame.joints
        v = a = None
        if t is not None and self.job == frame.job and t > self.t and len(q) == len(self.q):
            dt = t - self.t
            v = [(x - y) / dt for x, y in zip(q, self.q)]
            t_mid = 0.5 * (t + self.t)
            if self.v is not None:
                a = [(x - y) / (t_mid - self.t_mid) for x, y in zip(v, self.v)]
            self.t_mid = t_mid
        if t is not None:
            self.job, self.t, self.q, self.v = frame.job, t, list(q), v
        return frame.model_copy(update={"joint_v": v, "joint_a": a})


# --- clients -----------------------------------------------------------------------------------


class _Client:
    """One connection's selection and its pending frames; the hub fills it without waiting."""

    def __init__(self, sub: Subscription) -> None:
        self.sub = sub
        self.ordered: deque[Frame] = deque()
        self.latest: dict[str, ProgressFrame] = {}  # printer -> newest progress frame not sent
        self.sent_at: dict[str, float] = {}  # printer -> when its last progress went out
        self.snapshot: bool | None = None  # a snapshot is due: True after an overflow
        self.wake = asyncio.Event()
        self.sent = 0  # frames sent, snapshots included
        self.coalesced = 0
        self.resyncs = 0

    def offer(self, frame: Frame) -> None:
        if self.snapshot is not None or not wants(self.sub, frame):
            return
        if isinstance(frame, ProgressFrame):
            if frame.printer in self.latest:
                self.coalesced += 1
            self.latest[frame.printer] = frame
        else:
            pending = self.latest.pop(_printer_of(frame), None)
            if pending is not None:
                self.ordered.append(pending)
            self.ordered.append(frame)
            if len(self.ordered) > MAX_QUEUED:
                self.resyncs += 1
                self.renew(resync=True)
        self.wake.set()

    def renew(self, resync: bool) -> None:
        """Drop what is pending: the next thing sent is a snapshot."""
        self.ordered.clear()
        self.latest.clear()
        self.snapshot = resync
        self.wake.set()

    def due(self, now: float) -> tuple[list[Frame], float | None]:
        """The frames to send now, in order, and when to look again for rate-limited ones."""
        out: list[Frame] = list(self.ordered)
        self.ordered.clear()
        later = None
        period = None if self.sub.rate is None else 1.0 / self.sub.rate
        for printer, frame in list(self.latest.items()):
            when = self.sent_at.get(printer, -math.inf) + (period or 0.0)
            if when <= now:
                out.append(frame)
                del self.latest[printer]
            else:
                later = when if later is None else min(later, when)
        for frame in out:
            if isinstance(frame, ProgressFrame):
                self.sent_at[frame.printer] = now
        return out, later


class Hub:
    """One reader of the spooler's broker per app, fanning frames out to every client.

    It runs only while clients are connected, so it needs no place in the app's lifespan.
    """

    def __init__(self, spooler: Spooler) -> None:
        self.spooler = spooler
        self.clients: set[_Client] = set()
        self._rates: dict[str, _JointRates] = {}
        self._task: asyncio.Task | None = None

    def join(self, client: _Client) -> None:
        self.clients.add(client)
        if self._task is None or self._task.done():
            queue = self.spooler.broker.subscribe()
            self._task = asyncio.get_running_loop().create_task(self._run(queue), name="ws-hub")

    def leave(self, client: _Client) -> None:
        self.clients.discard(client)
        if not self.clients and self._task is not None:
            self._task.cancel()
            self._task = None

    async def _run(self, queue: asyncio.Queue) -> None:
        try:
            while True:
                frame = await queue.get()
                try:
                    frames = await self._enrich(frame)
                except Exception:
                    # One frame the hub cannot read must not end every client's stream.
                    log.exception("ws: cannot forward the frame %r", frame)
                    continue
                for out in frames:
                    for c in tuple(self.clients):
                        c.offer(out)
        finally:
            self.spooler.broker.unsubscribe(queue)

    async def _enrich(self, frame: Published) -> list[Frame]:
        if isinstance(frame, ProgressFrame):
            return [self._rates.setdefault(frame.printer, _JointRates()).add(frame)]
        if isinstance(frame, PrinterChanged):
            return [await self._printer_frame(frame.printer)]
        if isinstance(frame, JobFrame):
            # A job's change changes its printer's state too (idle, processing, stopped).
            return [frame, await self._printer_frame(frame.job.printer)]
        return [frame]

    async def _printer_frame(self, name: str) -> PrinterFrame:
        # printer_view takes the spooler's lock, which worker threads hold while they write the store.
        view = await asyncio.to_thread(self.spooler.printer_view, name)
        return PrinterFrame(printer=name, resource=view)

    async def snapshot(self, sub: Subscription, resync: bool = False) -> SnapshotFrame:
        snap = await asyncio.to_thread(self.spooler.snapshot)
        printers = [p for p in snap.printers if sub.printer is None or p.name in sub.printer]
        jobs = [
            j
            for j in snap.jobs
            if (sub.printer is None or j.printer in sub.printer) and (sub.job is None or j.id == sub.job)
        ]
        return SnapshotFrame(printers=printers, jobs=jobs, subscription=sub, resync=resync)


def hub_of(app: FastAPI) -> Hub:
    hub = getattr(app.state, "ws_hub", None)
    if hub is None:
        hub = app.state.ws_hub = Hub(app.state.spooler)
    return hub


# --- the route ---------------------------------------------------------------------------------


class _Refusal(Exception):
    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code, self.reason = code, reason


def _check_token(tokens: Mapping[str, Role], token: str | None) -> None:
    """Watching needs a token of either role."""
    if not tokens:
        return
    if not token:
        raise _Refusal(
            CLOSE_AUTH, 'a token is needed: connect with ?token=TOKEN or send {"type": "auth", "token": TOKEN} first'
        )
    try:
        token_role(tokens, token)
    except AuthError as e:
        raise _Refusal(CLOSE_AUTH, e.detail) from None


def _subscription(ws: WebSocket, spooler: Spooler) -> Subscription:
    q = ws.query_params
    try:
        sub = Subscription(printer=q.getlist("printer") or None, job=q.get("job"), rate=q.get("rate"))
    except ValidationError as e:
        raise _Refusal(CLOSE_POLICY, f"query: {_problem(e)}"[:120]) from None
    _check_printers(sub, spooler)
    return sub


def _check_printers(sub: Subscription, spooler: Spooler) -> None:
    unknown = [p for p in sub.printer or () if p not in spooler.printer_names()]
    if unknown:
        raise _Refusal(CLOSE_POLICY, f"printer: no printer named {unknown[0]!r}"[:120])


async def _first_message_token(ws: WebSocket) -> str:
    try:
        text = await asyncio.wait_for(ws.receive_text(), AUTH_WAIT_T)
    except TimeoutError:
        raise _Refusal(CLOSE_AUTH, f"no auth message within {AUTH_WAIT_T:g} s") from None
    try:
        return AuthMessage.model_validate_json(text).token
    except ValidationError as e:
        raise _Refusal(CLOSE_AUTH, f"the first message must be an auth message: {_problem(e)}"[:120]) from None


@router.websocket("/ws")
async def live(ws: WebSocket) -> None:
    app = ws.app
    spooler: Spooler = app.state.spooler
    tokens = app.state.settings.tokens
    await ws.accept()
    try:
        sub = _subscription(ws, spooler)
        token = ws.query_params.get("token")
        if tokens and token is None:
            # Said at once, so that a client without a token need not wait for the close to learn why.
            await ws.send_text(
                ErrorFrame(
                    detail=f'a token is needed: send {{"type": "auth", "token": TOKEN}} within {AUTH_WAIT_T:g} s'
                ).model_dump_json()
            )
            token = await _first_message_token(ws)
        _check_token(tokens, token)
    except _Refusal as r:
        await ws.close(r.code, r.reason)
        return
    except WebSocketDisconnect:
        return
    hub = hub_of(app)
    client = _Client(sub)
    # Joined before the snapshot is taken: a change in between arrives after it, never lost.
    hub.join(client)
    writer = asyncio.create_task(_write(ws, hub, client))
    try:
        await _read(ws, hub, client, writer)
    finally:
        hub.leave(client)
        writer.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await writer


async def _send(ws: WebSocket, client: _Client, frame: Frame) -> None:
    await asyncio.wait_for(ws.send_text(frame.model_dump_json()), SEND_TIMEOUT_T)
    client.sent += 1


async def _write(ws: WebSocket, hub: Hub, client: _Client) -> None:
    await _send(ws, client, await hub.snapshot(client.sub))
    later = None
    while True:
        timeout = None if later is None else max(0.0, later - time.monotonic())
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(client.wake.wait(), timeout)
        client.wake.clear()
        if client.snapshot is not None:
            resync, client.snapshot = client.snapshot, None
            await _send(ws, client, await hub.snapshot(client.sub, resync=resync))
        frames, later = client.due(time.monotonic())
        for frame in frames:
            await _send(ws, client, frame)


async def _read(ws: WebSocket, hub: Hub, client: _Client, writer: asyncio.Task) -> None:
    """Client messages until it leaves, or until the writer gives up on it."""
    bad = 0
    receive = asyncio.create_task(ws.receive())
    try:
        while True:
            done, _ = await asyncio.wait({receive, writer}, return_when=asyncio.FIRST_COMPLETED)
            if writer in done:
                return  # a send failed or timed out: the client is gone or too slow
            msg = receive.result()
            if msg["type"] == "websocket.disconnect":
                return
            receive = asyncio.create_task(ws.receive())
            text = msg.get("text")
            if text is None:
                text = (msg.get("bytes") or b"").decode("utf-8", "replace")
            try:
                m = CLIENT_MESSAGE.validate_json(text)
                if isinstance(m, SubscribeMessage):
                    printer = [m.printer] if isinstance(m.printer, str) else m.printer
                    sub = Subscription(printer=printer, job=m.job, rate=m.rate)
                    _check_printers(sub, hub.spooler)
                    client.sub = sub
                    client.renew(resync=False)
                continue  # a repeated auth message changes nothing
            except ValidationError as e:
                detail = f"unreadable message: {_problem(e)}"
            except _Refusal as r:
                detail = r.reason
            bad += 1
            if bad > MAX_BAD_MESSAGES:
                await ws.close(CLOSE_POLICY, "too many unreadable messages")
                return
            client.offer(ErrorFrame(detail=detail))
    finally:
        receive.cancel()
