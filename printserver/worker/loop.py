"""The fixed-period pacing loop of a worker process, and the statistics it keeps.

Deadlines are absolute (k * Ts after the start), so lateness never accumulates: the loop sleeps to
`spin` before the deadline, then spins on the monotonic clock. A cycle that starts more than one
period late is an overrun; the loop then re-anchors its deadlines to now instead of firing the
missed cycles back to back, because the motion is stepped in trajectory time (one step per cycle)
and a burst of catch-up steps would only hand the drives a compressed piece of the trajectory.
A host stall thus stretches wall time, never the motion.

Per-cycle bookkeeping is a few integer operations on preallocated storage: lateness goes into a
fixed-size histogram (1 us bins up to 1 ms, then 100 us bins up to 1 s, one overflow bin), from
which p50 / p99 are read only when a report is asked for.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from enum import Enum

import numpy as np

_FINE_BINS = 1000  # 0..999 us, 1 us wide
_COARSE_US = 100  # then 100 us wide
_COARSE_BINS = 9990  # up to 1 s
_N_BINS = _FINE_BINS + _COARSE_BINS + 1  # + overflow


class LatencyHistogram:
    """Lateness of cycle starts, in microseconds, in fixed memory."""

    __slots__ = ("_bins", "count", "max_us")

    def __init__(self) -> None:
        self._bins = [0] * _N_BINS
        self.count = 0
        self.max_us = 0.0

    def add(self, late_ns: int) -> None:
        us = late_ns // 1000 if late_ns > 0 else 0
        if us < _FINE_BINS:
            i = us
        else:
            i = _FINE_BINS + (us - _FINE_BINS) // _COARSE_US
            if i >= _N_BINS:
                i = _N_BINS - 1
        self._bins[i] += 1
        self.count += 1
        if late_ns > self.max_us * 1000.0:
            self.max_us = late_ns / 1000.0

    def percentile(self, q: float) -> float:
        """The upper edge of the bin holding the q-quantile (0 < q <= 1), in us; 0 when empty."""
        if self.count == 0:
            return 0.0
        cum = np.cumsum(np.asarray(self._bins, dtype=np.int64))
        i = int(np.searchsorted(cum, q * self.count, side="left"))
        if i < _FINE_BINS:
            edge = float(i + 1)
        else:
            edge = float(_FINE_BINS + (i - _FINE_BINS + 1) * _COARSE_US)
        return min(edge, self.max_us) if i < _N_BINS - 1 else self.max_us

    def clear(self) -> None:
        for i in range(_N_BINS):
            self._bins[i] = 0
        self.count = 0
        self.max_us = 0.0


class LoopStats:
    """Cycles, overruns and lateness of one scope (a job, or the whole process)."""

    __slots__ = ("cycles", "overruns", "lateness")

    def __init__(self) -> None:
        self.cycles = 0
        self.overruns = 0
        self.lateness = LatencyHistogram()

    def record(self, late_ns: int, period_ns: int) -> None:
        self.cycles += 1
        if late_ns > period_ns:
            self.overruns += 1
        self.lateness.add(late_ns)

    def snapshot(self) -> dict:
        h = self.lateness
        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "lateness_us": {
                "p50": round(h.percentile(0.50), 1),
                "p99": round(h.percentile(0.99), 1),
                "max": round(h.max_us, 1),
            },
        }

    def clear(self) -> None:
        self.cycles = 0
        self.overruns = 0
        self.lateness.clear()


class SchedClass(str, Enum):
    FIFO = "SCHED_FIFO"
    OTHER = "SCHED_OTHER"


@dataclass(frozen=True, slots=True)
class RealtimeSetup:
    """What the OS granted the loop: reported in the stats so nobody mistakes a plain run for RT."""

    scheduler: SchedClass
    priority: int
    cpus: tuple[int, ...]
    note: str

    def as_dict(self) -> dict:
        return {
            "scheduler": self.scheduler.value,
            "priority": self.priority,
            "cpus": list(self.cpus),
            "note": self.note,
        }


def setup_realtime(*, want_fifo: bool = True, priority: int = 10, cpu: int | None = None) -> RealtimeSetup:
    """Pin the calling process to one CPU and ask for SCHED_FIFO; fall back quietly to what it has.

    Without `cpu` the last CPU of the current affinity set is taken, leaving CPU 0 (where most
    interrupts and the server land) to the rest of the system.
    """
    notes = []
    cpus: tuple[int, ...] = ()
    try:
        allowed = sorted(os.sched_getaffinity(0))
        target = cpu if cpu is not None else allowed[-1]
        os.sched_setaffinity(0, {target})
        cpus = (target,)
    except (OSError, AttributeError, ValueError, IndexError) as e:
        notes.append(f"affinity not set: {e}")
        try:
            cpus = tuple(sorted(os.sched_getaffinity(0)))
        except (OSError, AttributeError):
            cpus = ()
    if want_fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            return RealtimeSetup(SchedClass.FIFO, priority, cpus, "; ".join(notes))
        except (OSError, AttributeError) as e:
            notes.append(f"SCHED_FIFO refused: {e}")
    else:
        notes.append("SCHED_FIFO not asked for")
    return RealtimeSetup(SchedClass.OTHER, 0, cpus, "; ".join(notes))


def beside_the_loop(cpus: set[int]) -> None:
    """Make the calling thread, started from the loop's (whose CPU and SCHED_FIFO it inherited),
    an ordinary one, and move it to `cpus` when there are any (those the loop is not pinned to).
    At the loop's own SCHED_FIFO priority on its CPU a thread is never preempted by it: while that
    thread runs Python the loop waits for it (measured: not one cycle in a second of planning);
    as an ordinary thread it hands the interpreter lock to the loop within a switch interval."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # this thread's alone
    except (OSError, AttributeError):
        pass
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except (OSError, AttributeError, ValueError):
            pass


class PeriodicTimer:
    """Absolute-deadline pacing: `wait()` returns at the next deadline and says how late it was.
    `spin_ns` may be changed between waits (0: sleep only, the wake-up latency of the OS)."""

    __slots__ = ("period_ns", "spin_ns", "_deadline")

    def __init__(self, period_t: float, *, spin_t: float = 100e-6) -> None:
        if not (period_t > 0.0):
            raise ValueError(f"loop period must be positive, got {period_t}")
        self.period_ns = int(round(period_t * 1e9))
        self.spin_ns = max(0, int(round(spin_t * 1e9)))
        self._deadline = time.monotonic_ns() + self.period_ns

    @property
    def next_deadline_ns(self) -> int:
        return self._deadline

    def rebase(self) -> None:
        """Restart the deadlines from now (after work outside the cycle, e.g. planning a job)."""
        self._deadline = time.monotonic_ns() + self.period_ns

    def wait(self) -> int:
        deadline = self._deadline
        rest = deadline - time.monotonic_ns() - self.spin_ns
        if rest > 0:
            time.sleep(rest * 1e-9)
        now = time.monotonic_ns()
        while now < deadline:
            now = time.monotonic_ns()
        late = now - deadline
        self._deadline = (now if late > self.period_ns else deadline) + self.period_ns
        return late
