"""The door's position-limit rule: where the path takes a joint past its position limit.

The door's feed plan already has the joints at every probe of its reachability scan along the
whole path (`FeedPlan.probe_s`/`probe_q`: move ends exactly, the rest every SCAN_D). A job that
would carry a joint beyond [lower, upper] is known before anything moves: the printer's `[spool]
position_limits` decides what the door does with it (refuse with 422, queue it held, or run it as
before, when its motion ends before the limit). `printserver simulate` does not use this rule: running such a job is the
paper's experiment.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from printserver.config import PrinterConfig

LIMIT_TOL = 1e-9  # deg or mm: a joint exactly at its limit is inside it


@dataclass(frozen=True, slots=True)
class Crossing:
    """The first move that takes a joint past a limit, with the farthest value it asks for there."""

    where: str  # "moves[3]", or "the approach move" before the first move
    joint: str
    value: float
    limit: float
    side: str  # "upper" | "lower"
    unit: str

    @property
    def message(self) -> str:
        beyond = "above its upper" if self.side == "upper" else "below its lower"
        return (
            f"{self.where}: joint {self.joint} reaches {self.value:.3f} {self.unit}, {beyond} limit "
            f"{self.limit:g} {self.unit}"
        )

    def as_json(self) -> dict:
        return {"where": self.where, "joint": self.joint, "value": self.value, "limit": self.limit, "side": self.side}


def first_crossing(
    printer: PrinterConfig,
    path,
    scan_s: Sequence[float],
    scan_q: Sequence[Sequence[float]],
    units: Sequence[str | None] | None = None,
) -> Crossing | None:
    """The first move whose scanned joints leave their limits, or None when the path stays inside.

    `path` is the job's `Path` (for `move_index`), `scan_s`/`scan_q` the scan's probes and joints.
    """
    joints = printer.joints
    first: tuple[int, int, int] | None = None  # (probe, joint, move index) of the first crossing
    for k, q in enumerate(scan_q):
        for j, cfg in enumerate(joints):
            if cfg.limited and not (cfg.lower - LIMIT_TOL <= q[j] <= cfg.upper + LIMIT_TOL):
                first = (k, j, path.move_index(float(scan_s[k])))
                break
        if first is not None:
            break
    if first is None:
        return None
    k0, j, move = first
    cfg = joints[j]
    # The farthest value the move asks of that joint: the number the operator can compare.
    side = "upper" if scan_q[k0][j] > cfg.upper else "lower"
    spans = [(b, e) for i, b, e in path.move_bounds() if i == move]
    values = [float(q[j]) for s, q in zip(scan_s, scan_q) if any(b - LIMIT_TOL <= s <= e + LIMIT_TOL for b, e in spans)]
    value = max(values) if side == "upper" else min(values)
    unit = (units[j] if units is not None else None) or ""
    return Crossing(
        where="the approach move" if move < 0 else f"moves[{move}]",
        joint=cfg.name,
        value=value,
        limit=float(cfg.upper if side == "upper" else cfg.lower),
        side=side,
        unit=unit,
    )
