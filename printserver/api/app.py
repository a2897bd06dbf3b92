"""The app factory: `create_app(settings)` builds the FastAPI app of the print server.

The spooler (and its store) exist as soon as the app does; the lifespan starts the workers and
attaches the live-frame broker to the server's event loop. More routers (the websocket, the
monitor page) are added with `app.include_router(...)`; they reach the spooler through
`printserver.api.deps.get_spooler` and its `broker`.
"""

from __future__ import annotations

import asyncio
import logging
import uuid
from collections.abc import Mapping
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from fastapi_offline import FastAPIOffline
from pydantic import TypeAdapter
from starlette.requests import ClientDisconnect

from printserver.api.auth import AuthError, Role
from printserver.api.guard import CrossSiteGuard, not_json
from printserver.api.routers import jobs, monitor, printers, validations, ws
from printserver.config import PrinterConfig
from printserver.contract import CLIENT_MESSAGE, FRAME
from printserver.errors import RETRY_AFTER_T, Busy, Conflict, NotFound, SpoolError
from printserver.fleet.protocol import FleetSettings
from printserver.spooler import DOOR_HELPERS, DOOR_TIMEOUT_T, Spooler, door_pool
from printserver.store import Store, StoreError

# A line move is about 50 bytes: 16 MB holds more moves than a printer's default max_moves, and
# bounds what one request can make the door decode.
log = logging.getLogger(__name__)
DEFAULT_MAX_BODY = 16 * 1024 * 1024
DEFAULT_MAX_WS_CLIENTS = 200


@dataclass(slots=True)
class Settings:
    printers: list[PrinterConfig]
    data_dir: Path
    tokens: Mapping[str, Role] = field(default_factory=dict)
    max_body_bytes: int = DEFAULT_MAX_BODY
    start_workers: bool = True  # False: a spool without machines (jobs wait in the queue)
    default_printer: str | None = None  # where a job without `printer` goes when there are several
    fleet: FleetSettings | None = None  # the MQTT broker of `serve --mqtt`, else no fleet
    door_helpers: int = DOOR_HELPERS  # helper processes checking submitted documents
    door_timeout_t: float = DOOR_TIMEOUT_T  # s one check may take before the answer is 503
    # Cross-site guard (printserver.api.guard): names besides IP addresses and localhost that
    # `Host` may give, origins besides the server's own that may change things or watch.
    allowed_hosts: tuple[str, ...] = ()
    allowed_origins: tuple[str, ...] = ()
    listen_host: str | None = None  # the --host the server listens on, a name it answers to
    max_ws_clients: int = DEFAULT_MAX_WS_CLIENTS  # open websockets; more are closed with 1013

    @property
    def database(self) -> Path:
        return Path(self.data_dir) / "spool.db"

    @property
    def trace_dir(self) -> Path:
        """Where the workers write each job's trace, `JOB.csv` (`GET /jobs/{id}/trace`)."""
        return Path(self.data_dir) / "traces"

    @property
    def log_file(self) -> Path:
        """The server's log of job life and faults, JSON lines (`GET /log`)."""
        return Path(self.data_dir) / "printserver.log"


class BodyLimit:
    """Refuse request bodies over `max_bytes` with 413, by Content-Length or while streaming."""

    def __init__(self, app, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = dict(scope.get("headers") or ()).get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_bytes):
            return await _too_large(send, self.max_bytes)
        seen = 0
        started = False

        async def limited_receive():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    raise _TooLarge
            return msg

        async def tracking_send(msg):
            nonlocal started
            started = started or msg["type"] == "http.response.start"
            await send(msg)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _TooLarge:
            if not started:
                await _too_large(send, self.max_bytes)


class _TooLarge(Exception):
    pass


async def _too_large(send, max_bytes: int) -> None:
    resp = JSONResponse(
        {"detail": f"the request body is larger than the server's limit of {max_bytes} bytes"}, status_code=413
    )
    await send({"type": "http.response.start", "status": 413, "headers": resp.raw_headers})
    await send({"type": "http.response.body", "body": resp.body})


def _spool_error(request: Request, exc: SpoolError) -> JSONResponse:
    if isinstance(exc, Busy):
        return JSONResponse(
            {"detail": exc.detail, **exc.extra}, status_code=503, headers={"Retry-After": str(RETRY_AFTER_T)}
        )
    status = 404 if isinstance(exc, NotFound) else 409 if isinstance(exc, Conflict) else 422
    return JSONResponse({"detail": exc.detail, **exc.extra}, status_code=status)


def _store_error(request: Request, exc: StoreError) -> JSONResponse:
    return JSONResponse(
        {"detail": f"the spool cannot store this now: {exc}"},
        status_code=503,
        headers={"Retry-After": str(RETRY_AFTER_T)},
    )


def _too_deep(request: Request, exc: RecursionError) -> JSONResponse:
    return JSONResponse(
        {"detail": "(request): nested too deeply", "where": "(request)", "reason": "nested too deeply"}, status_code=422
    )


def _internal_error(request: Request, exc: Exception) -> JSONResponse:
    """The last resort: a fault of ours, answered in JSON with an id that finds its traceback in
    the log."""
    request_id = uuid.uuid4().hex[:16]
    log.error("request %s (%s %s) failed", request_id, request.method, request.url.path, exc_info=exc)
    return JSONResponse(
        {"detail": f"internal error: the server's log has it under request id {request_id}", "request_id": request_id},
        status_code=500,
        headers={"X-Request-Id": request_id},
    )


def _client_left(request: Request, exc: ClientDisconnect) -> Response:
    """A client that hung up while sending its body (a tab closed mid-upload, a Ctrl-C): no fault of
    ours, so no traceback in the log, and the answer goes nowhere."""
    log.info("request (%s %s): the client left before its body had arrived", request.method, request.url.path)
    return Response(status_code=400)


def _auth_error(request: Request, exc: AuthError) -> JSONResponse:
    headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
    return JSONResponse({"detail": exc.detail}, status_code=exc.status, headers=headers)


def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if kind != "application/json" and any(tuple(e.get("loc", ()))[:1] == ("body",) for e in exc.errors()):
        # FastAPI reads a JSON body only when told it is JSON (curl -d sends a form's type).
        return JSONResponse(not_json(kind), status_code=422)
    errors = [
        {
            "where": ".".join(str(x) for x in e.get("loc", ()) if x != "body") or "(request)",
            "reason": e.get("msg", "invalid"),
        }
        for e in exc.errors()
    ]
    return JSONResponse(
        {"detail": "; ".join(f"{e['where']}: {e['reason']}" for e in errors), "errors": errors}, status_code=422
    )


_REF = "#/components/schemas/{model}"
# OpenAPI has no place for a websocket route: its frames and messages go among the schemas, under
# these names, and the `live` tag points at them.
_WS_SCHEMAS: dict[str, TypeAdapter] = {"WsFrame": FRAME, "WsClientMessage": CLIENT_MESSAGE}
_LIVE_TAG = {
    "name": "live",
    "description": "`WS /ws`: live frames. Every frame the server sends is a "
    "`WsFrame`, every message a client may send a `WsClientMessage` (see the schemas).",
}


def _openapi(app: FastAPI) -> dict[str, Any]:
    """The app's OpenAPI document with the websocket's frames and messages among its schemas."""
    if app.openapi_schema is None:
        doc = get_openapi(
            title=app.title, version=app.version, description=app.description, routes=app.routes, tags=[_LIVE_TAG]
        )
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        for name, adapter in _WS_SCHEMAS.items():
            schema = adapter.json_schema(ref_template=_REF, mode="serialization")
            for model, sub in schema.pop("$defs", {}).items():
                schemas.setdefault(model, sub)
            schemas[name] = schema
        app.openapi_schema = doc
    return app.openapi_schema


def create_app(settings: Settings, *, worker_factory: Any = None) -> FastAPI:
    """The print server app; `worker_factory` defaults to the real worker process supervisor."""
    if worker_factory is None and settings.start_workers:
        from printserver.worker.process import WorkerOptions
        from printserver.worker.supervisor import WorkerHandle

        # Each worker holds its printer's lock in the data directory: one worker per machine.
        options = WorkerOptions(lock_dir=str(settings.data_dir), trace_dir=str(settings.trace_dir))
        worker_factory = partial(WorkerHandle, options=options)
    spooler = Spooler(
        list(settings.printers),
        Store(settings.database),
        worker_factory=worker_factory if settings.start_workers else None,
        door=door_pool(settings.door_helpers, settings.door_timeout_t),
        default_printer=settings.default_printer,
        log_path=settings.log_file,
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        spooler.broker.attach(asyncio.get_running_loop())
        spooler.start()
        fleet = None
        if settings.fleet is not None:
            from printserver.fleet.node import FleetNode

            fleet = app.state.fleet = FleetNode(
                settings.fleet, spooler, settings.printers, settings.tokens, settings.data_dir
            )
            await fleet.start()
        try:
            yield
        finally:
            # The store stays open with the app: a test client may run the lifespan more than once.
            spooler.stop()
            if fleet is not None:
                await fleet.stop()  # after the spooler: the jobs its stop aborted are published
            spooler.broker.attach(None)

    # /docs and /redoc from assets shipped in a package (fastapi-offline), not from a CDN: the
    # API's pages work on a shop floor without the internet.
    app = FastAPIOffline(
        title="Part Printer",
        version="0.1.0",
        lifespan=lifespan,
        description="A print server for machines: queue jobs of native geometry, watch them run.",
    )
    app.state.settings = settings
    app.state.spooler = spooler
    app.add_exception_handler(SpoolError, _spool_error)
    app.add_exception_handler(AuthError, _auth_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StoreError, _store_error)
    app.add_exception_handler(RecursionError, _too_deep)
    app.add_exception_handler(ClientDisconnect, _client_left)
    app.add_exception_handler(Exception, _internal_error)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    # Outermost: a cross-site request is refused before its body is read.
    app.add_middleware(
        CrossSiteGuard,
        allowed_hosts=settings.allowed_hosts,
        allowed_origins=settings.allowed_origins,
        listen_host=settings.listen_host,
    )
    app.include_router(jobs.router)
    app.include_router(printers.router)
    app.include_router(validations.router)
    app.include_router(ws.router)
    app.include_router(monitor.router)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app
