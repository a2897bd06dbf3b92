"""The server's child processes (the printers' workers, the door's helpers, the dry-run helpers)
never outlive it.

Each child holds only its own end of its pipe, so the server's death reaches it as EOF, but only
when it next reads the pipe: a helper deep in a long plan reads nothing for seconds. So each child
also asks Linux for a signal when the server dies (`prctl(PR_SET_PDEATHSIG)`), which arrives
whatever the child is doing. The kernel sends that signal when the *thread* that started the child
ends, not the process: a child started from a request's thread (which the thread pool ends after
10 s idle), a start-up thread or a supervisor's reader thread would get it long before the server
dies. So every child is started on one thread that lives as long as the server process (`start`).
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import queue
import sys
import threading
from concurrent.futures import Future
from typing import Any

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>

_todo: queue.SimpleQueue = queue.SimpleQueue()
_lock = threading.Lock()
_spawner: threading.Thread | None = None


def start(proc: Any) -> None:
    """`proc.start()` (a multiprocessing process) on the thread that starts every child; returns
    once it has started, raising what the start raised."""
    global _spawner
    done: Future = Future()
    with _lock:
        # A forked copy of this process has no spawner thread: is_alive() is False there.
        if _spawner is None or not _spawner.is_alive():
            _spawner = threading.Thread(target=_spawn_loop, name="child-spawner", daemon=True)
            _spawner.start()
    _todo.put((proc, done))
    done.result()


def _spawn_loop() -> None:
    while True:
        proc, done = _todo.get()
        try:
            proc.start()
        except BaseException as e:  # the caller's error, raised on the caller's thread
            done.set_exception(e)
        else:
            done.set_result(None)
        del proc, done


def detach(death_signal: int) -> None:
    """The first thing a child does: leave the server's process group (Ctrl-C or `timeout` signal
    the server, which then stops its children in order), get `death_signal` when the server dies,
    and exit at once when it has died already (before the ask, nothing would send the signal)."""
    os.setpgid(0, 0)
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, death_signal, 0, 0, 0) != 0:
            # Not fatal (a sandbox may forbid it): the pipe's EOF and the look at the parent
            # still end the child, only later.
            err = os.strerror(ctypes.get_errno())
            print(f"{mp.current_process().name}: prctl(PR_SET_PDEATHSIG) failed: {err}", file=sys.stderr)
    if not server_alive():
        sys.exit(1)


def server_alive() -> bool:
    """The process that started this one still is its parent (an orphan is adopted by another)."""
    parent = mp.parent_process()
    return parent is None or os.getppid() == parent.pid
