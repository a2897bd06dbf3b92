"""Fan-out of live frames from the service layer (any thread) to asyncio subscribers."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass

from printserver.contract import EventFrame, JobFrame, ProgressFrame, ValidationFrame


@dataclass(frozen=True, slots=True)
class PrinterChanged:
    """A printer's state changed. Not a frame: its `printer` frame carries the whole resource,
    which costs a look at the queue, so the websocket builds it only while someone watches."""

    printer: str


Published = ProgressFrame | JobFrame | EventFrame | ValidationFrame | PrinterChanged


class Broker:
    """Fan-out of frames to asyncio subscribers; `publish` may be called from any thread.

    A slow subscriber loses its oldest frames rather than holding up the spooler.
    """

    def __init__(self) -> None:
        self._loop: asyncio.AbstractEventLoop | None = None
        self._subs: set[asyncio.Queue] = set()

    def attach(self, loop: asyncio.AbstractEventLoop | None) -> None:
        self._loop = loop

    def subscribe(self, maxsize: int = 1000) -> asyncio.Queue:
        """A queue of frames; call on the event loop, and `unsubscribe` it when done."""
        q: asyncio.Queue = asyncio.Queue(maxsize)
        self._subs.add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        self._subs.discard(q)

    def publish(self, frame: Published) -> None:
        loop = self._loop
        if loop is None or not self._subs or loop.is_closed():
            return
        loop.call_soon_threadsafe(self._deliver, frame)

    def _deliver(self, frame: Published) -> None:
        for q in tuple(self._subs):
            if q.full():
                q.get_nowait()
            q.put_nowait(frame)
