"""Server side of a printer's worker process: spawn it, talk to it, notice when it dies.

One `WorkerHandle` per printer. The worker is a multiprocessing *spawn* child (a fresh interpreter,
safe under uvicorn and threads) connected by one duplex pipe. Two threads of the handle do the
talking so that no caller ever blocks:

- the reader receives every message and hands it to `on_message`; at EOF (the worker died or
  closed its end) it joins the process, calls `on_exit(exitcode)` at once and, with
  `restart_on_exit`, spawns a fresh worker;
- the writer sends queued commands, and a Ping every `ping_interval_t` (the worker's heartbeat);
- a worker that says nothing (no Pong, nor anything else) for `heartbeat_timeout_t` is hung: it
  is killed, which the reader then sees as an exit. Only time in which the server itself ran
  counts: the reader waiting in `recv` with the pipe empty, and the writer sending its pings on
  time. A stalled server (a long call holding the interpreter, a reader busy in `on_message`)
  leaves unread Pongs in the pipe; that is the server's delay, not the worker's, and it must not
  kill a healthy worker and abort its job.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import multiprocessing as mp
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from printserver.config import PrinterConfig
from printserver.worker import children
from printserver.worker import protocol as P
from printserver.worker.process import WorkerOptions, worker_main


class WorkerStartError(RuntimeError):
    """The worker process did not come up (it died, or said nothing within the timeout)."""


log = logging.getLogger(__name__)
_CTX = mp.get_context("spawn")
_STOP = object()
_HANDLES = itertools.count()
STALL_T = 1.0  # s the writer may be late beyond its ping interval before the server counts as stalled


def _spread_cpu() -> int | None:
    """CPUs for successive workers, from the last one down: SCHED_FIFO workers pinned to one CPU
    would run their cycles (and spins) one after another, so the printers are spread out."""
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    return allowed[-1 - next(_HANDLES) % len(allowed)]


@dataclass(slots=True)
class _Generation:
    """One spawned worker. Only its reader thread waits on the process (two threads reaping one
    child race in waitpid and one of them loses the exit code)."""

    number: int
    proc: Any
    conn: Any
    cmds: queue.SimpleQueue
    ready: threading.Event = field(default_factory=threading.Event)
    exited: threading.Event = field(default_factory=threading.Event)
    exitcode: int | None = None
    last_pong: float = 0.0
    waiting_since: float | None = None  # the reader is in recv() since then; None while it works


class WorkerHandle:
    restart_on_exit: bool = True

    def __init__(
        self,
        printer: PrinterConfig,
        on_message: Callable[[P.WorkerMessage], None],
        on_exit: Callable[[int | None], None],
        *,
        options: WorkerOptions | None = None,
        ping_interval_t: float = 0.5,
        heartbeat_timeout_t: float = 10.0,
        start_timeout_t: float = 60.0,
    ) -> None:
        self.printer = printer
        self.on_message = on_message
        self.on_exit = on_exit
        options = options or WorkerOptions()
        if options.cpu is None:
            options = dataclasses.replace(options, cpu=_spread_cpu())
        self.options = options
        self.ping_interval_t = ping_interval_t
        self.heartbeat_timeout_t = heartbeat_timeout_t
        self.start_timeout_t = start_timeout_t
        self.restart_on_exit = type(self).restart_on_exit
        self.pid: int | None = None
        self.last_stats: dict[str, Any] = {}
        self.ready: P.Ready | None = None
        self.last_fault: str | None = None  # the worker's last fault event, e.g. why it died
        self.restarts = 0
        self._crash_streak = 0
        self._gen: _Generation | None = None
        self._stopping = False
        self._lock = threading.Lock()

    @property
    def alive(self) -> bool:
        g = self._gen
        return g is not None and g.ready.is_set() and not g.exited.is_set()

    # --- public API ---------------------------------------------------------------------------

    def start(self) -> None:
        """Spawn the worker; returns once it said Ready. Raises WorkerStartError otherwise."""
        self._stopping = False
        self._spawn()

    def send(self, cmd: P.ServerCommand) -> None:
        """Queue a command for the worker; never blocks. Dropped when no worker is up."""
        g = self._gen
        if g is not None and not g.exited.is_set():
            g.cmds.put(cmd)

    def shut_down(self) -> None:
        """Ask the worker to shut down (a running job is canceled with a controlled stop), without
        waiting: `stop` waits. No restart follows."""
        with self._lock:
            # Under the lock a restart under way has either spawned (and is stopped here) or
            # sees `_stopping` and spawns nothing.
            self._stopping = True
            g = self._gen
        if g is not None:
            g.cmds.put(P.Shutdown())

    def stop(self, timeout: float = 5.0) -> None:
        """`shut_down`, then wait for the worker, and kill it when it does not go in time.
        on_exit is called; no restart follows."""
        self.shut_down()
        g = self._gen
        if g is None:
            return
        if not g.exited.wait(timeout):
            g.proc.kill()
            g.exited.wait(5.0)

    # --- internals ----------------------------------------------------------------------------

    def _spawn(self) -> None:
        with self._lock:
            if self._stopping:
                return
            number = self._gen.number + 1 if self._gen is not None else 1
            parent, child = _CTX.Pipe(duplex=True)
            proc = _CTX.Process(
                target=worker_main,
                name=f"worker-{self.printer.name}",
                args=(self.printer.model_dump(mode="python"), child, self.options),
                daemon=True,
            )
            g = _Generation(number, proc, parent, queue.SimpleQueue(), last_pong=time.monotonic())
            self.ready = None
            children.start(proc)  # on the thread that lives as long as the server
            child.close()  # the worker's end lives only in the worker, so its death gives EOF here
            self._gen, self.pid = g, proc.pid
        threading.Thread(target=self._reader, args=(g,), daemon=True, name=f"worker-{self.printer.name}-reader").start()
        threading.Thread(target=self._writer, args=(g,), daemon=True, name=f"worker-{self.printer.name}-writer").start()
        if not g.ready.wait(self.start_timeout_t):
            proc.kill()
            g.exited.wait(5.0)
            raise WorkerStartError(
                f"worker of printer {self.printer.name} did not say Ready within "
                f"{self.start_timeout_t} s (exit code {g.exitcode})"
            )
        if g.exited.is_set() and self.ready is None:
            why = f": {self.last_fault}" if self.last_fault else ""
            raise WorkerStartError(f"worker of printer {self.printer.name} died at start (exit code {g.exitcode}){why}")

    def _reader(self, g: _Generation) -> None:
        spawned_at = time.monotonic()
        conn = g.conn
        while True:
            g.waiting_since = time.monotonic()
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            g.waiting_since = None
            g.last_pong = time.monotonic()  # anything from the worker shows it alive
            if isinstance(msg, P.Pong):
                self.last_stats = msg.stats
            elif isinstance(msg, P.Ready):
                self.ready = msg
                g.ready.set()
            elif isinstance(msg, P.Event) and msg.kind == "fault":
                self.last_fault = msg.message
            try:
                self.on_message(msg)
            except Exception as e:  # a callback bug must not take the worker's link down
                log.exception("worker %s: on_message failed: %r", self.printer.name, e)
        g.proc.join(5.0)
        if g.proc.exitcode is None:  # it closed the pipe but lives on: it is not ours any more
            g.proc.kill()
            g.proc.join(5.0)
        g.exitcode = g.proc.exitcode
        conn.close()
        g.cmds.put(_STOP)
        was_ready = g.ready.is_set()
        g.exited.set()
        g.ready.set()  # wake a start() waiting on a worker that died at birth
        if g is not self._gen:
            return
        self.pid = None
        if not self._stopping:
            log.warning("worker %s exited with code %s", self.printer.name, g.exitcode)
        try:
            self.on_exit(g.exitcode)
        except Exception as e:
            log.exception("worker %s: on_exit failed: %r", self.printer.name, e)
        # a worker that died before Ready is start()'s error to report, not one to respawn
        if self.restart_on_exit and not self._stopping and was_ready:
            self.restarts += 1
            if time.monotonic() - spawned_at > 30.0:
                self._crash_streak = 0
            self._crash_streak += 1
            # a worker that keeps dying at once would otherwise respawn in a tight loop
            time.sleep(min(5.0, 0.1 * 2 ** min(self._crash_streak - 1, 6)))
            if self.restart_on_exit:  # a server shutting down has turned it off meanwhile
                try:
                    self._spawn()
                except WorkerStartError as e:
                    log.error("worker %s: restart failed: %s", self.printer.name, e)

    def _writer(self, g: _Generation) -> None:
        seq = 0
        next_ping = pinging_since = last_t = time.monotonic()
        cmds, conn = g.cmds, g.conn
        while True:
            try:
                cmd = cmds.get(timeout=max(0.0, next_ping - time.monotonic()))
            except queue.Empty:
                cmd = None
            if cmd is _STOP:
                return
            now = time.monotonic()
            if now - last_t > self.ping_interval_t + STALL_T:
                pinging_since = now  # the server did not run meanwhile: the worker was not asked
            last_t = now
            try:
                if cmd is not None:
                    conn.send(cmd)
                if now >= next_ping:
                    seq += 1
                    conn.send(P.Ping(seq))
                    next_ping = now + self.ping_interval_t
            except (OSError, ValueError, TypeError):
                # the reader closes the pipe once the worker is gone, maybe within a send (whose
                # handle is then None: a TypeError)
                return
            waiting = g.waiting_since
            silent_t = now - max(g.last_pong, pinging_since, waiting if waiting is not None else now)
            if g.ready.is_set() and not g.exited.is_set() and silent_t > self.heartbeat_timeout_t:
                log.error("worker %s: no heartbeat for %.1f s; killing it", self.printer.name, silent_t)
                g.proc.kill()
                return
