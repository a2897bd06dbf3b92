"""The trace CSV of contract 3.4, one line per trajectory step: written by the dry run
(`printserver simulate --trace`, printserver.simulate) and by the worker for every job it runs
(`GET /jobs/{id}/trace`)."""

from __future__ import annotations

from pathlib import Path


def trace_header(names: list[str]) -> str:
    """The trace CSV's header line (contract 3.4): `t,s,speed,override`, the joints, their actuals."""
    return ",".join(["t", "s", "speed", "override", *names, *(f"{n}_actual" for n in names)]) + "\n"


def trace_row(t: float, s: float, speed: float, override: float, q, q_actual) -> str:
    """One trace CSV line: a step's values with 6 decimals."""
    return ",".join(f"{x:.6f}" for x in (t, s, speed, override, *q, *q_actual)) + "\n"


class TraceFile:
    """A job's trace written as it runs (the worker's): the rows go to `PATH.part`, which becomes
    PATH when the job ends, so that a trace under its own name is always a whole run."""

    def __init__(self, path: Path, names: list[str]):
        self.path = path
        self._part = path.with_name(path.name + ".part")
        path.parent.mkdir(parents=True, exist_ok=True)
        # A large buffer: the real-time loop makes a write call every few hundred steps, not each.
        self._f = open(self._part, "w", buffering=1 << 18)  # noqa: SIM115 (open for the whole run)
        self._f.write(trace_header(names))

    def add(self, smp, q_actual: tuple[float, ...]) -> None:
        self._f.write(
            trace_row(smp.t, smp.s, smp.speed, smp.override_operator * smp.override_limiter, smp.joints, q_actual)
        )

    def close(self) -> None:
        self._f.close()
        self._part.replace(self.path)
