"""Helper processes: CPU-heavy work (decoding, validating and planning a job, its dry run, a G-code
conversion) runs outside the server process, so that it never holds the server's interpreter: the
event loop keeps answering and the supervisor's threads keep reading every worker's heartbeat.

`Helper` is one spawned process with its own pipe. It holds only its end, so when the server dies
(even by SIGKILL) the helper reads EOF and exits instead of lingering; mid-call, when it reads
nothing, the kernel kills it (`printserver.worker.children`). It leaves the server's process
group, as the workers do. A sender thread feeds the pipe (a big
document never blocks the caller), a reader thread resolves each call's future; a helper that
dies fails what it had not finished. A call names a module-level function (`"module:function"`),
which the helper imports on first use.

An answer comes back in parts (`_Parts`): a big job's plan is pickled straight into the pipe, never
whole into one buffer of the helper, whose address space the door bounds.

`Door` is the pool the request path uses: a few helpers, each call on the least busy one, a bound
on the time a call may take (the helper is killed and replaced: the work it was doing is
unbounded) and a bound on the calls waiting, beyond which the server answers 503 at once.
"""

from __future__ import annotations

import gc
import importlib
import multiprocessing as mp
import os
import pickle
import queue
import resource
import signal
import threading
import time
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from itertools import count
from multiprocessing.reduction import ForkingPickler
from typing import Any

from printserver.errors import Busy, Refused
from printserver.worker import children

_CTX = mp.get_context("spawn")
# The door's helpers yield to the server process (its reads, its supervisor threads) on a machine
# with few cores, once they have imported what they need at full priority (on a loaded host a
# niced import made the first submission wait for seconds). The dry-run helper
# (printserver.dry_runs) is niced further, below them.
DOOR_NICE = 5
PART_BYTES = 1 << 20  # an answer goes back in messages of up to this size (`_Parts`)


class HelperDied(RuntimeError):
    """The helper process ended before it answered."""


class Helper:
    """One helper process running calls one after the other."""

    def __init__(self, name: str, *, nice: int = 0, memory_bytes: int | None = None) -> None:
        self.started_t = time.monotonic()
        self._conn, child = _CTX.Pipe(duplex=True)
        self._proc = _CTX.Process(target=_helper_main, args=(child, nice, memory_bytes), name=name, daemon=True)
        children.start(self._proc)
        child.close()
        self._out = Outgoing(self._conn, f"{name}-send")
        self._open: dict[int, Future] = {}
        self._lock = threading.Lock()
        self._ids = count(1)
        self._ended = False  # its reader has failed what was open: a later call fails at once
        threading.Thread(target=self._recv_loop, name=f"{name}-recv", daemon=True).start()

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    @property
    def load(self) -> int:
        """Calls sent and not yet answered."""
        with self._lock:
            return len(self._open)

    def call(self, fn: str, *args: Any) -> Future:
        """Run `fn(*args)` in the helper; the future holds its result, or its exception (a
        `Refused` keeps its detail and fields; any other error arrives as a RuntimeError)."""
        fut: Future = Future()
        fut.started = threading.Event()  # type: ignore[attr-defined]  # the helper has begun it
        with self._lock:
            if self._ended:
                fut.started.set()  # type: ignore[attr-defined]
                fut.set_exception(self._died())
                return fut
            call_id = next(self._ids)
            self._open[call_id] = fut
        self._out.put((call_id, fn, args))
        return fut

    def close(self, timeout: float = 2.0) -> None:
        """Finish what was sent, then end; killed after `timeout`."""
        self._out.put(None)
        self._proc.join(timeout)
        if self._proc.is_alive():
            self.kill()

    def kill(self) -> None:
        self._proc.kill()

    def _recv_loop(self) -> None:
        while True:
            try:
                call_id, kind, payload = self._conn.recv()
                if kind == "parts":
                    kind, payload = _loads(_recv_parts(self._conn))
            except (EOFError, OSError):
                break
            with self._lock:
                fut = self._open.get(call_id) if kind == "started" else self._open.pop(call_id, None)
            if fut is None:
                continue
            fut.started.set()
            if kind == "started":
                continue
            if kind == "ok":
                fut.set_result(payload)
            elif kind == "refused":
                detail, extra = payload
                fut.set_exception(Refused(detail, **extra))
            else:
                fut.set_exception(RuntimeError(payload))
        self._out.close()
        self._proc.join(5.0)
        with self._lock:
            left, self._open, self._ended = list(self._open.values()), {}, True
        for fut in left:
            fut.started.set()
            fut.set_exception(self._died())

    def _died(self) -> HelperDied:
        return HelperDied(f"its helper process ended (exit code {self._proc.exitcode})")


class Outgoing:
    """A helper's pipe, written by a thread of its own: what `put` queues goes down the pipe (a big
    document never blocks its caller) until None, sent last (the helper ends, its reader sees
    EOF), or a broken pipe. `close`, once the helper's end has closed, closes the pipe after that
    thread has let go of it: closed under a send, the pipe's file descriptor could be reused by
    another file before the send's next write, which would land there."""

    def __init__(self, conn, name: str) -> None:
        self.conn = conn
        self._todo: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, task: Any) -> None:
        self._todo.put(task)

    def close(self) -> None:
        self._todo.put(None)
        self._thread.join()  # its sends to the helper's closed end fail at once
        self.conn.close()

    def _run(self) -> None:
        while True:
            task = self._todo.get()
            try:
                self.conn.send(task)
            except (OSError, ValueError):
                return
            if task is None:
                return


class _Parts:
    """The file a helper pickles its answer into: what it is given goes down the pipe in messages
    of at most PART_BYTES, so that no buffer of the whole pickle (a big plan's: 100 MB and more)
    is needed in the helper, whose address space is bounded."""

    def __init__(self, conn) -> None:
        self.conn = conn
        self.buf = bytearray()

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        if len(self.buf) + len(view) <= PART_BYTES:
            self.buf += view
            return len(view)
        self.flush()
        for i in range(0, len(view), PART_BYTES):
            self.conn.send_bytes(view[i : i + PART_BYTES])
        return len(view)

    def flush(self) -> None:
        if self.buf:
            self.conn.send_bytes(self.buf)
            self.buf = bytearray()


def _send_parts(conn, call_id: int, answer: tuple[str, Any]) -> None:
    conn.send((call_id, "parts", None))
    parts = _Parts(conn)
    ForkingPickler(parts, pickle.HIGHEST_PROTOCOL).dump(answer)  # zero-copy for the plan's arrays
    parts.flush()
    conn.send_bytes(b"")


def _loads(data: bytearray) -> Any:
    # As in the helper, the collector would walk a big plan's objects again and again as they
    # arrive (half of a 200 000-move plan's unpickling); it waits, unless something else stopped it.
    collecting = gc.isenabled()
    gc.disable()
    try:
        return pickle.loads(data)
    finally:
        if collecting:
            gc.enable()


def _recv_parts(conn) -> bytearray:
    data = bytearray()
    while part := conn.recv_bytes():
        data += part
    return data


def _helper_main(conn, nice: int, memory_bytes: int | None) -> None:
    """The helper process: run each call it is sent until EOF. Errors travel as text, a Refused
    as its detail and fields: exceptions with keyword fields do not survive pickling."""
    if nice:
        os.nice(nice)
    if memory_bytes is not None:
        # A job too big to check fails here with MemoryError (a clear refusal), not the machine.
        resource.setrlimit(resource.RLIMIT_AS, (memory_bytes, memory_bytes))
    # Killed outright when the server dies, even mid-call: a helper holds no machine.
    children.detach(signal.SIGKILL)
    while True:
        try:
            if not conn.poll(1.0):
                if not children.server_alive():
                    return
                continue
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        call_id, fn, args = task
        try:
            conn.send((call_id, "started", None))
        except (OSError, ValueError):
            return
        # A call makes objects by the hundred thousand (a big job's document, path and plan) and
        # lets them all go at its end: the cyclic collector would walk them again and again as they
        # pile up (a third of a 200 000-move check's CPU), so it waits until the answer is sent.
        gc.disable()
        try:
            module, _, name = fn.partition(":")
            out: tuple[str, Any] = ("ok", getattr(importlib.import_module(module), name)(*args))
        except Refused as e:
            out = ("refused", (e.detail, e.extra))
        except MemoryError:
            out = ("error", "it needs more memory than a check at the door may use")
        except RecursionError:
            out = ("refused", ("(document): nested too deeply", {"where": "(document)", "reason": "nested too deeply"}))
        except Exception as e:  # a fault in one call must not take later calls down
            out = ("error", f"{type(e).__name__}: {e}")
        del task, args
        try:
            _send_parts(conn, call_id, out)
        except (OSError, ValueError):
            return
        finally:
            del out  # not held while the next call runs: a big job's plan is most of a helper's memory
            gc.enable()


class Door:
    """The request path's pool of helpers (see the module docstring)."""

    def __init__(
        self, size: int, *, timeout_t: float, max_waiting: int, memory_bytes: int | None, warm: str | None = None
    ) -> None:
        if size < 1:
            raise ValueError(f"the door needs at least one helper, got {size}")
        self.size, self.timeout_t, self.max_waiting = size, timeout_t, max_waiting
        self.memory_bytes = memory_bytes
        self.warm = warm  # a function each new helper runs first (imports), off any request's clock
        self._helpers: list[Helper] = []
        self._warming: dict[Helper, Future] = {}
        self._lock = threading.Lock()
        self._calls = 0
        self._closed = False

    def start(self) -> None:
        """Spawn the first helper now, so that the first request does not wait for it. The others
        follow when requests find every helper busy: helpers importing at once at start-up would
        slow each other on a machine with few cores."""
        with self._lock:
            self._closed = False
            if not self._helpers:
                self._helpers.append(self._new(0))

    @property
    def ready(self) -> bool:
        """A helper is up and warmed: a check now costs only itself."""
        with self._lock:
            return any(h.alive and (h not in self._warming or self._warming[h].done()) for h in self._helpers)

    def _new(self, n: int) -> Helper:
        helper = Helper(f"door-{n}", memory_bytes=self.memory_bytes)
        if self.warm is not None:
            self._warming[helper] = helper.call(self.warm, DOOR_NICE)
        return helper

    def _pick(self) -> Helper:
        with self._lock:
            if self._closed:
                raise Busy("the server is shutting down")
            if self._calls >= self.size + self.max_waiting:
                raise Busy(f"the server is checking {self._calls} requests already; try again shortly")
            self._calls += 1
            for n, h in enumerate(self._helpers):
                if not h.alive:
                    self._helpers[n] = self._new(n)
            # Busy with requests, not still warming up: a second start-up at once would slow the first.
            self._warming = {h: f for h, f in self._warming.items() if not f.done()}
            if len(self._helpers) < self.size and not self._warming and all(h.load for h in self._helpers):
                self._helpers.append(self._new(len(self._helpers)))
            return min(self._helpers, key=lambda h: h.load)

    def run(self, fn: str, *args: Any, what: str = "the job") -> Any:
        """`fn(*args)` in a helper; blocks the calling thread (never the event loop) until done."""
        helper = self._pick()
        try:
            fut = helper.call(fn, *args)
            # The limit is on the check itself, not on the wait behind the calls (or the helper's
            # start-up) ahead of it; that wait is bounded by their limits in turn.
            fut.started.wait(self.timeout_t * (self.max_waiting + 2))
            try:
                return fut.result(self.timeout_t)
            except FutureTimeout:
                helper.kill()
                with self._lock:
                    if not self._closed and helper in self._helpers:
                        self._helpers[self._helpers.index(helper)] = self._new(self._helpers.index(helper))
                raise Busy(
                    f"checking {what} took longer than the server's limit of {self.timeout_t:g} s; "
                    "make it smaller or split it"
                ) from None
            except HelperDied as e:
                raise Busy(f"checking {what} failed: {e}") from None
            except RuntimeError as e:
                raise Refused(f"{what} cannot be checked: {e}") from None
        finally:
            with self._lock:
                self._calls -= 1

    def close(self) -> None:
        with self._lock:
            self._closed = True
            helpers, self._helpers = self._helpers, []
            self._warming = {}
        for h in helpers:
            h.kill()
