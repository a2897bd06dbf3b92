"""The service layer's refusals: each says why, and the API maps each kind to its status code."""

from __future__ import annotations

from typing import Any

from printserver.jobdoc import JobError

RETRY_AFTER_T = 5  # s a client is told to wait after a 503 (Busy)


class SpoolError(Exception):
    def __init__(self, detail: str, **extra: Any) -> None:
        super().__init__(detail)
        self.detail = detail
        self.extra = extra


class NotFound(SpoolError):
    """No such job or printer (404)."""


class Conflict(SpoolError):
    """The operation is not allowed in the current state (409); `extra` carries that state."""


class Busy(SpoolError):
    """The server cannot take the request now (503): too many checks waiting, one that took too
    long, or the spool cannot store it. The client may try again later."""


class Refused(SpoolError):
    """A job document or a request value that cannot be accepted (422)."""


def refused(e: JobError) -> Refused:
    """A refused job document, every problem named by its place."""
    return Refused(
        "; ".join(f"{w}: {r}" for w, r in e.errors),
        where=e.where,
        reason=e.reason,
        errors=[{"where": w, "reason": r} for w, r in e.errors],
    )
