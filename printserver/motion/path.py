"""Native paths (lines, arcs, NURBS, dwells) parameterized by arc length s, in mm.

The paper (section 1.1) hands moves to the controller "in their native mathematical form" instead
of tessellating them; this module turns a checked job document into one continuous path that the
trajectory generator samples at s every step, plus the speed zones the S-curve must respect.

Geometry, per move (contract section 2):
- line: from the current point to `to`. The job's first line, when it goes nowhere (it ends
  where the job starts, in the same orientation), is done already and left out.
- arc: counter-clockwise about `normal` (right-hand rule) from the current point around `center`
  to `to`, plus `turns` full turns. Helical extension: `to` may be offset from the start along
  `normal`; the path is then a helix rising uniformly with the angle. The center itself must lie
  in the plane through the start normal to `normal`.
- nurbs: see printserver.motion.nurbs (arc-length table, Hermite pieces).
- dwell: a stop at the current point for `seconds`.
- pause: a stop at the current point until the operator resumes (a program stop, M0/M1).

Speed zones (for printserver.motion.scurve): the feed of each move, min(move feed or job feed,
feed_max); on curved moves v^2 kappa <= accel (centripetal acceleration) and v^3 kappa^2 <= jerk
(the jerk of uniform motion on a circle is v^3 / r^2); a point cap at every corner whose tangent
turns by more than 0.1 degree, and v = 0 at every dwell. A corner's cap is 0 unless `step_t` is
given: then it is the speed whose change of direction within one step stays within accel,
v = accel * step_t / (2 sin(angle / 2)).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from operator import attrgetter
from typing import Literal, cast

import numpy as np

from printserver.config import CartesianLimits
from printserver.jobdoc import JobDoc, JobError
from printserver.motion.columns import Columns
from printserver.motion.nurbs import NurbsTable, build_table
from printserver.motion.orientation import Slerp
from printserver.motion.pose import Pose
from printserver.motion.scurve import SpeedZone, Zones, zone_rows

EQUAL_D = 1e-3  # points closer than this are equal (contract section 2)
EQUAL_R = 1e-6  # rad: orientations closer than this are equal (a micrometre a metre from the tool)
RADIUS_REL = 1e-3  # relative difference of an arc's start and end radii that is accepted
SMOOTH_R = math.radians(0.1)  # junctions turning less than this flow through uncapped
ZONE_MERGE = 1.05  # neighbouring NURBS pieces whose speed caps differ less than this share a zone
APPROACH = -1  # move index of the approach line

Vec = tuple[float, float, float]


def _floats(v: np.ndarray) -> Vec:
    x, y, z = v.tolist()
    return x, y, z


class _Segment:
    __slots__ = ("s0", "length_d", "move_index", "feed_v", "orient")
    s0: float
    length_d: float
    move_index: int
    feed_v: float
    orient: Slerp | None

    def position(self, sl: float) -> np.ndarray:
        raise NotImplementedError

    @staticmethod
    def positions(segs: Sequence[_Segment], k: np.ndarray, sl: np.ndarray) -> np.ndarray:
        """`segs[k[i]].position(sl[i])` for every i at once, segs all of the class's kind."""
        raise NotImplementedError

    def tangent(self, sl: float) -> np.ndarray:
        raise NotImplementedError

    def end_tangents(self) -> tuple[Vec, Vec]:
        """The unit tangents at the start and at the end."""
        return _floats(self.tangent(0.0)), _floats(self.tangent(self.length_d))

    def curvature_zones(self) -> list[tuple[float, float, float]]:
        """(s_begin, s_end, kappa) in local s, empty for a straight segment."""
        return []

    def kinks(self) -> tuple[tuple[float, float], ...]:
        return ()


class _Line(_Segment):
    __slots__ = ("p0", "d")

    # Plain floats: a job of short lines builds one per move.
    def __init__(self, p0: Vec, length_d: float, d: Vec):
        self.p0, self.length_d, self.d = p0, length_d, d

    @classmethod
    def between(cls, p0: Vec, p1: Vec) -> _Line | None:
        """The line from p0 to p1; None when they are equal (closer than EQUAL_D)."""
        dx, dy, dz = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
        n = math.sqrt(dx * dx + dy * dy + dz * dz)
        return cls(p0, n, (dx / n, dy / n, dz / n)) if n >= EQUAL_D else None

    def end_tangents(self) -> tuple[Vec, Vec]:
        return self.d, self.d

    def position(self, sl: float) -> np.ndarray:
        p, d = self.p0, self.d
        return np.array((p[0] + d[0] * sl, p[1] + d[1] * sl, p[2] + d[2] * sl))

    @staticmethod
    def positions(segs: Sequence[_Segment], k: np.ndarray, sl: np.ndarray) -> np.ndarray:
        lines = cast("Sequence[_Line]", segs)
        return np.array([g.p0 for g in lines])[k] + np.array([g.d for g in lines])[k] * sl[:, None]

    def tangent(self, sl: float) -> np.ndarray:
        return np.array(self.d)


class _Arc(_Segment):
    __slots__ = ("c", "u", "v", "n", "r", "k_phi", "k_n", "kappa")

    def __init__(self, c: np.ndarray, u: np.ndarray, v: np.ndarray, n: np.ndarray, r: float, theta: float, rise: float):
        self.c, self.u, self.v, self.n = (tuple(float(x) for x in a) for a in (c, u, v, n))
        self.r = r
        self.length_d = math.hypot(r * theta, rise)
        self.k_phi = theta / self.length_d  # angle per mm of path
        self.k_n = rise / self.length_d  # rise along the normal per mm of path
        self.kappa = r * self.k_phi * self.k_phi  # a helix: r / (r^2 + (rise/theta)^2)

    def position(self, sl: float) -> np.ndarray:
        phi = sl * self.k_phi
        a, b, h = self.r * math.cos(phi), self.r * math.sin(phi), sl * self.k_n
        c, u, v, n = self.c, self.u, self.v, self.n
        return np.array(
            (
                c[0] + a * u[0] + b * v[0] + h * n[0],
                c[1] + a * u[1] + b * v[1] + h * n[1],
                c[2] + a * u[2] + b * v[2] + h * n[2],
            )
        )

    @staticmethod
    def positions(segs: Sequence[_Segment], k: np.ndarray, sl: np.ndarray) -> np.ndarray:
        arcs = cast("Sequence[_Arc]", segs)
        c, u, v, n = (np.array([getattr(g, f) for g in arcs])[k] for f in ("c", "u", "v", "n"))
        r, k_phi, k_n = (np.array([getattr(g, f) for g in arcs])[k] for f in ("r", "k_phi", "k_n"))
        phi = sl * k_phi
        a, b, h = (r * np.cos(phi))[:, None], (r * np.sin(phi))[:, None], (sl * k_n)[:, None]
        return c + a * u + b * v + h * n

    def tangent(self, sl: float) -> np.ndarray:
        phi = sl * self.k_phi
        a, b = -self.r * self.k_phi * math.sin(phi), self.r * self.k_phi * math.cos(phi)
        u, v, n, k = self.u, self.v, self.n, self.k_n
        return np.array(
            (a * u[0] + b * v[0] + k * n[0], a * u[1] + b * v[1] + k * n[1], a * u[2] + b * v[2] + k * n[2])
        )

    def curvature_zones(self) -> list[tuple[float, float, float]]:
        return [(0.0, self.length_d, self.kappa)]


class _Nurbs(_Segment):
    __slots__ = ("table",)

    def __init__(self, table: NurbsTable):
        self.table = table
        self.length_d = table.length_d

    def position(self, sl: float) -> np.ndarray:
        return self.table.position(sl)

    @staticmethod
    def positions(segs: Sequence[_Segment], k: np.ndarray, sl: np.ndarray) -> np.ndarray:
        out = np.empty((len(k), 3))
        for i, g in enumerate(cast("Sequence[_Nurbs]", segs)):
            rows = k == i
            out[rows] = g.table.positions(sl[rows])
        return out

    def tangent(self, sl: float) -> np.ndarray:
        return self.table.tangent(sl)

    def curvature_zones(self) -> list[tuple[float, float, float]]:
        t = self.table
        return [(float(t.s_d[i]), float(t.s_d[i + 1]), float(k)) for i, k in enumerate(t.kappa_max)]

    def kinks(self) -> tuple[tuple[float, float], ...]:
        return self.table.kinks


class Path:
    """A continuous path over s in [0, length_d]; see the module docstring."""

    def __init__(
        self,
        segments: Sequence[_Segment],
        dwells: tuple[tuple[float, float], ...],
        zones: Sequence[SpeedZone],
        kind: Literal["axis", "quat"] | None,
        start: Pose,
        pauses: tuple[tuple[float, str | None], ...] = (),
    ):
        self._segs = segments
        if isinstance(segments, _Segments):
            self._s0, self._s0_arr = segments.s0.tolist(), segments.s0
        else:
            self._s0 = [seg.s0 for seg in segments]
            self._s0_arr = np.array(self._s0)
        self._cur = 0
        self.length_d = segments[-1].s0 + segments[-1].length_d
        self.dwells = dwells
        self.pauses = pauses  # (s, message) of every program stop
        self._zones = zones
        self._kind = kind
        self._start = start

    def _seg(self, s_d: float) -> _Segment:
        seg = self._segs[self._cur]
        # the trajectory moves forward a little each step: the last segment is almost always right
        if seg.s0 <= s_d < seg.s0 + seg.length_d:
            return seg
        i = bisect_right(self._s0, s_d) - 1
        self._cur = 0 if i < 0 else i
        return self._segs[self._cur]

    def _local(self, s_d: float) -> tuple[_Segment, float]:
        seg = self._seg(s_d)
        return seg, min(max(s_d - seg.s0, 0.0), seg.length_d)

    def position(self, s_d: float) -> np.ndarray:
        seg, sl = self._local(s_d)
        return seg.position(sl)

    def tangent(self, s_d: float) -> np.ndarray:
        """The unit direction of travel at s."""
        seg, sl = self._local(s_d)
        return seg.tangent(sl)

    def pose(self, s_d: float) -> Pose:
        seg, sl = self._local(s_d)
        xyz = seg.position(sl)
        if self._kind is None:
            return Pose(xyz, axis=self._start.axis, quat=self._start.quat)
        orient = seg.orient
        assert orient is not None  # every segment has one when the job orients the tool
        o = orient.at(sl / seg.length_d)
        return Pose(xyz, axis=o) if self._kind == "axis" else Pose(xyz, quat=o)

    def poses(self, s_d: np.ndarray) -> Pose:
        """`pose` at every s of an array at once: one Pose whose arrays have a row per s."""
        k = np.maximum(np.searchsorted(self._s0_arr, s_d, side="right") - 1, 0)
        first = int(k.min())
        segs = self._segs[first : int(k.max()) + 1]
        k = k - first
        length = np.array([g.length_d for g in segs])[k]
        sl = np.minimum(np.maximum(s_d - self._s0_arr[k + first], 0.0), length)
        xyz = np.empty((len(s_d), 3))
        kinds = [type(g) for g in segs]
        for kind in set(kinds):
            mine = np.array([t is kind for t in kinds])
            rows = mine[k]
            xyz[rows] = kind.positions([g for g, m in zip(segs, mine) if m], (np.cumsum(mine) - 1)[k[rows]], sl[rows])
        n = len(s_d)
        if self._kind is None:
            a, q = self._start.axis, self._start.quat
            return Pose(
                xyz,
                axis=None if a is None else np.broadcast_to(a, (n, len(a))),
                quat=None if q is None else np.broadcast_to(q, (n, len(q))),
            )
        orients = [g.orient for g in segs]
        assert all(o is not None for o in orients)  # every segment has one when the job orients the tool
        o = Slerp.at_many(cast("list[Slerp]", orients), k, sl / length)
        return Pose(xyz, axis=o) if self._kind == "axis" else Pose(xyz, quat=o)

    def __reduce__(self) -> tuple:
        # A big job's path crosses processes (door, server, dry run): as columns of numbers, not
        # as a pickled object per segment and zone.
        return (
            _path_from,
            (_pack(self._segs), zone_rows(self._zones), self.dwells, self._kind, self._start, self.pauses),
        )

    def move_index(self, s_d: float) -> int:
        """Index into job.moves of the move at s; the approach line is -1."""
        return self._seg(s_d).move_index

    def move_bounds(self) -> list[tuple[int, float, float]]:
        """(move index, s_begin, s_end) of every geometric move, in path order."""
        return [(seg.move_index, seg.s0, seg.s0 + seg.length_d) for seg in self._segs]

    def zones(self) -> list[SpeedZone]:
        return list(self._zones)

    def curvature_pieces(self) -> list[tuple[float, float, float]]:
        """(s_begin, s_end, largest curvature 1/mm) of every curved stretch, in path order."""
        return [(seg.s0 + a, seg.s0 + b, k) for seg in self._segs for a, b, k in seg.curvature_zones()]

    def polyline(self, max_points: int) -> np.ndarray:
        """At most max_points points along the path, every move's ends included when they fit."""
        if max_points < 2:
            raise ValueError(f"polyline needs max_points >= 2, got {max_points}")
        ends = sorted({0.0, self.length_d, *self._s0})
        if len(ends) <= max_points // 2:
            fill = np.linspace(0.0, self.length_d, max_points - len(ends))
            s = np.unique(np.concatenate([ends, fill]))
        else:
            s = np.linspace(0.0, self.length_d, max_points)
        return np.array([self.position(float(x)) for x in s])


# Across processes a segment is its kind, the slots all kinds have and its kind's own.
_COMMON = ("s0", "length_d", "move_index", "feed_v")
_OWN: dict[type[_Segment], tuple[str, ...]] = {
    _Line: ("p0", "d"),
    _Arc: ("c", "u", "v", "n", "r", "k_phi", "k_n", "kappa"),
    _Nurbs: ("table",),
}
_KINDS = tuple(_OWN)


def _pack(segs: Sequence[_Segment]) -> tuple:
    if isinstance(segs, _Segments):  # unpacked only as far as a run went: packed as they came
        return segs.packed
    code = {kind: i for i, kind in enumerate(_KINDS)}
    kinds = np.array([code[type(g)] for g in segs], dtype=np.int8)
    common = [np.array([getattr(g, f) for g in segs]) for f in _COMMON]
    own = []
    for kind, fields in _OWN.items():
        mine = [g for g in segs if type(g) is kind]
        # numbers as arrays; a NURBS keeps its table (few curves, each a table of arrays)
        own.append(
            [
                [getattr(g, f) for g in mine] if kind is _Nurbs else np.array([getattr(g, f) for g in mine])
                for f in fields
            ]
        )
    o = [g.orient for g in segs if g.orient is not None]
    orient = None
    if o:
        has = np.array([g.orient is not None for g in segs])
        orient = (has, np.array([x.a for x in o]), np.array([x.b for x in o]), np.array([x.angle_r for x in o]))
    return kinds, common, own, orient


class _Segments(Columns[_Segment]):
    """A path's segments as `_pack` packed them, each made when it is first asked for: a big job's
    hundred thousand cost nothing until the run reaches them, one at a time."""

    def __init__(self, kinds: np.ndarray, common: list[np.ndarray], own: list[list], orient: tuple | None) -> None:
        self.packed = (kinds, common, own, orient)
        self._kinds = kinds.tolist()
        # each segment's row among those of its kind, and among those with an orientation
        self._row = np.zeros(len(kinds), dtype=np.int64)
        for code in range(len(_KINDS)):
            mine = kinds == code
            self._row[mine] = np.arange(int(mine.sum()))
        self._common = common
        self._own = own
        self._orient = orient
        if orient is not None:
            self._orient_row = np.cumsum(orient[0]) - 1
        self._made: list[_Segment | None] = [None] * len(kinds)
        self.s0 = common[0]

    def __len__(self) -> int:
        return len(self._made)

    def _make(self, k: int) -> _Segment:
        # made once: the path keeps its segments (its cursor, a NURBS's table)
        g = self._made[k]
        if g is None:
            g = self._made[k] = self._build(k)
        return g

    def _build(self, k: int) -> _Segment:
        code = self._kinds[k]
        kind = _KINDS[code]
        row = int(self._row[k])
        g = kind.__new__(kind)
        for f, column in zip(_OWN[kind], self._own[code]):
            v = column[row]
            # numbers as they were packed: floats, and vectors as tuples of floats
            setattr(g, f, v if isinstance(column, list) else tuple(v.tolist()) if column.ndim == 2 else v.item())
        for f, column in zip(_COMMON, self._common):
            setattr(g, f, column[k].item())
        g.orient = None
        if self._orient is not None and self._orient[0][k]:
            _, a, b, w = self._orient
            i = int(self._orient_row[k])
            g.orient = Slerp(a[i], b[i], w[i].item())
        return g


def _path_from(segs: tuple, zones: np.ndarray, dwells, kind, start: Pose, pauses) -> Path:
    return Path(_Segments(*segs), dwells, Zones(zones), kind, start, pauses)


def _vec(v) -> np.ndarray:
    return np.asarray(v, dtype=float)


def _caps(kappa: float, v_feed: float, cart: CartesianLimits) -> float:
    if kappa <= 0.0:
        return v_feed
    return min(v_feed, math.sqrt(cart.accel / kappa), (cart.jerk / (kappa * kappa)) ** (1.0 / 3.0))


def _arc(i: int, m, p0: np.ndarray, planar: bool) -> tuple[_Arc | None, list[tuple[str, str]]]:
    here = f"moves[{i}]"
    n = _vec(m.normal)
    nn = float(np.linalg.norm(n))
    if nn < 1e-9:
        return None, [(f"{here}.normal", "the normal must not be the zero vector")]
    n = n / nn
    if planar and (abs(n[0]) > 1e-9 or abs(n[1]) > 1e-9):
        return None, [(f"{here}.normal", "a planar mechanism needs arcs about the z axis, normal [0, 0, ±1]")]
    c = _vec(m.center)
    rs = p0 - c
    off = float(rs @ n)
    if abs(off) > EQUAL_D:
        return None, [
            (
                f"{here}.center",
                f"the center is {off:.4g} mm off the arc's plane through the start point, normal to `normal`",
            )
        ]
    rs = rs - off * n
    r0 = float(np.linalg.norm(rs))
    if r0 < EQUAL_D:
        return None, [(f"{here}.center", "the center coincides with the start point")]
    rt = _vec(m.to) - c
    rise = float(rt @ n) - off
    rt = rt - float(rt @ n) * n
    r1 = float(np.linalg.norm(rt))
    if abs(r0 - r1) > RADIUS_REL * max(r0, r1):
        return None, [
            (
                f"{here}.center",
                f"the start (radius {r0:.6g} mm) and `to` (radius {r1:.6g} mm) are not equidistant from the center",
            )
        ]
    u = rs / r0
    v = np.array([n[1] * u[2] - n[2] * u[1], n[2] * u[0] - n[0] * u[2], n[0] * u[1] - n[1] * u[0]])  # n x u
    phi = math.atan2(float(rt @ v), float(rt @ u)) % (2.0 * math.pi)
    if r0 * phi < EQUAL_D or r0 * (2.0 * math.pi - phi) < EQUAL_D:
        phi = 0.0
    theta = phi + 2.0 * math.pi * m.turns
    if theta == 0.0:
        return None, [(f"{here}.to", "the arc ends where it starts (zero length): give turns: 1 for a full circle")]
    return _Arc(c + off * n, u, v, n, r0, theta, rise), []


def _nurbs(m) -> _Nurbs | None:
    if float(np.sum(np.linalg.norm(np.diff(_vec(m.points), axis=0), axis=1))) < EQUAL_D:
        return None  # the control polygon bounds the curve's length
    table = build_table(m.points, m.degree, m.weights, m.knots)
    return _Nurbs(table) if table.length_d >= EQUAL_D else None


def _planar_errors(i: int, m) -> list[tuple[str, str]]:
    errs = []
    fields = {"line": ("to",), "arc": ("to", "center")}.get(m.type, ())
    for f in fields:
        z = getattr(m, f)[2]
        if abs(z) > EQUAL_D:
            errs.append((f"moves[{i}].{f}", f"a planar mechanism needs z = 0, got z = {z:.6g}"))
    if m.type == "nurbs":
        for j, p in enumerate(m.points):
            if abs(p[2]) > EQUAL_D:
                errs.append((f"moves[{i}].points[{j}]", f"a planar mechanism needs z = 0, got z = {p[2]:.6g}"))
                break
    return errs


def _orientation_kind(job: JobDoc) -> Literal["axis", "quat"] | None:
    for m in job.moves:
        if m.axis is not None:
            return "axis"
        if m.orientation is not None:
            return "quat"
    return None


def build_path(
    job: JobDoc,
    start: Pose,
    cart: CartesianLimits,
    *,
    planar: bool = False,
    step_t: float | None = None,
    at_feed_max: bool = False,
) -> Path:
    """The path of a parsed job from the start pose; JobError lists every geometric problem.
    `at_feed_max` builds every move's zones at feed_max, whatever its programmed feed: the safety
    caps alone, as the feed plan wants them (it keeps the feeds apart, for the override).

    Orientation: each move's `axis` or `orientation` is its end orientation, reached along the move
    by its arc-length fraction. The start orientation is the start pose's; when the start pose has
    none of the kind the job uses, the job's first orientation holds from the start.
    """
    errs: list[tuple[str, str]] = []
    kind = _orientation_kind(job)
    field = {"axis": "axis", "quat": "orientation", None: ""}[kind]
    if kind is None:
        cur_o = None
    else:
        have = start.axis if kind == "axis" else start.quat
        first = next(getattr(m, field) for m in job.moves if getattr(m, field) is not None)
        cur_o = _vec(have if have is not None else first)
        cur_o = cur_o / np.linalg.norm(cur_o)
    cur = _floats(_vec(start.xyz))
    nominal = cur  # where the document says the last move ended; an arc may end up to 1e-3 r off it
    segs: list[_Segment] = []
    dwell_at: list[tuple[float, float]] = []
    pause_at: list[tuple[float, str]] = []
    s = 0.0

    def add(seg: _Segment, move_index: int, feed_v: float, end_o: np.ndarray | None) -> None:
        nonlocal s, cur_o
        seg.s0, seg.move_index, seg.feed_v = s, move_index, feed_v
        seg.orient = None
        if cur_o is not None and end_o is not None:
            seg.orient = Slerp.between(cur_o, end_o, quaternion=kind == "quat")
        if seg.orient is not None and kind == "axis" and seg.orient.opposite:
            errs.append(
                (f"moves[{move_index}].axis", "turns the tool axis half round: no unique great circle; split the move")
            )
        segs.append(seg)
        s += seg.length_d
        cur_o = end_o

    moved = False  # a move that goes somewhere came before
    job_feed_v = cart.feed_max if at_feed_max else min(job.feed, cart.feed_max)
    for i, m in enumerate(job.moves):
        feed_v = cart.feed_max if at_feed_max else min(m.feed if m.feed is not None else job.feed, cart.feed_max)
        if m.type == "dwell":
            dwell_at.append((s, m.seconds))
            continue
        if m.type == "pause":
            # A program stop is a stop point the run waits at, as at a dwell, until resumed.
            dwell_at.append((s, 0.0))
            pause_at.append((s, m.message or f"program stop (moves[{i}])"))
            continue
        end_o = cur_o if kind is None or getattr(m, field) is None else _vec(getattr(m, field))
        first, moved = not moved, True
        if planar:
            bad = _planar_errors(i, m)
            if bad:
                errs.extend(bad)
                continue
        if m.type == "line":
            to = m.to
            line = _Line.between(cur, to)
            if line is None:
                turns = (
                    cur_o is not None
                    and end_o is not None
                    and Slerp.between(cur_o, end_o, quaternion=kind == "quat").angle_r >= EQUAL_R
                )
                # The job's first line to where it starts is done already: the machine stands
                # there (the same job run twice, a program that goes to its start first).
                if not first or turns:
                    errs.append((f"moves[{i}].to", "zero-length line: it ends where it starts"))
                continue
            add(line, i, feed_v, end_o)
            cur = nominal = to
        elif m.type == "arc":
            arc, bad = _arc(i, m, _vec(cur), planar)
            if arc is None:
                errs.extend(bad)
                cur = nominal = m.to  # go on from where the document says, to find later problems too
                continue
            add(arc, i, feed_v, end_o)
            cur, nominal = _floats(arc.position(arc.length_d)), m.to
        else:
            p0 = m.points[0]
            gap = float(np.linalg.norm(_vec(p0) - _vec(nominal)))
            if gap >= EQUAL_D and (segs or errs):
                errs.append(
                    (
                        f"moves[{i}].points[0]",
                        f"the curve starts {gap:.4g} mm from where the previous move "
                        f"ended, {np.round(nominal, 4).tolist()}",
                    )
                )
                cur = nominal = m.points[-1]
                continue
            bridge_line = _Line.between(cur, p0)
            if bridge_line is not None:
                # before the first move: the approach; later: bridges an arc's end that is off its `to`
                bridge = APPROACH if not segs else i
                add(bridge_line, bridge, job_feed_v if not segs else feed_v, cur_o)
            nurbs = _nurbs(m)
            if nurbs is None:
                errs.append((f"moves[{i}].points", "zero-length curve: all its points coincide"))
                continue
            add(nurbs, i, feed_v, end_o)
            cur = _floats(nurbs.position(nurbs.length_d))
            nominal = m.points[-1]
    if not errs and not segs:
        errs.append(
            ("moves", "the job has no move that goes anywhere (only dwells and pauses, or a first line to its start)")
        )
    if errs:
        raise JobError(errs)
    return Path(segs, tuple(dwell_at), _zones(segs, dwell_at, cart, step_t), kind, start, tuple(pause_at))


def _corner_v(angle_r: float, v_feed: float, cart: CartesianLimits, step_t: float | None) -> float:
    if step_t is None:
        return 0.0
    return min(v_feed, cart.accel * step_t / (2.0 * math.sin(0.5 * angle_r)))


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The angle between the vectors of each row of a and b."""
    (ax, ay, az), (bx, by, bz) = a.T, b.T
    na, nb = np.sqrt(ax * ax + ay * ay + az * az), np.sqrt(bx * bx + by * by + bz * bz)
    return np.arccos(np.clip((ax * bx + ay * by + az * bz) / (na * nb), -1.0, 1.0))


def _zones(
    segs: list[_Segment], dwells: list[tuple[float, float]], cart: CartesianLimits, step_t: float | None
) -> list[SpeedZone]:
    spans: list[list[float]] = []  # [s_begin, s_end, v] merged as they come
    points: list[SpeedZone] = [SpeedZone(d, d, 0.0) for d, _ in dwells]
    stops = {d for d, _ in dwells}

    def span(a: float, b: float, v: float) -> None:
        if spans and spans[-1][2] == v and spans[-1][1] == a:
            spans[-1][1] = b
        else:
            spans.append([a, b, v])

    # Junctions: the tangent's turn from each segment's end to the next one's start, all at once.
    ends = np.array([seg.end_tangents() for seg in segs]).reshape(len(segs), 2, 3)
    turns = _angles(ends[:-1, 1], ends[1:, 0]).tolist()
    for k, seg in enumerate(segs):
        pieces = seg.curvature_zones()
        if not pieces:
            span(seg.s0, seg.s0 + seg.length_d, seg.feed_v)
        else:
            caps = [(seg.s0 + a, seg.s0 + b, _caps(kap, seg.feed_v, cart)) for a, b, kap in pieces]
            g0, lo, hi = caps[0][0], caps[0][2], caps[0][2]
            for a, _b, v in caps[1:]:
                if max(hi, v) > ZONE_MERGE * min(lo, v):
                    span(g0, a, lo)
                    g0, lo, hi = a, v, v
                else:
                    lo, hi = min(lo, v), max(hi, v)
            span(g0, seg.s0 + seg.length_d, lo)
        for s_local, ang in seg.kinks():
            points.append(SpeedZone(seg.s0 + s_local, seg.s0 + s_local, _corner_v(ang, seg.feed_v, cart, step_t)))
        if k + 1 < len(segs):
            nxt = segs[k + 1]
            ang = turns[k]
            if ang > SMOOTH_R and nxt.s0 not in stops:
                at = nxt.s0
                points.append(SpeedZone(at, at, _corner_v(ang, min(seg.feed_v, nxt.feed_v), cart, step_t)))
    zones = [SpeedZone(a, b, v) for a, b, v in spans] + points
    zones.sort(key=attrgetter("s_begin", "s_end"))
    return zones
