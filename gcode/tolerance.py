"""The path a program asks for within its tolerances: G61 keeps it exact; G64 P (or, where the
program gives none, the printer's `[gcode] tolerance`) lets runs of short moves become one fitted
curve (`smooth.py`) and the remaining corners curvature-continuous blends (`blend.py`); G64 Q
first merges nearly collinear feed lines into one, as LinuxCNC's naive CAM detector does.

The deviations add up along a chain of these steps, so each takes what the one before left of P:
a merge takes at most MERGE_SHARE of P (and at most Q), the fits and blends the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .blend import blend_corners


@dataclass(frozen=True, slots=True)
class PathMode:
    """The path control mode a feed move was programmed in."""

    p: float | None  # G64 P, mm; None: the program gives none (the printer's tolerance applies); 0: exact
    q: float = 0.0  # G64 Q, mm: LinuxCNC's naive CAM tolerance (collinear moves merged)
    rapid: bool = False  # a G0: never merged nor fitted; its corners blended only where that costs no time


EXACT = PathMode(0.0)
MERGE_SHARE = 0.5
MAX_MERGED = 100  # points in one merged line: bounds the quadratic cost of checking them all


@dataclass(frozen=True, slots=True)
class Smoothing:
    merged: int = 0  # feed lines merged into the line before them (G64 Q)
    runs: int = 0  # runs of short moves fitted by one curve
    corners: int = 0  # corners blended


def merge_collinear(moves: list[dict], lines: list[int], tols: list[float], qs: list[float], start: tuple) -> int:
    """Merge each chain of feed lines whose inner points all lie within its q of the line from
    the chain's start to its end into that one line, in place (the three lists stay parallel);
    a merged line's tolerance is what the merge left of it. Returns how many lines went."""
    ends = np.array(
        [m["to"] if "to" in m else (m["points"][-1] if m["type"] == "nurbs" else [np.nan] * 3) for m in moves],
        dtype=float,
    )
    joinable = [m["type"] == "line" and "axis" not in m and q > 0.0 for m, q in zip(moves, qs)]
    out_m: list[dict] = []
    out_l: list[int] = []
    out_t: list[float] = []
    begin = np.array(start, dtype=float)  # where the move at k starts
    k = 0
    while k < len(moves):
        m = moves[k]
        j = k + 1
        spent = 0.0
        if joinable[k]:
            q = min(qs[k], MERGE_SHARE * tols[k])
            while (
                j < len(moves)
                and j - k < MAX_MERGED
                and joinable[j]
                and qs[j] == qs[k]
                and tols[j] == tols[k]
                and moves[j].get("feed") == m.get("feed")
            ):
                ab = ends[j] - begin
                rel = ends[k:j] - begin
                f = np.clip(rel @ ab / max(float(ab @ ab), 1e-300), 0.0, 1.0)
                dev = float(np.sqrt(np.max(np.sum((rel - f[:, None] * ab) ** 2, axis=1))))
                if dev > q:
                    break
                spent = dev
                j += 1
        out_m.append(m if j == k + 1 else dict(m, to=moves[j - 1]["to"]))
        out_l.append(lines[k])
        out_t.append(tols[k] - spent)
        if not np.isnan(ends[j - 1][0]):
            begin = ends[j - 1]
        k = j
    merged = len(moves) - len(out_m)
    moves[:], lines[:], tols[:] = out_m, out_l, out_t
    return merged


def smooth_path(
    moves: list[dict],
    lines: list[int],
    modes: list[PathMode],
    tolerance: float,
    start: tuple,
    limits: tuple[float, float] | None = None,
) -> Smoothing:
    """Apply the tolerances in place (moves and lines stay parallel); the first move starts at `start`.
    `limits` (the printer's path acceleration, mm/s^2, and jerk, mm/s^3) let the corners of G0
    moves be blended too, where the blend passes at the slower move's feed (`blend.py`)."""
    # Imported here: the run fitting needs scipy, about 0.5 s to import, which the server and
    # every `printctl`-like use of the CLI would otherwise pay at start for no G-code at all.
    from .smooth import fit_runs

    within = [tolerance if m.p is None else m.p for m in modes]
    tols = [0.0 if m.rapid else t for m, t in zip(modes, within)]
    # The merges and fits pass every move they leave alone on as the same object: the rapids.
    rapid_tol = {id(mv): t for mv, m, t in zip(moves, modes, within) if m.rapid and limits is not None}
    merged = merge_collinear(moves, lines, tols, [0.0 if m.rapid else m.q for m in modes], start)
    runs = fit_runs(moves, lines, tols, start)
    rapid = [id(mv) in rapid_tol for mv in moves]
    tols = [rapid_tol[id(mv)] if r else t for mv, r, t in zip(moves, rapid, tols)]
    corners = blend_corners(moves, lines, tols, start, rapid, limits)
    return Smoothing(merged, runs, corners)
