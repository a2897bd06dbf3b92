"""Server side of a printer's worker process: spawn it, talk to it, notice when it dies.

One `WorkerHandle` per printer. The worker is a multiprocessing *spawn* child (a fresh interpreter,
safe under uvicorn and threads) connected by one duplex pipe. Three threads of the handle do the
talking so that no caller ever blocks:

- the reader receives every message and hands it to `on_message`; at EOF (the worker died or
  closed its end) it joins the process, calls `on_exit(exitcode)` at once and, with
  `restart_on_exit`, spawns a fresh worker;
- the writer sends queued commands, and a Ping every `ping_interval_s` (the worker's heartbeat);
- a worker that answers no Ping within `heartbeat_timeout_s` is hung: it is killed, which the
  reader then sees as an exit.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import threading
import time
from typing import Any, Callable

from printserver.config import PrinterConfig
from printserver.worker import protocol as P
from printserver.worker.process import WorkerOptions, worker_main


class WorkerStartError(RuntimeError):
    """The worker process did not come up (it died, or said nothing within the timeout)."""


_CTX = mp.get_context("spawn")
_STOP = object()


class WorkerHandle:
    restart_on_exit: bool = True

    def __init__(self, printer: PrinterConfig, on_message: Callable[[P.WorkerMessage], None],
                 on_exit: Callable[[int | None], None], *, options: WorkerOptions | None = None,
                 ping_interval_s: float = 0.5, heartbeat_timeout_s: float = 10.0,
                 start_timeout_s: float = 60.0) -> None:
        self.printer = printer
        self.on_message = on_message
        self.on_exit = on_exit
        self.options = options or WorkerOptions()
        self.ping_interval_s = ping_interval_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.start_timeout_s = start_timeout_s
        self.restart_on_exit = type(self).restart_on_exit
        self.pid: int | None = None
        self.last_stats: dict[str, Any] = {}
        self.ready: P.Ready | None = None
        self.restarts = 0
        self._proc: Any = None
        self._conn: Any = None
        self._cmds: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._ready_evt = threading.Event()
        self._stopping = False
        self._last_pong = 0.0
        self._lock = threading.Lock()
        self._generation = 0

    @property
    def alive(self) -> bool:
        p = self._proc
        return p is not None and p.is_alive() and self._ready_evt.is_set()

    # --- public API ---------------------------------------------------------------------------

    def start(self) -> None:
        """Spawn the worker; returns once it said Ready. Raises WorkerStartError otherwise."""
        self._stopping = False
        self._spawn()

    def send(self, cmd: P.ServerCommand) -> None:
        """Queue a command for the worker; never blocks."""
        self._cmds.put(cmd)

    def stop(self, timeout: float = 5.0) -> None:
        """Ask the worker to shut down (a running job is canceled with a controlled stop), wait
        for it, kill it when it does not go in time. No restart follows."""
        self._stopping = True
        proc = self._proc
        if proc is None:
            return
        self._cmds.put(P.Shutdown())
        proc.join(timeout)
        if proc.is_alive():
            proc.kill()
            proc.join(2.0)

    # --- internals ----------------------------------------------------------------------------

    def _spawn(self) -> None:
        with self._lock:
            self._generation += 1
            gen = self._generation
            parent, child = _CTX.Pipe(duplex=True)
            proc = _CTX.Process(target=worker_main, name=f"worker-{self.printer.name}",
                                args=(self.printer.model_dump(mode="python"), child, self.options),
                                daemon=True)
            self._ready_evt.clear()
            self.ready = None
            cmds: queue.SimpleQueue[Any] = queue.SimpleQueue()
            self._cmds = cmds
            proc.start()
            child.close()   # the worker's end lives only in the worker, so its death gives EOF here
            self._proc, self._conn, self.pid = proc, parent, proc.pid
            self._last_pong = time.monotonic()
        threading.Thread(target=self._reader, args=(gen, proc, parent, cmds), daemon=True,
                         name=f"worker-{self.printer.name}-reader").start()
        threading.Thread(target=self._writer, args=(gen, proc, parent, cmds), daemon=True,
                         name=f"worker-{self.printer.name}-writer").start()
        if not self._ready_evt.wait(self.start_timeout_s):
            proc.kill()
            raise WorkerStartError(f"worker of printer {self.printer.name} did not say Ready within "
                                   f"{self.start_timeout_s} s (exit code {proc.exitcode})")
        if not proc.is_alive() and self.ready is None:
            raise WorkerStartError(f"worker of printer {self.printer.name} died at start "
                                   f"(exit code {proc.exitcode})")

    def _reader(self, gen: int, proc: Any, conn: Any, cmds: queue.SimpleQueue) -> None:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            if isinstance(msg, P.Pong):
                self._last_pong = time.monotonic()
                self.last_stats = msg.stats
            elif isinstance(msg, P.Ready):
                self.ready = msg
                self._ready_evt.set()
            try:
                self.on_message(msg)
            except Exception as e:  # a callback bug must not take the worker's link down
                print(f"worker {self.printer.name}: on_message failed: {e!r}")
        proc.join(5.0)
        if proc.is_alive():
            proc.kill()
            proc.join(2.0)
        code = proc.exitcode
        conn.close()
        cmds.put(_STOP)
        self._ready_evt.set()   # wake a start() waiting on a worker that died at birth
        if gen != self._generation:
            return
        self.pid = None
        try:
            self.on_exit(code)
        except Exception as e:
            print(f"worker {self.printer.name}: on_exit failed: {e!r}")
        if self.restart_on_exit and not self._stopping:
            self.restarts += 1
            # a worker that dies at once would otherwise respawn in a tight loop
            time.sleep(min(5.0, 0.2 * 2 ** min(self.restarts - 1, 5)) if code not in (0, None) else 0.0)
            if not self._stopping:
                try:
                    self._spawn()
                except WorkerStartError as e:
                    print(f"worker {self.printer.name}: restart failed: {e}")

    def _writer(self, gen: int, proc: Any, conn: Any, cmds: queue.SimpleQueue) -> None:
        seq = 0
        next_ping = time.monotonic()
        while True:
            try:
                cmd = cmds.get(timeout=max(0.0, next_ping - time.monotonic()))
            except queue.Empty:
                cmd = None
            if cmd is _STOP:
                return
            now = time.monotonic()
            try:
                if cmd is not None:
                    conn.send(cmd)
                if now >= next_ping:
                    seq += 1
                    conn.send(P.Ping(seq))
                    next_ping = now + self.ping_interval_s
            except (OSError, ValueError):
                return
            if (self._ready_evt.is_set() and gen == self._generation
                    and now - self._last_pong > self.heartbeat_timeout_s and proc.is_alive()):
                print(f"worker {self.printer.name}: no heartbeat for {now - self._last_pong:.1f} s; killing it")
                proc.kill()
                return
