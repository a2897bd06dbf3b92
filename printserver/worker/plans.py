"""A job's feed plan kept on disk, `DIR/plans/`, from the door that made it to what steps it (the
dry-run helper, the worker): a job is planned once, and its plan never crosses the server's
interpreter (the server only names, links and removes the files).

A file is a short header (the format, the fingerprint of the printer configuration the plan was
made for, whether the job fixes its own start) and then the plan, pickled as `FeedPlan.__reduce__`
packs it (columns of arrays). It is written beside its name and renamed into place, so a file
under its name is always whole. Only the server's own processes write the directory: its pickles
are trusted as the spool database is.

`usable` is the worker's rule for taking the door's plan: made for this configuration, and
beginning where the machine really stands. Anything else (the machine moved since, the jobs
ahead were canceled or reordered, an emergency stop's reset, a plan lost with a restart) has the
worker plan the job again from where it stands.
"""

from __future__ import annotations

import hashlib
import os
import pickle
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from printserver.config import PrinterConfig

if TYPE_CHECKING:
    from printserver.motion.feed_plan import FeedPlan

FORMAT = b"partprinter-plan 1\n"
SUFFIX = ".plan"
PART = SUFFIX + ".part"  # a file still being written
# deg / mm: a plan from the door's `here` began where the machine stands when its start is this
# close (it came from the worker's own report of where it stands, so normally to the bit)
BEGAN_HERE = 1e-9


def fingerprint(printer: PrinterConfig) -> str:
    """The printer configuration's digest: a plan is only good for the one it was made for."""
    return hashlib.sha256(printer.model_dump_json().encode()).hexdigest()


def write_plan(path: str | os.PathLike, plan: FeedPlan) -> None:
    """Write `plan` to `path` (through `path.part`, renamed when whole; OSError when it cannot
    be written, and no part file left behind)."""
    path = Path(path)
    part = path.with_name(path.name + ".part")
    fixed = plan.job.start is not None
    try:
        with open(part, "wb") as f:
            f.write(FORMAT)
            f.write(f"{fingerprint(plan.printer)} {int(fixed)}\n".encode())
            pickle.dump(plan, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(part, path)
    except OSError:
        remove(part)
        raise


def read_plan(path: str | os.PathLike, printer: PrinterConfig) -> tuple[FeedPlan, bool] | None:
    """The plan in `path` and whether its job fixes its own start (`start.joints`); None when
    there is none, it cannot be read, or it was made for another configuration than `printer`."""
    try:
        with open(path, "rb") as f:
            if f.readline() != FORMAT:
                return None
            digest, _, fixed = f.readline().decode().strip().partition(" ")
            if digest != fingerprint(printer):
                return None
            return pickle.load(f), fixed == "1"
    except (OSError, EOFError, ValueError, TypeError, AttributeError, ImportError, pickle.UnpicklingError):
        return None


def usable(start: Sequence[float], fixed: bool, here: Sequence[float]) -> bool:
    """A plan beginning at `start` is the machine's own from `here`: the job's own `start.joints`
    where the machine stands (within START_TOL, the contract's rule: a plan the worker made would
    begin there too), or else the door's guess of `here` that was right."""
    from printserver.motion.feed_plan import stands_at

    if fixed:
        return stands_at(start, here)
    return all(abs(a - b) <= BEGAN_HERE for a, b in zip(start, here, strict=True))


def remove(path: str | os.PathLike | None) -> None:
    if path is not None:
        try:
            os.unlink(path)
        except (FileNotFoundError, NotADirectoryError):  # no such file either way
            pass


def total_bytes(directory: str | os.PathLike) -> int:
    """The bytes of the plan files in `directory`, those being written included."""
    with os.scandir(directory) as entries:
        return sum(e.stat().st_size for e in entries if e.name.endswith((SUFFIX, PART)))


def clear(directory: str | os.PathLike) -> None:
    """Remove every plan file of `directory` (a server starting: whatever was planned before it
    is planned again)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    for p in d.iterdir():
        if p.name.endswith((SUFFIX, PART)):
            remove(p)
