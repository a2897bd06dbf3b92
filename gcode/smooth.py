"""Runs of short feed moves (lines and arcs, gently turning) fitted by one smoothing B-spline
within the path tolerance, emitted as one NURBS move (G64 P).

A CAM program's tiny segments put a corner at every step; the fitted curve has none. The run
m_i .. m_j is replaced from the middle of m_i to the middle of m_j (their outer halves stay, for
the corner blends beyond), and the curve meets both halves with their position, tangent and
curvature (G2): with clamped knots t_0 = .. = t_k = 0 < t_{k+1} = h1 < t_{k+2} = h2 (Piegl and
Tiller, eq. 3.9),

    C'(0) = k/h1 (P1 - P0),   C''(0) = k(k-1)/h1 ((P2 - P1)/h2 - (P1 - P0)/h1),

so a curve parameterized by arc length (C' = T, C'' = K, the curvature vector) has
P1 = P0 + h1/k T and P2 = P1 + h2 (T/k + h1 K/(k(k-1))); the same mirrored at the end. The other
control points are the least-squares fit (scipy's B-spline design matrix, a sparse banded solve)
to the program's path sampled every SAMPLE_D, with a small third-difference penalty (P-spline)
against wiggles between data. Knots start KNOT_D apart and the spans where the curve strays more
than TOL_SHARE of P from the program's path (measured at three points per sample, SPAN_CHECKS per knot span and
every 5 um beside the program's kinks, to the exact
polyline of the path, arcs chorded within CHORD_D) are halved, up to REFINE_ROUNDS times; a run
that still strays is left to the corner blends.

Written by hand because scipy's splprep / make_lsq_spline fit points without end-derivative
constraints, so their curves could not join the neighbouring moves without a corner, and bound a
sum of squares, not the largest distance that P is.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import BSpline
from scipy.linalg import solve_banded
from scipy.spatial import cKDTree

from .blend import cross, geometry

DEGREE = 5
SHORT_D = 5.0  # mm: moves up to this long may form a run
GENTLE_R = math.radians(45.0)  # junctions turning more end a run (the corner blend takes them)
MIN_RUN = 3  # moves
KNOT_D = 2.0  # mm: the first knot spacing
SAMPLE_D = 0.25  # mm between data points along the program's path
CHORD_D = 2e-4  # mm: the sagitta of the chords standing for an arc
TOL_SHARE = 0.9  # of P
REFINE_ROUNDS = 7
PENALTY = 1e-4  # of the data term's weight, on third differences of the control points
SPAN_CHECKS = 8  # points per knot span where the deviation is checked, besides every SAMPLE_D / 3
KINK_COS = math.cos(math.radians(1.0))
NEAREST = 4  # program points whose segments are searched for the nearest one


_SPAN_F = np.arange(1, SPAN_CHECKS + 1) / (SPAN_CHECKS + 1)
_KINK_OFFSETS = np.linspace(-0.1, 0.1, 41)  # mm of path either side of a kink of the program


def _points(move: dict, start: np.ndarray, step_d: float) -> np.ndarray:
    """Points along a line or arc after its start, up to its end, at most step_d apart (arcs
    also within CHORD_D of their chords)."""
    to = np.array(move["to"], dtype=float)
    if move["type"] == "line":
        n = max(1, math.ceil(float(np.linalg.norm(to - start)) / step_d))
        f = np.arange(1, n + 1)[:, None] / n
        return start + f * (to - start)
    c = np.array(move["center"], dtype=float)
    nrm = np.array(move["normal"], dtype=float)
    nrm /= float(np.linalg.norm(nrm))
    r0 = start - c
    r0 -= (r0 @ nrm) * nrm
    rise = float((to - start) @ nrm)
    r1 = to - c
    r1 -= (r1 @ nrm) * nrm
    r = float(np.linalg.norm(r0))
    sweep = math.atan2(float(cross(r0, r1) @ nrm), float(r0 @ r1)) % (2 * math.pi)
    sweep += 2 * math.pi * move.get("turns", 0)
    if sweep < 1e-12:
        sweep = 2 * math.pi
    chord_ang = 2.0 * math.sqrt(2.0 * CHORD_D / r) if r > CHORD_D else math.pi
    n = max(1, math.ceil(max(r * sweep / step_d, sweep / chord_ang)))
    phi = sweep * np.arange(1, n + 1) / n
    ortho = cross(nrm, r0)
    pts = c + np.cos(phi)[:, None] * r0 + np.sin(phi)[:, None] * ortho + (rise * phi / sweep)[:, None] * nrm
    pts[-1] = to
    return pts


def _distance_to_polyline(pts: np.ndarray, tree: cKDTree, poly: np.ndarray) -> np.ndarray:
    """Distance of each point to the polyline (no segment longer than SAMPLE_D): to the segments
    beside its NEAREST nearest vertices, which hold the nearest point unless the curve strays by
    several segments (then this overestimates, which only refines the fit further)."""
    _, near = tree.query(pts, k=NEAREST)
    last = len(poly) - 2
    idx = np.concatenate([np.clip(near - 1, 0, last), np.clip(near, 0, last)], axis=1)
    a, b = poly[idx], poly[idx + 1]
    ab = b - a
    ap = pts[:, None, :] - a
    f = np.clip(np.einsum("nwk,nwk->nw", ap, ab) / np.maximum(np.einsum("nwk,nwk->nw", ab, ab), 1e-300), 0.0, 1.0)
    return np.linalg.norm(ap - f[..., None] * ab, axis=2).min(axis=1)


def _end_controls(p: np.ndarray, t: np.ndarray, k: np.ndarray, h1: float, h2: float) -> np.ndarray:
    """P0, P1, P2 of a clamped curve starting at p with unit tangent t and curvature vector k."""
    p1 = p + h1 / DEGREE * t
    p2 = p1 + h2 * (t / DEGREE + h1 * k / (DEGREE * (DEGREE - 1)))
    return np.array([p, p1, p2])


def _solve(
    u: np.ndarray, pts: np.ndarray, knots: np.ndarray, n_ctrl: int, c_fixed: np.ndarray, mu: float
) -> np.ndarray:
    """Control points: the first and last three given (c_fixed, six rows), the others least
    squares to pts at parameters u plus mu times the squared third differences, as one banded
    system (the normal matrix of a B-spline fit has bandwidth DEGREE)."""
    k = DEGREE
    dm = BSpline.design_matrix(u, knots, k)
    vals = dm.data.reshape(-1, k + 1)
    col0 = dm.indices.reshape(-1, k + 1)[:, 0]
    band = np.zeros((2 * k + 1, n_ctrl))  # solve_banded's layout: band[k + i - j, j] = N[i, j]
    rhs = dm.T @ pts
    for i in range(k + 1):
        for j in range(i, k + 1):
            # N[r, r + off] = acc[r], for rows r = first column + i
            acc = np.bincount(col0 + i, weights=vals[:, i] * vals[:, j], minlength=n_ctrl)
            off = j - i
            if off == 0:
                band[k] += acc
            else:
                band[k - off, off:] += acc[: n_ctrl - off]
                band[k + off, : n_ctrl - off] += acc[: n_ctrl - off]
    # third differences: D^T D has the stencil of (1, -3, 3, -1) with itself
    stencil = np.array([-1.0, 3.0, -3.0, 1.0])
    rows = n_ctrl - 3
    for i in range(4):
        for j in range(4):
            off = j - i
            band[k - off, np.arange(rows) + j] += mu * stencil[i] * stencil[j]
    fixed = np.r_[0:3, n_ctrl - 3 : n_ctrl]
    # move the fixed columns to the right-hand side, then make their rows identities
    for f, c in zip(fixed, c_fixed):
        for off in range(-k, k + 1):
            r = f + off
            if 0 <= r < n_ctrl and off != 0:
                rhs[r] -= band[k + off, f] * c
                band[k + off, f] = 0.0
        for off in range(-k, k + 1):
            col = f + off
            if 0 <= col < n_ctrl:
                band[k - off, col] = 0.0
        band[k, f] = 1.0
        rhs[f] = c
    return solve_banded((k, k), band, rhs)


def fit_run(poly: np.ndarray, joints: list[int], start: tuple, end: tuple, tol: float) -> dict | None:
    """One NURBS move (degree, points, knots) along the polyline `poly` (the program's path, from
    the curve's start to its end; `joints` index its points where one move meets the next),
    starting and ending with the G2 data (point, unit tangent, curvature vector) `start` and
    `end`; None when no curve stays within tol of it."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(cum[-1])
    n_spans = max(3, round(length / KNOT_D))
    inner = list(np.linspace(0.0, length, n_spans + 1)[1:-1])
    target = TOL_SHARE * tol
    grid_u = np.linspace(0.0, length, max(8, math.ceil(3 * length / SAMPLE_D)))
    # The distance to a kinked path peaks sharply beside each kink: look closely there.
    unit = np.diff(poly, axis=0) / np.maximum(seg, 1e-300)[:, None]
    joints = np.asarray(joints, dtype=int)
    kinks = cum[joints][np.einsum("nk,nk->n", unit[joints - 1], unit[joints]) < KINK_COS]
    grid_u = np.union1d(grid_u, np.clip((kinks[:, None] + _KINK_OFFSETS).ravel(), 0.0, length))
    tree = cKDTree(poly)
    k = DEGREE
    for _ in range(REFINE_ROUNDS):
        knots = np.concatenate([[0.0] * (k + 1), inner, [length] * (k + 1)])
        n_ctrl = len(knots) - k - 1
        head = _end_controls(start[0], start[1], start[2], knots[k + 1], knots[k + 2])
        tail = _end_controls(end[0], -end[1], end[2], length - knots[n_ctrl - 1], length - knots[n_ctrl - 2])[::-1]
        if n_ctrl < 7:
            return None
        c_fixed = np.vstack([head, tail])
        ctrl = _solve(cum, poly, knots, n_ctrl, c_fixed, PENALTY * len(poly) / n_ctrl)
        if not np.isfinite(ctrl).all():
            return None
        curve = BSpline(knots, ctrl, k)
        # every span at SPAN_CHECKS points too: the refined ones are where the curve turns fast
        edges = np.unique(knots)
        check_u = np.union1d(grid_u, (edges[:-1, None] + np.diff(edges)[:, None] * _SPAN_F).ravel())
        pts = curve(check_u)
        dev = _distance_to_polyline(pts, tree, poly)
        bad = dev > target
        if not bad.any():
            return {"type": "nurbs", "degree": k, "points": ctrl.tolist(), "knots": knots.tolist()}
        # halve every span holding a point that strays, and its neighbours
        span = np.clip(np.searchsorted(knots, check_u[bad], side="right") - 1, k, n_ctrl - 1)
        spans = np.unique(np.concatenate([span - 1, span, span + 1]))
        spans = spans[(spans >= k) & (spans < n_ctrl)]
        mids = 0.5 * (knots[spans] + knots[spans + 1])
        inner = sorted(set(inner) | set(mids[(mids > 0.0) & (mids < length)].tolist()))
    return None


def _g2_at(g: dict, move: dict, start: np.ndarray, along_d: float) -> tuple:
    """(point, unit tangent, curvature vector) a distance along_d into a line or plane arc."""
    if move["type"] == "line":
        return start + along_d * g["t0"], g["t0"], np.zeros(3)
    c, nrm, r = g["c"], g["n"], g["r"]
    phi = along_d / r
    rel = start - c
    rot = math.cos(phi) * rel + math.sin(phi) * cross(nrm, rel)
    return c + rot, cross(nrm, rot) / r, -rot / (r * r)


def fit_runs(moves: list[dict], lines: list[int], tols: list[float], start: tuple) -> int:
    """Replace every run of short, gently turning feed moves by [the first move's first half,
    one fitted NURBS move, the last move's second half], in place (the three lists stay
    parallel); `start` is where the first move begins. Returns how many runs were fitted."""

    starts: list[np.ndarray | None] = []
    geo: list[dict | None] = []
    prev = np.array(start, dtype=float)  # where the first move starts
    for m in moves:
        starts.append(prev)
        ok = m["type"] in ("line", "arc") and "axis" not in m
        geo.append(geometry(m, prev) if ok else None)
        if m["type"] == "nurbs":
            prev = np.array(m["points"][-1], dtype=float)
        elif "to" in m:
            prev = np.array(m["to"], dtype=float)

    def joins(k: int) -> bool:
        """moves[k] continues the run that moves[k - 1] is in."""
        g0, g1 = geo[k - 1], geo[k]
        return (
            g1 is not None
            and g1["length"] <= SHORT_D
            and tols[k] > 0.0
            and moves[k].get("feed") == moves[k - 1].get("feed")
            and math.acos(max(-1.0, min(1.0, float(g0["t1"] @ g1["t0"])))) <= GENTLE_R
        )

    runs: list[tuple[int, int]] = []
    k = 0
    while k < len(moves):
        if geo[k] is None or tols[k] <= 0.0 or geo[k]["length"] > SHORT_D:
            k += 1
            continue
        j = k + 1
        while j < len(moves) and joins(j):
            j += 1
        if j - k >= MIN_RUN:
            runs.append((k, j - 1))
        k = j
    replaced: dict[int, tuple[int, list[dict]]] = {}
    for i, j in runs:
        gi, gj = geo[i], geo[j]
        a = _g2_at(gi, moves[i], starts[i], 0.5 * gi["length"])
        b = _g2_at(gj, moves[j], starts[j], 0.5 * gj["length"])
        first = dict(moves[i], to=a[0].tolist())
        last_half = dict(moves[j], to=b[0].tolist())
        pts = [a[0][None, :], _points(moves[i], a[0], SAMPLE_D)]
        joints = []
        for k in range(i + 1, j):
            joints.append(sum(map(len, pts)) - 1)
            pts.append(_points(moves[k], starts[k], SAMPLE_D))
        joints.append(sum(map(len, pts)) - 1)
        pts.append(_points(last_half, starts[j], SAMPLE_D))
        curve = fit_run(np.vstack(pts), joints, a, b, min(tols[i : j + 1]))
        if curve is None:
            continue
        if "feed" in moves[i]:
            curve["feed"] = moves[i]["feed"]
        replaced[i] = (j, [first, curve, moves[j]])
    out_m, out_l, out_t = [], [], []
    k = 0
    while k < len(moves):
        if k in replaced:
            j, new = replaced[k]
            out_m += new
            out_l += [lines[k], lines[k + 1], lines[j]]
            out_t += [tols[k], 0.0, tols[j]]
            k = j + 1
            continue
        out_m.append(moves[k])
        out_l.append(lines[k])
        out_t.append(tols[k])
        k += 1
    moves[:], lines[:], tols[:] = out_m, out_l, out_t
    return len(replaced)
