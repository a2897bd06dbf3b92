"""What Linux's /proc says of a process tree: the processes under a pid, their CPU time and their
resident memory. For the benchmarks that run a real server in its own process."""

from __future__ import annotations

import os

_PAGE = os.sysconf("SC_PAGE_SIZE")
_TICK = os.sysconf("SC_CLK_TCK")


def _stat(pid: int) -> list[str]:
    """/proc/PID/stat from its third field on (the command name may hold spaces and parentheses)."""
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()


def descendants(pid: int) -> list[int]:
    """Every process under `pid`: its children, theirs, and so on, from one pass over /proc."""
    kids: dict[int, list[int]] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                kids.setdefault(int(_stat(int(name))[1]), []).append(int(name))
            except OSError:  # it ended while /proc was read
                continue
    out, todo = [], list(kids.get(pid, ()))
    while todo:
        p = todo.pop()
        out.append(p)
        todo += kids.get(p, ())
    return sorted(out)


def cpu_t(pid: int) -> float:
    """The user and system CPU time the process has used, s."""
    st = _stat(pid)
    return (int(st[11]) + int(st[12])) / _TICK


def rss_bytes(pid: int) -> int:
    return int(_stat(pid)[21]) * _PAGE
