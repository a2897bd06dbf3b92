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

import numpy as np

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
    S = np.asarray(scan_s, dtype=float)
    Q = np.asarray(scan_q, dtype=float).reshape(len(S), len(joints))
    # The first probe outside a limit, and at it the first joint outside (a NaN is outside).
    first: tuple[int, int] | None = None  # (probe, joint)
    for j, cfg in enumerate(joints):
        if not cfg.limited:
            continue
        out = ~((Q[:, j] >= cfg.lower - LIMIT_TOL) & (Q[:, j] <= cfg.upper + LIMIT_TOL))
        k = int(np.argmax(out))
        if out[k] and (first is None or k < first[0]):
            first = (k, j)
    if first is None:
        return None
    k0, j = first
    move = path.move_index(float(S[k0]))
    cfg = joints[j]
    # The farthest value the move asks of that joint: the number the operator can compare.
    side = "upper" if Q[k0, j] > cfg.upper else "lower"
    on = np.zeros(len(S), dtype=bool)
    for i, b, e in path.move_bounds():
        if i == move:
            on |= (b - LIMIT_TOL <= S) & (e + LIMIT_TOL >= S)
    value = float(Q[on, j].max() if side == "upper" else Q[on, j].min())
    unit = (units[j] if units is not None else None) or ""
    return Crossing(
        where="the approach move" if move < 0 else f"moves[{move}]",
        joint=cfg.name,
        value=value,
        limit=float(cfg.upper if side == "upper" else cfg.lower),
        side=side,
        unit=unit,
    )
