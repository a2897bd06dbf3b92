"""`printserver serve`: the spooler, one worker process per printer, and the HTTP API on uvicorn."""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Mapping
from pathlib import Path

from printserver.api.app import DEFAULT_MAX_BODY, DEFAULT_MAX_WS_CLIENTS, Settings, create_app
from printserver.api.auth import TokenError, tokens_from_env
from printserver.config import ConfigError, demo_printers, load_printer
from printserver.fleet.protocol import FleetError, FleetSettings
from printserver.store import StoreError

SHUTDOWN_GRACE_T = 3  # s open requests get after SIGTERM; the workers' controlled stop follows
STARTUP_FAILURE = 3  # the exit status of uvicorn.run when it cannot start (the port is taken)


def bind_host(host: str | None, tokens: dict) -> str:
    """Without tokens anyone who can connect may move the machine: then only this host may,
    unless --host says otherwise."""
    return host or ("0.0.0.0" if tokens else "127.0.0.1")


def max_body_from_env(environ: Mapping[str, str] = os.environ) -> int:
    """The request body limit: `PRINTSERVER_MAX_BODY_MB` (default 16)."""
    text = environ.get("PRINTSERVER_MAX_BODY_MB")
    if text is None:
        return DEFAULT_MAX_BODY
    try:
        mb = float(text)
    except ValueError:
        mb = math.nan
    if not (math.isfinite(mb) and mb > 0):
        raise ValueError(f"PRINTSERVER_MAX_BODY_MB must be a positive number of megabytes, got {text!r}")
    return int(mb * 1024 * 1024)


def max_ws_from_env(environ: Mapping[str, str] = os.environ) -> int:
    """The cap on live websocket clients: `PRINTSERVER_MAX_WS_CLIENTS` (default 200)."""
    text = environ.get("PRINTSERVER_MAX_WS_CLIENTS")
    if text is None:
        return DEFAULT_MAX_WS_CLIENTS
    if not text.strip().isdigit() or int(text) < 1:
        raise ValueError(f"PRINTSERVER_MAX_WS_CLIENTS must be a positive whole number, got {text!r}")
    return int(text)


def names_from_env(var: str, environ: Mapping[str, str] = os.environ) -> tuple[str, ...]:
    """A comma-separated list from the environment (`PRINTSERVER_ALLOWED_HOSTS`, `..._ORIGINS`)."""
    return tuple(x.strip() for x in environ.get(var, "").split(",") if x.strip())


def run_cli(args) -> int:
    import uvicorn

    try:
        printers = [load_printer(p) for p in args.printer] if args.printer else demo_printers()
        tokens = tokens_from_env()
        max_body = max_body_from_env()
        max_ws = max_ws_from_env()
        fleet = FleetSettings.from_cli(args.mqtt, args.site) if args.mqtt else None
    except (ConfigError, TokenError, FleetError, ValueError) as e:
        print(f"printserver serve: {e}", file=sys.stderr)
        return 2
    names = [p.name for p in printers]
    if len(set(names)) != len(names):
        print(f"printserver serve: two printers have the same name: {names}", file=sys.stderr)
        return 2
    if args.default_printer is not None and args.default_printer not in names:
        print(
            f"printserver serve: --default-printer {args.default_printer}: no such printer; the printers are "
            f"{', '.join(names)}",
            file=sys.stderr,
        )
        return 2
    host = bind_host(args.host, tokens)
    try:
        app = create_app(
            Settings(
                printers=printers,
                data_dir=Path(args.data),
                tokens=tokens,
                max_body_bytes=max_body,
                default_printer=args.default_printer,
                fleet=fleet,
                listen_host=host,
                allowed_hosts=names_from_env("PRINTSERVER_ALLOWED_HOSTS"),
                allowed_origins=names_from_env("PRINTSERVER_ALLOWED_ORIGINS"),
                max_ws_clients=max_ws,
            )
        )
    except StoreError as e:
        print(f"printserver serve: {e}", file=sys.stderr)
        return 2
    if fleet is not None and not tokens:
        print(
            "printserver serve: warning: --mqtt without tokens: whoever may publish on the broker may "
            "send jobs and commands (set PRINTSERVER_TOKENS, and the broker's ACL)",
            file=sys.stderr,
        )
    print(
        f"printserver: serving {', '.join(names)} on http://{host}:{args.port} "
        f"(spool {Path(args.data).resolve()}, log {app.state.settings.log_file.resolve()} and GET /log, "
        f"{'tokens required' if tokens else 'no tokens'})",
        file=sys.stderr,
        flush=True,
    )
    spooler = app.state.spooler

    class Server(uvicorn.Server):
        def handle_exit(self, sig, frame) -> None:
            # Before the graceful shutdown: no worker is restarted from the signal on, even one
            # that the same signal reached (a signal to a cgroup reaches every process).
            spooler.begin_shutdown()
            super().handle_exit(sig, frame)

    # Whatever is in flight, the shutdown completes: requests still open after this long are cut.
    server = Server(
        uvicorn.Config(app, host=host, port=args.port, log_level="warning", timeout_graceful_shutdown=SHUTDOWN_GRACE_T)
    )
    try:
        server.run()
    except KeyboardInterrupt:  # uvicorn raises a SIGINT again once it has shut down gracefully
        pass
    return 0 if server.started else STARTUP_FAILURE
