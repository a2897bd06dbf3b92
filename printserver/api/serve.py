"""`printserver serve`: the spooler, one worker process per printer, and the HTTP API on uvicorn."""

from __future__ import annotations

import sys
from pathlib import Path

from printserver.api.app import Settings, create_app
from printserver.api.auth import TokenError, tokens_from_env
from printserver.config import ConfigError, demo_printers, load_printer
from printserver.store import StoreError


def bind_host(host: str | None, tokens: dict) -> str:
    """Without tokens anyone who can connect may move the machine: then only this host may,
    unless --host says otherwise."""
    return host or ("0.0.0.0" if tokens else "127.0.0.1")


def run_cli(args) -> int:
    import uvicorn

    try:
        printers = [load_printer(p) for p in args.printer] if args.printer else demo_printers()
        tokens = tokens_from_env()
    except (ConfigError, TokenError) as e:
        print(f"printserver serve: {e}", file=sys.stderr)
        return 2
    names = [p.name for p in printers]
    if len(set(names)) != len(names):
        print(f"printserver serve: two printers have the same name: {names}", file=sys.stderr)
        return 2
    host = bind_host(args.host, tokens)
    try:
        app = create_app(Settings(printers=printers, data_dir=Path(args.data), tokens=tokens))
    except StoreError as e:
        print(f"printserver serve: {e}", file=sys.stderr)
        return 2
    print(f"printserver: serving {', '.join(names)} on http://{host}:{args.port} "
          f"(spool {Path(args.data).resolve()}, {'tokens required' if tokens else 'no tokens'})",
          file=sys.stderr, flush=True)
    uvicorn.run(app, host=host, port=args.port, log_level="warning")
    return 0
