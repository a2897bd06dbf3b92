"""The Python client of the print server: one typed method per route of contract section 4.

    from clients.client import Client
    with Client("http://127.0.0.1:8600", token="SECRET") as c:
        job = c.submit({"name": "square", "printer": "cartesian", "feed": 50.0, "moves": [...]})
        final = c.wait(job.id, on_frame=print)       # live frames while it runs
        print(final.state, final.state_reason)

Every refusal of the server raises `PrintServerError(status, detail)` (a subclass for 401, 403,
404, 409 and 422) carrying the server's reason; a server that cannot be reached raises
`ServerUnreachable`. Live frames of `WS /ws` come from `frames()` (a blocking iterator) or
`aframes()` (an async iterator); `wait()` follows one job until it has finished, over the
websocket, or by polling `GET /jobs/{id}` when the server offers no websocket.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import AsyncIterator, Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any
from urllib.parse import urlencode, urlsplit, urlunsplit

import httpx
import websockets
import websockets.asyncio.client
import websockets.sync.client

DEFAULT_URL = "http://127.0.0.1:8600"
DEFAULT_TIMEOUT_T = 30.0  # s per HTTP request: the door plans a long job before it answers
POLL_T = 0.2  # s between polls when the server has no websocket
VALIDATION_POLL_T = 0.25  # s between looks at a validation
QUIET_T = 2.0  # s of websocket silence after which `wait` asks for the job itself


# --- errors ------------------------------------------------------------------------------------


class PrintServerError(Exception):
    """The server refused a request: `status` is the HTTP status, `detail` the server's reason,
    `body` the whole answer (409s add the job's `state`, refused documents `where` and `errors`)."""

    def __init__(self, status: int, detail: str, body: Mapping[str, Any] | None = None) -> None:
        super().__init__(f"{status}: {detail}")
        self.status = status
        self.detail = detail
        self.body = dict(body or {})


class Unauthorized(PrintServerError):
    """401: the request changes something and needs `Authorization: Bearer TOKEN`."""


class Forbidden(PrintServerError):
    """403: the token is a viewer's; the request needs an operator's."""


class NotFound(PrintServerError):
    """404: no such job or printer."""


class Conflict(PrintServerError):
    """409: the operation is not allowed in the job's or printer's current state."""


class Refused(PrintServerError):
    """422: a job document or a request value the server does not accept."""


_BY_STATUS: dict[int, type[PrintServerError]] = {
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    409: Conflict,
    422: Refused,
}


class ServerUnreachable(Exception):
    """No answer from the server at `url` (refused, timed out, not HTTP)."""

    def __init__(self, url: str, why: str) -> None:
        super().__init__(f"cannot reach the print server at {url}: {why}")
        self.url = url
        self.why = why


class ClientError(ValueError):
    """Bad input on the client side (a job file that is not JSON, a bad argument); names where."""


# --- resources ---------------------------------------------------------------------------------


class JobState(str, Enum):
    """The contract's job states. The server's twin is printserver.contract.JobState: the client
    speaks the wire contract only and imports nothing of the server, so a CAM plugin can ship it."""

    PENDING = "pending"
    HELD = "held"
    PROCESSING = "processing"
    STOPPED = "stopped"
    COMPLETED = "completed"
    CANCELED = "canceled"
    ABORTED = "aborted"

    @property
    def ended(self) -> bool:
        return self in (JobState.COMPLETED, JobState.CANCELED, JobState.ABORTED)


# The spooler's state_reason of a job the operator paused (feed hold), and of operations under
# way: such a job has not finished, unlike one stopped by a limit, a fault or an emergency stop.
PAUSED_REASON_PREFIX = "paused"
TRANSIENT_REASON_PREFIXES = (PAUSED_REASON_PREFIX, "pausing", "resuming", "canceling")


@dataclass(slots=True, frozen=True)
class Job:
    """The job resource; `extra` keeps any fields the server adds beyond the contract."""

    id: int
    name: str
    printer: str
    state: JobState
    state_reason: str | None
    priority: int
    progress: float
    submitted_at: str
    started_at: str | None
    ended_at: str | None
    report: dict[str, Any] | None
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Job:
        known = {k: d.get(k) for k in _JOB_FIELDS}
        try:
            known["state"] = JobState(known["state"])
            known["id"] = int(known["id"])
            known["progress"] = float(known["progress"] or 0.0)
        except (TypeError, ValueError) as e:
            raise ValueError(f"the server sent a job resource this client does not understand: {e}") from None
        return cls(**known, extra={k: v for k, v in d.items() if k not in _JOB_FIELDS})

    @property
    def paused(self) -> bool:
        return self.state is JobState.STOPPED and (self.state_reason or "").startswith(PAUSED_REASON_PREFIX)

    @property
    def finished(self) -> bool:
        """Ended, or stopped by a limit or a fault (it waits for the operator to cancel it)."""
        return self.state.ended or (
            self.state is JobState.STOPPED and not (self.state_reason or "").startswith(TRANSIENT_REASON_PREFIXES)
        )

    def to_json(self) -> dict[str, Any]:
        return {**{k: getattr(self, k) for k in _JOB_FIELDS}, "state": self.state.value, **self.extra}


_JOB_FIELDS = (
    "id",
    "name",
    "printer",
    "state",
    "state_reason",
    "priority",
    "progress",
    "submitted_at",
    "started_at",
    "ended_at",
    "report",
)


@dataclass(slots=True, frozen=True)
class JointLimits:
    name: str
    lower: float | None
    upper: float | None
    velocity: float
    acceleration: float
    unit: str | None = None  # "deg" (revolute) or "mm" (prismatic), when the server says


class PrinterState(str, Enum):
    IDLE = "idle"
    PROCESSING = "processing"
    STOPPED = "stopped"


@dataclass(slots=True, frozen=True)
class Printer:
    """The printer resource; `extra` keeps any fields the server adds beyond the contract."""

    name: str
    driver: str
    state: PrinterState
    state_reason: str | None
    joints: tuple[JointLimits, ...]
    home: tuple[float, ...]
    position: tuple[float, float, float] | None
    override_operator: float
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Printer:
        try:
            return cls(
                name=d["name"],
                driver=d["driver"],
                state=PrinterState(d["state"]),
                state_reason=d.get("state_reason"),
                joints=tuple(
                    JointLimits(
                        j["name"], j.get("lower"), j.get("upper"), j["velocity"], j["acceleration"], j.get("unit")
                    )
                    for j in d["joints"]
                ),
                home=tuple(d["home"]),
                position=tuple(d["position"]) if d.get("position") is not None else None,
                override_operator=float(d["override"]["operator"]),
                extra={k: v for k, v in d.items() if k not in _PRINTER_FIELDS},
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"the server sent a printer resource this client does not understand: {e!r}") from None

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "driver": self.driver,
            "state": self.state.value,
            "state_reason": self.state_reason,
            "joints": [
                {
                    "name": j.name,
                    "lower": j.lower,
                    "upper": j.upper,
                    "velocity": j.velocity,
                    "acceleration": j.acceleration,
                    **({"unit": j.unit} if j.unit else {}),
                }
                for j in self.joints
            ],
            "home": list(self.home),
            "position": list(self.position) if self.position else None,
            "override": {"operator": self.override_operator},
            **self.extra,
        }


_PRINTER_FIELDS = ("name", "driver", "state", "state_reason", "joints", "home", "position", "override")

JobDocument = Mapping[str, Any] | str | bytes | os.PathLike


def read_job_document(source: JobDocument) -> bytes:
    """The JSON body of a job: a mapping, JSON text or bytes, or the path of a JSON file.

    A file that is not JSON is refused here, naming the file, the line and the column, so the
    server is not asked about it."""
    if isinstance(source, Mapping):
        try:
            return json.dumps(source, allow_nan=False).encode()
        except (TypeError, ValueError) as e:
            raise ClientError(f"job document: {e}") from None
    where = "job document"
    if isinstance(source, os.PathLike):
        where = os.fspath(source)
        try:
            data = Path(source).read_bytes()
        except OSError as e:
            raise ClientError(f"{where}: cannot read the job file: {e.strerror}") from None
    else:
        data = source.encode() if isinstance(source, str) else bytes(source)
    try:
        json.loads(data, parse_constant=_no_constant)
    except UnicodeDecodeError as e:
        raise ClientError(f"{where}: not UTF-8 text (byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise ClientError(f"{where}: line {e.lineno}, column {e.colno}: not valid JSON: {e.msg}") from None
    except ValueError as e:
        raise ClientError(f"{where}: {e}") from None
    return data


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number a job may hold")


# --- the client --------------------------------------------------------------------------------


class Client:
    """A print server at `url` (default `PRINTSERVER_URL`, else http://127.0.0.1:8600), with an
    optional bearer `token` (default `PRINTSERVER_TOKEN`). Use it as a context manager or `close()` it."""

    def __init__(
        self,
        url: str | None = None,
        token: str | None = None,
        *,
        timeout: float = DEFAULT_TIMEOUT_T,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        url = (url or os.environ.get("PRINTSERVER_URL") or DEFAULT_URL).rstrip("/")
        parts = urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise ClientError(f"server URL {url!r}: it must look like http://HOST:PORT")
        self.url = url
        self.token = token if token is not None else os.environ.get("PRINTSERVER_TOKEN") or None
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        self._http = httpx.Client(base_url=url, headers=headers, timeout=timeout, transport=transport)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- plumbing --------------------------------------------------------------------------

    def _request(
        self,
        method: str,
        path: str,
        *,
        params: Mapping[str, Any] | None = None,
        content: bytes | None = None,
        json_body: Any = None,
        content_type: str = "application/json",
    ) -> Any:
        headers = {"Content-Type": content_type} if content is not None else None
        try:
            r = self._http.request(
                method, path, params=_params(params), content=content, json=json_body, headers=headers
            )
        except httpx.TransportError as e:
            raise ServerUnreachable(self.url, str(e) or type(e).__name__) from None
        if r.status_code >= 400:
            raise _error(r)
        if r.status_code == 204 or not r.content:
            return None
        try:
            return r.json()
        except ValueError:
            raise PrintServerError(r.status_code, f"the answer to {method} {path} is not JSON") from None

    # --- jobs ------------------------------------------------------------------------------

    def submit(
        self, job: JobDocument, *, printer: str | None = None, priority: int | None = None, hold: bool | None = None
    ) -> Job:
        """`POST /jobs`: queue a job document (a mapping, JSON text, or a path to a JSON file)."""
        body = read_job_document(job)
        return Job.from_json(
            self._request(
                "POST", "/jobs", content=body, params={"printer": printer, "priority": priority, "hold": hold}
            )
        )

    def validate(
        self,
        job: JobDocument,
        *,
        printer: str | None = None,
        on_progress: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        """Check and dry-run a job without queueing it; the simulate report. A validation
        (`POST /validations`) followed to its end by `GET /validations/{id}`, so a long dry run
        never holds one request open; `on_progress` sees the validation at every look. A refusal
        raises `Refused` (422), as for a submission; an interruption (Ctrl-C) stops the dry run."""
        v = self.start_validation(job, printer=printer)
        try:
            while True:
                if on_progress:
                    on_progress(v)
                if v["state"] not in ("queued", "running"):
                    break
                time.sleep(VALIDATION_POLL_T)
                v = self.validation(v["id"])
        except BaseException:
            if v["state"] in ("queued", "running"):
                self.stop_validation(v["id"])
            raise
        if v["state"] == "done":
            return v["report"]
        status = 422 if v["state"] == "refused" else 500
        raise _BY_STATUS.get(status, PrintServerError)(status, f"validation {v['state']}: {v.get('detail')}", v)

    def start_validation(self, job: JobDocument, *, printer: str | None = None) -> dict[str, Any]:
        """`POST /validations`: start a dry run of the job (nothing is queued); the validation."""
        return self._request("POST", "/validations", content=read_job_document(job), params={"printer": printer})

    def validation(self, validation_id: str) -> dict[str, Any]:
        """`GET /validations/{id}`: its state, progress and, once done, report. Ask at least every
        10 s while it runs: a dry run nobody asks about is stopped."""
        return self._request("GET", f"/validations/{_name(validation_id, 'validation id')}")

    def stop_validation(self, validation_id: str) -> dict[str, Any]:
        """`DELETE /validations/{id}`: stop its dry run."""
        return self._request("DELETE", f"/validations/{_name(validation_id, 'validation id')}")

    def jobs(
        self,
        *,
        state: str | JobState | Iterable[str | JobState] | None = None,
        printer: str | None = None,
        limit: int | None = None,
        offset: int | None = None,
    ) -> list[Job]:
        """`GET /jobs`, filtered by one or several states and by printer."""
        if isinstance(state, (str, JobState)):
            state = [state]
        states = ",".join(JobState(s).value for s in state) if state else None
        rows = self._request(
            "GET", "/jobs", params={"state": states, "printer": printer, "limit": limit, "offset": offset}
        )
        return [Job.from_json(r) for r in rows]

    def job(self, job_id: int) -> Job:
        """`GET /jobs/{id}`."""
        return Job.from_json(self._request("GET", f"/jobs/{_job_id(job_id)}"))

    def delete(self, job_id: int) -> None:
        """`DELETE /jobs/{id}` (only an ended job)."""
        self._request("DELETE", f"/jobs/{_job_id(job_id)}")

    def cancel(self, job_id: int) -> Job:
        return self._job_op(job_id, "cancel")

    def hold(self, job_id: int) -> Job:
        return self._job_op(job_id, "hold")

    def release(self, job_id: int) -> Job:
        return self._job_op(job_id, "release")

    def pause(self, job_id: int) -> Job:
        """Feed hold of the processing job: it becomes `stopped` (paused) until `resume`."""
        return self._job_op(job_id, "pause")

    def resume(self, job_id: int) -> Job:
        return self._job_op(job_id, "resume")

    def _job_op(self, job_id: int, op: str) -> Job:
        return Job.from_json(self._request("POST", f"/jobs/{_job_id(job_id)}/{op}"))

    def document(self, job_id: int) -> dict[str, Any]:
        """`GET /jobs/{id}/document`: the job document as it was submitted."""
        return self._request("GET", f"/jobs/{_job_id(job_id)}/document")

    def history(self, job_id: int) -> list[dict[str, Any]]:
        """`GET /jobs/{id}/history`: the job's state changes and events, oldest first."""
        return self._request("GET", f"/jobs/{_job_id(job_id)}/history")

    def path(self, job_id: int, *, points: int | None = None) -> dict[str, Any]:
        """`GET /jobs/{id}/path`: at most `points` points along the job's path, for a preview."""
        return self._request("GET", f"/jobs/{_job_id(job_id)}/path", params={"points": points})

    def gcode(
        self, program: str | bytes | os.PathLike, *, printer: str | None = None, name: str | None = None
    ) -> dict[str, Any]:
        """`POST /gcode`: a G-code program (text, bytes or the path of a file) converted by the
        server for `printer`: `{"job": document, "diagnostics": [...]}`; nothing is queued."""
        if isinstance(program, os.PathLike):
            try:
                data = Path(program).read_bytes()
            except OSError as e:
                raise ClientError(f"{os.fspath(program)}: cannot read the G-code file: {e.strerror}") from None
            name = name or Path(program).stem
        else:
            data = program.encode() if isinstance(program, str) else bytes(program)
        return self._request(
            "POST",
            "/gcode",
            content=data,
            content_type="text/plain; charset=utf-8",
            params={"printer": printer, "name": name},
        )

    # --- printers --------------------------------------------------------------------------

    def printers(self) -> list[Printer]:
        """`GET /printers`."""
        return [Printer.from_json(p) for p in self._request("GET", "/printers")]

    def printer(self, name: str) -> Printer:
        """`GET /printers/{name}`."""
        return Printer.from_json(self._request("GET", f"/printers/{_name(name)}"))

    def set_override(self, name: str, feed: float) -> Printer:
        """`PUT /printers/{name}/override`: the operator's feed override, 0 to 2."""
        feed = float(feed)
        if not math.isfinite(feed):
            raise ClientError(f"feed override {feed!r}: it must be a finite number from 0 to 2")
        return Printer.from_json(self._request("PUT", f"/printers/{_name(name)}/override", json_body={"feed": feed}))

    def pause_printer(self, name: str) -> Printer:
        """No new job starts until `resume_printer` (IPP's printer state stopped)."""
        return self._printer_op(name, "pause")

    def resume_printer(self, name: str) -> Printer:
        return self._printer_op(name, "resume")

    def estop(self, name: str) -> Printer:
        """Emergency stop: the drives quick-stop; the job is left stopped."""
        return self._printer_op(name, "estop")

    def _printer_op(self, name: str, op: str) -> Printer:
        return Printer.from_json(self._request("POST", f"/printers/{_name(name)}/{op}"))

    def queue(self, name: str) -> list[Job]:
        """`GET /printers/{name}/queue`: the printer's pending jobs in the order they will run."""
        return [Job.from_json(j) for j in self._request("GET", f"/printers/{_name(name)}/queue")]

    # --- live frames -----------------------------------------------------------------------

    @property
    def ws_url(self) -> str:
        """The websocket address; the token travels as `?token=` (browsers cannot set headers)."""
        parts = urlsplit(self.url)
        scheme = "wss" if parts.scheme == "https" else "ws"
        query = urlencode({"token": self.token}) if self.token else ""
        return urlunsplit((scheme, parts.netloc, parts.path + "/ws", query, ""))

    def frames(self, *, open_timeout: float = 10.0) -> Iterator[dict[str, Any]]:
        """The frames of `WS /ws`, the snapshot first; blocks between frames. Close the iterator
        (or leave the `for` loop) to disconnect. `Unauthorized` when the server wants a token
        (of either role) that this client does not have."""
        try:
            ws = websockets.sync.client.connect(self.ws_url, open_timeout=open_timeout)
        except (OSError, TimeoutError, websockets.exceptions.WebSocketException) as e:
            raise _ws_error(self.ws_url, e) from None
        with ws:
            try:
                first = True
                for text in ws:
                    frame = _frame(text)
                    if first:
                        _check_first_frame(frame, self.token)
                        first = False
                    yield frame
            except websockets.exceptions.ConnectionClosedError as e:
                raise _ws_closed(self.url, e) from None

    async def aframes(self, *, open_timeout: float = 10.0) -> AsyncIterator[dict[str, Any]]:
        """The frames of `WS /ws` as an async iterator, the snapshot first; errors as `frames()`."""
        try:
            ws = await websockets.asyncio.client.connect(self.ws_url, open_timeout=open_timeout)
        except (OSError, TimeoutError, websockets.exceptions.WebSocketException) as e:
            raise _ws_error(self.ws_url, e) from None
        async with ws:
            try:
                first = True
                async for text in ws:
                    frame = _frame(text)
                    if first:
                        _check_first_frame(frame, self.token)
                        first = False
                    yield frame
            except websockets.exceptions.ConnectionClosedError as e:
                raise _ws_closed(self.url, e) from None

    def wait(
        self, job_id: int, *, on_frame: Callable[[dict[str, Any]], None] | None = None, timeout: float | None = None
    ) -> Job:
        """Follow a job until it has `finished` (ended, or stopped by a limit or a fault) and
        return it. `on_frame` sees every frame about this job: the websocket's `progress` and
        `job` frames, or, without a websocket, a `job` frame per poll. TimeoutError after `timeout` s."""
        deadline = None if timeout is None else time.monotonic() + timeout
        job_id = _job_id(job_id)
        try:
            ws = websockets.sync.client.connect(self.ws_url, open_timeout=10.0)
        except websockets.exceptions.InvalidStatus:
            return self._poll(job_id, on_frame, deadline)
        except (OSError, TimeoutError, websockets.exceptions.WebSocketException) as e:
            raise _ws_error(self.ws_url, e) from None
        with ws:
            # Subscribed first, then asked: a job that ends in between is not missed.
            job = self.job(job_id)
            if on_frame:
                on_frame({"type": "job", "job": job.to_json()})
            while not job.finished:
                try:
                    text = ws.recv(timeout=_until(deadline, QUIET_T))
                except TimeoutError:
                    _check(deadline, job_id)
                    job = self.job(job_id)
                    continue
                except websockets.exceptions.ConnectionClosed:
                    return self._poll(job_id, on_frame, deadline)
                frame = _frame(text)
                if frame.get("type") == "error":
                    # Watching needs a token this client lacks; reading the job does not.
                    return self._poll(job_id, on_frame, deadline)
                if frame.get("type") == "job":
                    if _frame_job_id(frame.get("job")) != job_id:
                        continue
                    job = Job.from_json(frame["job"])
                elif frame.get("job") != job_id:
                    continue
                if on_frame:
                    on_frame(frame)
            return job

    def _poll(self, job_id: int, on_frame: Callable[[dict[str, Any]], None] | None, deadline: float | None) -> Job:
        while True:
            job = self.job(job_id)
            if on_frame:
                on_frame({"type": "job", "job": job.to_json()})
            if job.finished:
                return job
            _check(deadline, job_id)
            time.sleep(_until(deadline, POLL_T))


def _params(params: Mapping[str, Any] | None) -> dict[str, Any] | None:
    if not params:
        return None
    return {k: (str(v).lower() if isinstance(v, bool) else v) for k, v in params.items() if v is not None}


def _error(r: httpx.Response) -> PrintServerError:
    try:
        body = r.json()
    except ValueError:
        body = {}
    detail = body.get("detail") if isinstance(body, dict) else None
    if not isinstance(detail, str):
        # FastAPI's own validation answers carry a list of {loc, msg}.
        detail = (json.dumps(detail) if detail is not None else r.text.strip()) or r.reason_phrase
    cls = _BY_STATUS.get(r.status_code, PrintServerError)
    return cls(r.status_code, detail, body if isinstance(body, dict) else None)


def _ws_error(url: str, e: Exception) -> Exception:
    if isinstance(e, websockets.exceptions.InvalidStatus):
        status = e.response.status_code
        return _BY_STATUS.get(status, PrintServerError)(status, f"the websocket {url} was refused")
    return ServerUnreachable(url, str(e) or type(e).__name__)


def _check_first_frame(frame: dict[str, Any], token: str | None) -> None:
    """A server with tokens greets a client that sent none with an `error` frame instead of the
    snapshot (then waits for an auth message): say so at once, as HTTP's 401 would."""
    if frame.get("type") == "error":
        hint = "" if token else "watching needs a token (--token or PRINTSERVER_TOKEN): "
        raise Unauthorized(401, hint + str(frame.get("detail") or "the websocket refused this client"))


def _ws_closed(url: str, e: websockets.exceptions.ConnectionClosed) -> Exception:
    # 4401 is the websocket's 401: a missing or unknown token.
    if e.rcvd is not None and e.rcvd.code == 4401:
        return Unauthorized(401, f"the websocket refused the token: {e.rcvd.reason}")
    return ServerUnreachable(url, f"the websocket closed: {e}")


def _frame(text: str | bytes) -> dict[str, Any]:
    try:
        frame = json.loads(text)
    except ValueError:
        raise PrintServerError(200, "the websocket sent a frame that is not JSON") from None
    if not isinstance(frame, dict):
        raise PrintServerError(200, "the websocket sent a frame that is not a JSON object")
    return frame


def _frame_job_id(job: Any) -> int | None:
    return job.get("id") if isinstance(job, dict) else None


def _job_id(job_id: Any) -> int:
    try:
        n = int(job_id)
    except (TypeError, ValueError):
        raise ClientError(f"job id {job_id!r}: it must be a whole number") from None
    if n < 1 or str(n) != str(job_id).strip().lstrip("+"):
        raise ClientError(f"job id {job_id!r}: it must be a whole number from 1")
    return n


def _name(name: str, what: str = "printer name") -> str:
    if not name or "/" in name:
        raise ClientError(f"{what} {name!r}: it must be a non-empty name without '/'")
    return name


def _until(deadline: float | None, cap: float) -> float:
    if deadline is None:
        return cap
    return max(0.0, min(cap, deadline - time.monotonic()))


def _check(deadline: float | None, job_id: int) -> None:
    if deadline is not None and time.monotonic() >= deadline:
        raise TimeoutError(f"job {job_id} has not finished in the time given")
