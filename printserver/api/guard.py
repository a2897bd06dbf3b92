"""Cross-site requests: without tokens, any web page a browser shows could otherwise drive the
machine, by a form or a `fetch` to the server on the operator's own machine, or by a DNS name that
rebinds to it.

`CrossSiteGuard` (ASGI middleware, before every route, the websocket included) refuses:
- a `Host` that is not one the server answers to (400): an IP address (a rebinding attack needs a
  DNS name), `localhost` and `*.localhost`, the `--host` the server listens on, and the names in
  `allowed_hosts` (`PRINTSERVER_ALLOWED_HOSTS`; `*` allows any);
- on a changing request (POST, PUT, PATCH, DELETE) and on the websocket, an `Origin` that is
  neither the server's own (the same scheme-less host and port as `Host`) nor in `allowed_origins`
  (`PRINTSERVER_ALLOWED_ORIGINS`, exact `scheme://host[:port]`; `*` allows any) (403; `Origin: null`
  too). A request without `Origin` is not a browser's cross-site request and passes;
- on a changing request, a body or a `Content-Type` that is not JSON (415): a form or `text/plain`
  is what a page may send cross-site without asking. `POST /gcode` takes text.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Iterable

from fastapi.responses import JSONResponse

CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
TEXT_ROUTES = frozenset({"/gcode"})  # routes whose body is text, not JSON


def _split_host(host: str) -> str:
    """The name or address of a Host header value, without the port."""
    if host.startswith("["):
        return host[1:].partition("]")[0]
    return host.rpartition(":")[0] if host.count(":") == 1 else host


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def not_json(kind: str) -> dict:
    """The answer's body for a request whose body is not said to be JSON (`kind`: its media type)."""
    got = f"the request says {kind!r}" if kind else "the request has no Content-Type"
    reason = f"this route takes a JSON body: send Content-Type: application/json ({got})"
    return {"detail": f"body: {reason}", "where": "body", "errors": [{"where": "body", "reason": reason}]}


def _is_json(content_type: str) -> bool:
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or (media.startswith("application/") and media.endswith("+json"))


class CrossSiteGuard:
    def __init__(
        self,
        app,
        *,
        allowed_hosts: Iterable[str] = (),
        allowed_origins: Iterable[str] = (),
        listen_host: str | None = None,
    ) -> None:
        self.app = app
        self.hosts = {h.strip().lower() for h in allowed_hosts if h.strip()}
        if listen_host:
            self.hosts.add(listen_host.lower())
        self.origins = {o.strip().rstrip("/").lower() for o in allowed_origins if o.strip()}

    def host_allowed(self, host: str) -> bool:
        name = _split_host(host).lower().rstrip(".")
        return (
            "*" in self.hosts
            or _is_ip(name)
            or name == "localhost"
            or name.endswith(".localhost")
            or name in self.hosts
        )

    def origin_allowed(self, origin: str, host: str) -> bool:
        origin = origin.strip().rstrip("/").lower()
        if "*" in self.origins or origin in self.origins:
            return True
        scheme, sep, rest = origin.partition("://")
        return bool(sep) and scheme in ("http", "https", "ws", "wss") and rest == host.lower()

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers") or ()}
        host = headers.get("host")
        problem = None
        if host is not None and not self.host_allowed(host):
            problem = (
                400,
                f"Host {host!r} is not a name this server answers to (a DNS rebinding guard); "
                "add it to PRINTSERVER_ALLOWED_HOSTS",
            )
        elif scope["type"] == "websocket" or scope["method"] in CHANGING:
            origin = headers.get("origin")
            if origin is not None and not self.origin_allowed(origin, host or ""):
                problem = (
                    403,
                    f"Origin {origin!r} may not change anything here nor watch it: only the "
                    "server's own pages and PRINTSERVER_ALLOWED_ORIGINS may",
                )
            elif scope["type"] == "http" and scope["path"] not in TEXT_ROUTES:
                ctype = headers.get("content-type")
                has_body = headers.get("content-length", "0") != "0" or "transfer-encoding" in headers
                if (ctype is not None and not _is_json(ctype)) or (ctype is None and has_body):
                    problem = (415, not_json((ctype or "").split(";", 1)[0].strip().lower()))
        if problem is None:
            return await self.app(scope, receive, send)
        status, body = problem
        if isinstance(body, str):
            body = {"detail": body}
        if scope["type"] == "websocket":
            # Closed before the handshake is accepted: the client sees HTTP 403.
            await send({"type": "websocket.close", "code": 1008, "reason": body["detail"][:120]})
            return
        await JSONResponse(body, status_code=status)(scope, receive, send)
