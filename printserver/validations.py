"""Validations: IPP's Validate-Job as a resource of its own (`POST /validations`).

A long job's dry run takes a while (a 145 s program, tens of seconds on a loaded host): instead of
one HTTP request held open for all of it, the client starts a validation, follows its progress
(`GET /validations/{id}`, or `validation` frames on the websocket) and reads the report at the end.
The dry runs run one after the other in a helper process of their own (printserver.dry_runs), so
they never wait behind, nor delay, the dry runs of accepted jobs.

A dry run nobody waits for is stopped: a validation that no one has asked about (GET) for
`VALIDATION_IDLE_T` seconds ends `abandoned`, and `DELETE /validations/{id}` (or the client of
`POST /jobs?validate=true` going away) ends it `canceled`. The check runs when the helper reports
progress, so an idle server has no timer for it. Ended validations stay readable for
`VALIDATION_KEEP_T` seconds (at most `VALIDATIONS_KEPT` of them); they are not stored: a restart
forgets them.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from printserver.broker import Broker
from printserver.config import PrinterConfig
from printserver.contract import Validation, ValidationFrame, ValidationState
from printserver.dry_runs import REFUSED_PREFIX, STOPPED, DryRuns
from printserver.errors import NotFound

VALIDATION_IDLE_T = 10.0  # s without a GET after which a validation's dry run is stopped
VALIDATION_KEEP_T = 300.0  # s an ended validation stays readable
VALIDATIONS_KEPT = 100  # ended validations kept at most


@dataclass(slots=True)
class _Entry:
    resource: Validation
    seen_t: float  # monotonic: the last time a client asked about it
    ended_t: float | None = None


class Validations:
    def __init__(
        self,
        broker: Broker,
        *,
        iso: Callable[[float], str],
        clock: Callable[[], float] = time.time,
        idle_t: float = VALIDATION_IDLE_T,
    ) -> None:
        self._broker = broker
        self._iso = iso
        self._clock = clock
        self.idle_t = idle_t
        self._lock = threading.Lock()
        self._entries: dict[str, _Entry] = {}
        self._runs = DryRuns(self._done, self._progress)

    def start(self, name: str, printer: PrinterConfig, document: str, plan_file: str | None) -> Validation:
        """A validation of a job document on `printer`, its dry run of the door's plan (in
        `plan_file`, printserver.worker.plans; None: the door kept none, the dry run plans it)
        queued."""
        vid = secrets.token_hex(6)
        v = Validation(
            id=vid,
            name=name,
            printer=printer.name,
            state=ValidationState.QUEUED,
            progress=0.0,
            created_at=self._iso(self._clock()),
        )
        with self._lock:
            self._prune()
            self._entries[vid] = _Entry(v, time.monotonic())
        self._runs.submit(vid, printer, document, plan_file)
        self._publish(v)
        return v

    def get(self, vid: str) -> Validation:
        """The validation, and the sign that a client still waits for it."""
        with self._lock:
            e = self._entry(vid)
            e.seen_t = time.monotonic()
            return e.resource

    def cancel(self, vid: str, why: str = "canceled by the client") -> Validation:
        with self._lock:
            e = self._entry(vid)
            if e.resource.state.ended:
                return e.resource
            v = self._end(e, ValidationState.CANCELED, detail=why)
        self._runs.stop(vid)
        self._publish(v)
        return v

    def close(self, timeout: float = 2.0) -> None:
        """Stop the dry runs (`DryRuns.close`): the validations under way end `failed`."""
        self._runs.close(timeout)

    # --- the helper's reports (its reader thread) -------------------------------------------------

    def _progress(self, vid: str, fraction: float) -> None:
        frames = []
        with self._lock:
            e = self._entries.get(vid)
            if e is not None and not e.resource.state.ended:
                e.resource = e.resource.model_copy(
                    update={"state": ValidationState.RUNNING, "progress": max(0.0, min(1.0, float(fraction)))}
                )
                frames.append(e.resource)
            abandoned = self._abandoned()
        frames.extend(abandoned)
        for v in abandoned:
            self._runs.stop(v.id)
        for v in frames:
            self._publish(v)

    def _done(self, vid: str, report: dict[str, Any] | None, error: str | None) -> None:
        with self._lock:
            e = self._entries.get(vid)
            if e is None or e.resource.state.ended:
                return  # canceled or abandoned: its STOPPED answer changes nothing
            if report is not None:
                v = self._end(e, ValidationState.DONE, report=report, progress=1.0)
            elif error is not None and error.startswith(REFUSED_PREFIX):
                v = self._end(e, ValidationState.REFUSED, detail=error[len(REFUSED_PREFIX) :])
            else:
                v = self._end(e, ValidationState.FAILED, detail=error if error != STOPPED else "the dry run stopped")
        self._publish(v)

    # --- inside the lock --------------------------------------------------------------------------

    def _entry(self, vid: str) -> _Entry:
        e = self._entries.get(vid)
        if e is None:
            raise NotFound(f"no validation {vid!r} (ended validations are kept {VALIDATION_KEEP_T:g} s)")
        return e

    def _end(self, e: _Entry, state: ValidationState, **fields: Any) -> Validation:
        e.resource = e.resource.model_copy(update={"state": state, "ended_at": self._iso(self._clock()), **fields})
        e.ended_t = time.monotonic()
        return e.resource

    def _abandoned(self) -> list[Validation]:
        """End the validations nobody has asked about for idle_t seconds."""
        now = time.monotonic()
        out = []
        for e in self._entries.values():
            if not e.resource.state.ended and now - e.seen_t > self.idle_t:
                out.append(
                    self._end(
                        e, ValidationState.ABANDONED, detail=f"stopped: nobody asked about it for {self.idle_t:g} s"
                    )
                )
        return out

    def _prune(self) -> None:
        now = time.monotonic()
        ended = [k for k, e in self._entries.items() if e.ended_t is not None]
        drop = {k for k in ended if now - self._entries[k].ended_t > VALIDATION_KEEP_T}
        drop.update(ended[: max(0, len(ended) - VALIDATIONS_KEPT)])
        for k in drop:
            del self._entries[k]

    def _publish(self, v: Validation) -> None:
        self._broker.publish(ValidationFrame(printer=v.printer, validation=v))
