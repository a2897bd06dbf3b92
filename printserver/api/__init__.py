"""The print server's HTTP API: `create_app(Settings(...))`; `printserver serve` runs it."""

from printserver.api.app import Settings, create_app

__all__ = ["Settings", "create_app"]
