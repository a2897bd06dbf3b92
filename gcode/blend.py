"""Corner blending for G64 P (LinuxCNC's path tolerance), curvature continuous (G2).

The corner between two feed moves (line-line, line-arc, arc-arc) is replaced by a quintic Bezier
curve, emitted as a native NURBS move, that leaves the incoming move and joins the outgoing one
with the same position, tangent and curvature vector (G2 Hermite data at both ends):

    P0 = Q0,  P1 = Q0 + lam/5 T0,  P2 = Q0 + 2 lam/5 T0 + lam^2/20 K0   (and mirrored at Q1)

where Q is the point a setback d from the corner along each move, T its unit tangent, K its
curvature vector (0 on a line, towards the centre with 1/r on an arc) and lam = alpha * |Q1 - Q0|.
So B'(0) = lam T0 and B''(0) = lam^2 K0: the curvature is continuous along the blend and at both of
its ends, where a tangent arc (the previous blend) jumped from 0 to 1/r and made a jerk-limited
machine crawl. alpha = 1 + (turn / pi)^2 keeps the peak curvature for a given deviation near
its least (measured on line-line corners from 5 to 170 degrees). Against a clothoid pair (the
`pyclothoids` kind of G2 blend) of the same deviation the quintic's peak curvature is lower by
6 to 16 %, 4 to 13 % more speed under v^3 kappa^2 <= jerk (`tests/bench/corner_blend.py`), and
a clothoid is no native move: it would have to be approximated by one anyway.

Between moves of two feeds the blend is emitted as its two halves (de Casteljau), each at its own
move's feed. The corners of rapids (G0) are blended only where the blend lets the slower move's
feed through (`_free`), given the printer's path acceleration and jerk.

The setback is the largest, up to SETBACK_SHARE of either move, for which the blend stays within
TOL_SHARE of P of the two moves it joins (sampled at SAMPLES points; the deviation of a line-line
blend is exactly proportional to d, of an arc's nearly so: a few rescaling rounds). Every corner is
done at once, in arrays, for speed. On 5-axis moves the tool axis is blended with the position:
each trimmed move ends with the axis it had there (on its great circle), and the blend turns the
axis from there to the axis the next move has where the blend joins it, so A and C follow the
blended path without a jump. (Splitting the blend into pieces whose axes follow a smoothstep,
to ease the axis' rate in, measured far slower on the impeller with today's limiter: every piece
adds a junction where dq/ds steps.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SMOOTH_R = math.radians(0.1)  # the path planner lets such corners through uncapped
MAX_TURN_R = math.radians(179.0)  # beyond this the moves double back: keep the stop
SETBACK_SHARE = 0.45  # of each move, so the blends at its two ends never meet
MIN_SETBACK_D = 5e-3  # mm: below, the blend's tangent would not survive rounding
TOL_SHARE = 0.95  # of P: sampling the blend may miss a little of its peak
SAMPLES = 21
RESCALE_ROUNDS = 5


_T = np.linspace(0.0, 1.0, SAMPLES)
_BERN = np.stack([math.comb(5, i) * _T**i * (1 - _T) ** (5 - i) for i in range(6)], axis=1)


@dataclass(slots=True)
class _Sides:
    """One side (incoming or outgoing) of every corner, as arrays: a line when r is inf."""

    sign: float  # -1: the incoming move (going back from the corner), +1: the outgoing one
    v: np.ndarray  # (n, 3) the corner
    t: np.ndarray  # (n, 3) unit tangent at the corner (lines: the direction)
    c: np.ndarray  # (n, 3) arc centre (lines: the corner)
    nrm: np.ndarray  # (n, 3) arc normal (lines: 0)
    r: np.ndarray  # (n,) radius, inf on lines
    length: np.ndarray  # (n,) length of the move

    def take(self, idx: np.ndarray) -> _Sides:
        return _Sides(self.sign, self.v[idx], self.t[idx], self.c[idx], self.nrm[idx], self.r[idx], self.length[idx])

    def at(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Point, unit tangent and curvature vector a distance d from the corner along the move."""
        arc = np.isfinite(self.r)
        r = np.where(arc, self.r, 1.0)
        phi = (self.sign * d / r)[:, None]
        rel = self.v - self.c
        rot = np.cos(phi) * rel + np.sin(phi) * np.cross(self.nrm, rel)
        p_arc = self.c + rot
        t_arc = np.cross(self.nrm, rot) / r[:, None]
        k_arc = -rot / (r * r)[:, None]
        p_line = self.v + (self.sign * d)[:, None] * self.t
        a = arc[:, None]
        return (np.where(a, p_arc, p_line), np.where(a, t_arc, self.t), np.where(a, k_arc, 0.0))

    def distance(self, pts: np.ndarray) -> np.ndarray:
        """(n, m) distance of points (n, m, 3) to this side's move, from the corner to its far end."""
        w = pts - self.v[:, None, :]
        along = np.einsum("nmk,nk->nm", w, self.t) * self.sign
        along = np.clip(along, 0.0, self.length[:, None])
        d_line = np.linalg.norm(w - (self.sign * along)[..., None] * self.t[:, None, :], axis=2)
        arc = np.isfinite(self.r)
        if not arc.any():
            return d_line
        r = np.where(arc, self.r, 1.0)[:, None]
        wc = pts - self.c[:, None, :]
        h = np.einsum("nmk,nk->nm", wc, self.nrm)
        rel = self.v - self.c
        x = np.einsum("nmk,nk->nm", wc, rel)
        y = np.einsum("nmk,nk->nm", wc, np.cross(self.nrm, rel))
        phi = np.arctan2(y, x) * self.sign  # >= 0 along the move from the corner
        rho = np.hypot(x, y) / r
        inside = (phi >= 0.0) & (phi * r <= self.length[:, None])
        d_arc = np.where(inside, np.hypot(rho - r, h), np.linalg.norm(pts - self.v[:, None, :], axis=2))
        return np.where(arc[:, None], d_arc, d_line)


def _controls(a: _Sides, b: _Sides, d: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    q0, t0, k0 = a.at(d)
    q1, t1, k1 = b.at(d)
    lam = (alpha * np.linalg.norm(q1 - q0, axis=1))[:, None]
    return np.stack(
        [
            q0,
            q0 + lam / 5 * t0,
            q0 + 2 * lam / 5 * t0 + lam * lam / 20 * k0,
            q1 - 2 * lam / 5 * t1 + lam * lam / 20 * k1,
            q1 - lam / 5 * t1,
            q1,
        ],
        axis=1,
    )


def _deviation(a: _Sides, b: _Sides, ctrl: np.ndarray) -> np.ndarray:
    pts = np.einsum("mi,nik->nmk", _BERN, ctrl)
    return np.minimum(a.distance(pts), b.distance(pts)).max(axis=1)


def fit_blends(a: _Sides, b: _Sides, tol: np.ndarray, d_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per corner, (setback, control points (6, 3)) of the largest blend within tol; setback 0
    where none fits."""
    turn = np.arccos(np.clip(np.einsum("nk,nk->n", a.t, b.t), -1.0, 1.0))
    # lam / chord (see the module docstring)
    alpha = 1.0 + (turn / math.pi) ** 2
    target = TOL_SHARE * tol
    d = d_max.copy()
    ctrl = _controls(a, b, d, alpha)
    todo = np.arange(len(tol))
    for _ in range(RESCALE_ROUNDS):
        dev = _deviation(a.take(todo), b.take(todo), ctrl[todo])
        bad = dev > target[todo]
        if not bad.any():
            todo = todo[:0]
            break
        todo, dev = todo[bad], dev[bad]
        d[todo] *= 0.98 * target[todo] / dev
        ctrl[todo] = _controls(a.take(todo), b.take(todo), d[todo], alpha[todo])
    d[todo] = 0.0
    # The two inner points must not pass each other (the curve would loop).
    chord = ctrl[:, 5] - ctrl[:, 0]
    loops = np.einsum("nk,nk->n", ctrl[:, 3] - ctrl[:, 2], chord) < 0.0
    d[loops | (d < MIN_SETBACK_D)] = 0.0
    return d, ctrl


# ---- moves -----------------------------------------------------------------------------------


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors (np.cross costs ten times more on one pair)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def geometry(move: dict, start: np.ndarray) -> dict | None:
    """What the blends need of a line or plane arc (no helix, no full turns); None otherwise."""
    if move["type"] == "line":
        to = np.array(move["to"], dtype=float)
        length = float(np.linalg.norm(to - start))
        if length <= 0.0:
            return None
        u = (to - start) / length
        return {"t0": u, "t1": u, "c": None, "n": None, "r": math.inf, "length": length, "end": to}
    if move["type"] != "arc" or move.get("turns", 0):
        return None
    to = np.array(move["to"], dtype=float)
    c = np.array(move["center"], dtype=float)
    nrm = np.array(move["normal"], dtype=float)
    nrm = nrm / float(np.linalg.norm(nrm))
    r0, r1 = start - c, to - c
    if abs(float(r1 @ nrm)) > 1e-9 or abs(float(r0 @ nrm)) > 1e-9:
        return None  # a helix (or a centre off the start's plane)
    r = float(np.linalg.norm(r0))
    sweep = math.atan2(float(cross(r0, r1) @ nrm), float(r0 @ r1)) % (2 * math.pi)
    if sweep < 1e-9 or r <= 0.0:
        return None
    return {
        "t0": cross(nrm, r0) / r,
        "t1": cross(nrm, r1) / float(np.linalg.norm(r1)),
        "c": c,
        "n": nrm,
        "r": r,
        "length": r * sweep,
        "end": to,
    }


_T_FINE = np.linspace(0.0, 1.0, 4 * SAMPLES)
_BERN4 = np.stack([math.comb(4, i) * _T_FINE**i * (1 - _T_FINE) ** (4 - i) for i in range(5)], axis=1)
_BERN3 = np.stack([math.comb(3, i) * _T_FINE**i * (1 - _T_FINE) ** (3 - i) for i in range(4)], axis=1)


def _free(ctrl: np.ndarray, feed: np.ndarray, accel: float, jerk: float) -> np.ndarray:
    """Per blend (n, 6, 3), whether the path's caps on curves (v^2 kappa <= accel and
    v^3 kappa^2 <= jerk, `printserver.motion.path`) let `feed` (n,) through its sharpest point.

    Why rapids' corners ask this: a jerk-limited dip costs time about as the square root of its
    depth, so a blend whose cap binds far below the speeds either side (blur_torus' 90 degree
    corners within 0.025 mm pass at 8 mm/s between rapids that reach 60 to 200) saves next to
    nothing over a stop, while it joins the rapid and the cut into one stretch of the feed plan,
    at one acceleration: blending every G0 corner measured 113.9 s of motion on blur_torus
    against 113.3 s with its stops. At a slow plunge the blend costs nothing."""
    d1 = np.einsum("mi,nik->nmk", _BERN4, 5.0 * np.diff(ctrl, axis=1))
    d2 = np.einsum("mi,nik->nmk", _BERN3, 20.0 * np.diff(ctrl, 2, axis=1))
    speed = np.maximum(np.linalg.norm(d1, axis=2), 1e-300)
    kappa = (np.linalg.norm(np.cross(d1, d2), axis=2) / speed**3).max(axis=1)
    return (feed * feed * kappa <= accel) & (feed**3 * kappa * kappa <= jerk)


def _split(ctrl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The halves (t in [0, 1/2] and [1/2, 1]) of a Bezier curve's control points (de Casteljau)."""
    rows = [ctrl]
    while len(rows[-1]) > 1:
        rows.append(0.5 * (rows[-1][:-1] + rows[-1][1:]))
    return np.array([r[0] for r in rows]), np.array([r[-1] for r in rows[::-1]])


def _slerp(a: np.ndarray, b: np.ndarray, f: float) -> list[float]:
    cos = max(-1.0, min(1.0, float(a @ b)))
    ang = math.acos(cos)
    if ang < 1e-12:
        return a.tolist()
    v = (math.sin((1 - f) * ang) * a + math.sin(f * ang) * b) / math.sin(ang)
    return (v / float(np.linalg.norm(v))).tolist()


def blend_corners(
    moves: list[dict],
    lines: list[int],
    tolerances: list[float],
    start: tuple,
    rapid: list[bool] | None = None,
    limits: tuple[float, float] | None = None,
) -> int:
    """Insert the blends in place (moves, their source lines and tolerances stay parallel);
    tolerances[k] > 0 marks a move blended within that many mm; the first move starts at
    `start`. A corner of a rapid (`rapid[k]`) is blended only where the blend passes at the
    slower move's feed under `limits` (path acceleration, jerk; see `_free`). Returns how many
    corners were blended."""
    starts: list[np.ndarray] = []
    axes: list[np.ndarray | None] = []  # the tool axis at each move's start
    prev = np.array(start, dtype=float)  # where the first move starts
    axis: np.ndarray | None = None
    geo: list[dict | None] = []
    for m in moves:
        starts.append(prev)
        axes.append(axis)
        geo.append(geometry(m, prev) if m["type"] in ("line", "arc") else None)
        if m["type"] == "nurbs":
            prev = np.array(m["points"][-1], dtype=float)
        elif "to" in m:
            prev = np.array(m["to"], dtype=float)
        if "axis" in m:
            axis = np.array(m["axis"], dtype=float)
            axis /= float(np.linalg.norm(axis))
    corners = []
    for k in range(len(moves) - 1):
        g0, g1 = geo[k], geo[k + 1]
        if g0 is None or g1 is None or not (tolerances[k] > 0.0 and tolerances[k + 1] > 0.0):
            continue
        turn = math.acos(max(-1.0, min(1.0, float(g0["t1"] @ g1["t0"]))))
        if SMOOTH_R < turn < MAX_TURN_R:
            corners.append(k)
    if not corners:
        return 0

    v = np.array([geo[k]["end"] for k in corners])

    def sides(sign: float, idx: list[int], key: str) -> _Sides:
        gs = [geo[i] for i in idx]
        return _Sides(
            sign,
            v,
            np.array([g[key] for g in gs]),
            np.array([g["c"] if g["c"] is not None else v[j] for j, g in enumerate(gs)]),
            np.array([g["n"] if g["n"] is not None else np.zeros(3) for g in gs]),
            np.array([g["r"] for g in gs]),
            np.array([g["length"] for g in gs]),
        )

    a = sides(-1.0, corners, "t1")
    b = sides(+1.0, [k + 1 for k in corners], "t0")
    tol = np.array([min(tolerances[k], tolerances[k + 1]) for k in corners])
    d_max = SETBACK_SHARE * np.minimum(a.length, b.length)
    d, ctrl = fit_blends(a, b, tol, d_max)

    if rapid is not None and limits is not None:
        of_rapid = np.array([rapid[k] or rapid[k + 1] for k in corners])
        slower = np.array([min(moves[k].get("feed", math.inf), moves[k + 1].get("feed", math.inf)) for k in corners])
        d[of_rapid & ~_free(ctrl, slower, *limits)] = 0.0
    blend_at = {k: (d[j], ctrl[j]) for j, k in enumerate(corners) if d[j] > 0.0}
    out_m: list[dict] = []
    out_l: list[int] = []
    out_t: list[float] = []
    for k, m in enumerate(moves):
        if k in blend_at:
            dk, c = blend_at[k]
            m = dict(m, to=c[0].tolist())
            nxt = moves[k + 1]
            feed = min(moves[k].get("feed", math.inf), nxt.get("feed", math.inf))
            if "axis" in m:
                # the trimmed move ends with the axis it had there, the blend ends on the next one's
                a0 = axes[k] if axes[k] is not None else np.array(m["axis"], dtype=float)
                a_end = np.array(moves[k]["axis"], dtype=float)
                a_trim = np.array(_slerp(a0, a_end, 1.0 - dk / geo[k]["length"]))
                a_next = np.array(
                    _slerp(a_end, np.array(nxt.get("axis", a_end), dtype=float), dk / geo[k + 1]["length"])
                )
                m["axis"] = a_trim.tolist()
            out_m.append(m)
            out_l.append(lines[k])
            out_t.append(tolerances[k])
            halves = [(c, feed, a_next if "axis" in m else None)]
            f_in, f_out = moves[k].get("feed", math.inf), nxt.get("feed", math.inf)
            if f_in != f_out:
                # Each half at its own move's feed: a slow plunge does not slow the rapid before it.
                first, second = _split(c)
                a_mid = np.array(_slerp(a_trim, a_next, 0.5)) if "axis" in m else None
                halves = [(first, f_in, a_mid), (second, f_out, halves[0][2])]
            for pts, f, ax in halves:
                blend = {"type": "nurbs", "degree": 5, "points": pts.tolist()}
                if math.isfinite(f):
                    blend["feed"] = f
                if ax is not None:
                    blend["axis"] = ax.tolist()
                out_m.append(blend)
                # the blend is the corner of this move, on its source line
                out_l.append(lines[k])
                out_t.append(0.0)
            continue
        out_m.append(m)
        out_l.append(lines[k])
        out_t.append(tolerances[k])
    moves[:], lines[:], tolerances[:] = out_m, out_l, out_t
    return len(blend_at)
