"""The S-curve profile generator along the path length (paper section 4.1, Fig. 1).

A jerk-limited 1-D generator stepped every Ts. At every step it re-plans, from whatever speed and
acceleration it has, the minimum-time jerk-limited change to its target speed (the velocity
profile of `time_to_stop` shifted by the target: jerk -J, plateau at -A, +J, or the mirror image;
eqs. 1-6 with the corrections derived there), and integrates that plan *exactly* over the step,
switching jerk inside the step where the plan does. The samples are therefore samples of one
continuous jerk-limited trajectory: no overshoot of the set speed, a = 0 exactly once the set
speed is reached, and no chatter, because re-planning from a point of an optimal plan gives the
rest of the same plan.

The target is min(set speed, cap of the zone we are in, braking target). Zones ahead are
position constraints. For zone k with (s_b, v_z) the generator's own slowdown is the plan to
(v_z, a = 0); a state is past the boundary iff its release speed v + a|a|/(2J) exceeds v_z and
that slowdown, of length D = d_stop(v - v_z, a) + v_z t_stop(v - v_z, a), overshoots s_b. (This
is conservative: dipping below v_z and coming back can be shorter, but arriving at the cap with
a = 0 is what we want.) The generator never crosses the boundary: when the step's plan would,
it finds the instant inside the step where the plan reaches it (bracketed secant, Illinois
variant), switches there to the slowdown, and keeps v_z as its braking target until s_b. The
slowdown lands on (s_b, v_z, a = 0) to rounding, which is what makes it stop exactly at the end
of the path and at stop points (v_max = 0), and rest-to-rest in minimum time: accelerate as hard
as allowed until the braking boundary, then brake, the switching instant not rounded to the grid.

`PathState.j` is the mean jerk over the last step, (a_k - a_{k-1}) / Ts; inside a step the jerk
is piecewise constant in {-J, 0, +J}.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numba
import numpy as np

from printserver.motion.columns import Columns
from printserver.motion.time_to_stop import phases_distance, stop_phases

# Positions closer than this (mm) are the same point: the slowdown lands on its target to ~1e-10.
_S_TOL = 1e-7


@dataclass(slots=True)
class PathState:
    """s mm along the path, v mm/s, a mm/s^2, j mm/s^3 (mean jerk over the last step)."""

    s: float
    v: float
    a: float
    j: float = 0.0


@dataclass(frozen=True, slots=True)
class SpeedZone:
    """v <= v_max for s in [s_begin, s_end]; s_begin == s_end is a point cap, and a point cap
    with v_max = 0 is a stop point (a sharp corner, a dwell). A `feed` zone is a programmed feed,
    which the operator's override scales (`SCurveProfile.set_feed_scale`); the others are safety
    caps (curvature, corners, dwells, the machine's feed_max) that no override lifts."""

    s_begin: float
    s_end: float
    v_max: float
    feed: bool = False


@dataclass(frozen=True, slots=True)
class _Entry:
    """One piece of the normalised, non-overlapping cap function (touching pieces allowed)."""

    b: float
    e: float
    c: float
    stop: SpeedZone | None  # the caller's zone, for stop points


class Zones(Columns[SpeedZone]):
    """Speed zones kept as rows (`zone_rows`): a big plan has hundreds of thousands, and what
    steps it needs no object per zone."""

    __slots__ = ("rows",)

    def __init__(self, rows: np.ndarray) -> None:
        self.rows = rows.reshape(-1, 4)

    def __len__(self) -> int:
        return len(self.rows)

    def _make(self, k: int) -> SpeedZone:
        b, e, v, f = self.rows[k].tolist()
        return SpeedZone(b, e, v, f == 1.0)

    def __iter__(self) -> Iterator[SpeedZone]:
        return (SpeedZone(b, e, v, f == 1.0) for b, e, v, f in self.rows.tolist())


def zone_rows(zones: Sequence[SpeedZone]) -> np.ndarray:
    """Speed zones as rows (s_begin, s_end, v_max, feed): how a big plan's zones are kept."""
    if isinstance(zones, Zones):
        return zones.rows
    return np.array([(z.s_begin, z.s_end, z.v_max, z.feed) for z in zones], dtype=float).reshape(-1, 4)


def _checked(zones: Sequence[SpeedZone] | np.ndarray, length: float) -> np.ndarray:
    """The zones as rows (`zone_rows`, or given so), each checked; ValueError names the first bad
    one and what is wrong with it."""
    if isinstance(zones, (np.ndarray, Zones)):
        rows = zone_rows(zones) if isinstance(zones, Zones) else zones.reshape(-1, 4)
    else:
        for k, z in enumerate(zones):
            if not isinstance(z, SpeedZone):
                raise ValueError(f"zone {k}: expected a SpeedZone, got {type(z).__name__}")
        rows = zone_rows(zones)
    b, e, v = rows[:, 0], rows[:, 1], rows[:, 2]
    with np.errstate(invalid="ignore"):
        checks = (
            (~(np.isfinite(b) & np.isfinite(e)), "s_begin, s_end must be finite, got {b}, {e}"),
            (~((b >= 0.0) & (b <= e) & (e <= length)), "[{b}, {e}] is not inside the path [0, " + f"{length}]"),
            (np.isnan(v) | (v < 0.0), "v_max must be >= 0, got {v}"),
            ((v == 0.0) & (e > b), "a zone with v_max = 0 must be a point, got [{b}, {e}]"),
        )
    bad = np.logical_or.reduce([c for c, _ in checks]) if len(rows) else np.zeros(0, dtype=bool)
    if bad.any():
        k = int(np.argmax(bad))
        why = next(text for c, text in checks if c[k])
        z = SpeedZone(float(b[k]), float(e[k]), float(v[k]))
        raise ValueError(f"zone {k}: " + why.format(b=z.s_begin, e=z.s_end, v=z.v_max))
    return rows


class _Sweep:
    """The zones ordered for the sweep into the normalised, non-overlapping cap function (once per
    profile: a big plan's take tens of milliseconds), and the sweep itself (`entries`), at any
    feed scale and from any point on: an override on a big job costs no sweep from its start."""

    def __init__(self, rows: np.ndarray, length: float, objects: Sequence[SpeedZone] | None) -> None:
        b, e, v = rows[:, 0], rows[:, 1], rows[:, 2]
        feed = rows[:, 3] == 1.0
        self.length = length
        self.objects = objects
        self.rows = rows
        # Arrays, read an item at a time as the sweep goes: lists or dicts of a big plan's would
        # hold the interpreter's lock for many milliseconds each to make, while the loop waits.
        stop_rows = np.flatnonzero(v == 0.0)  # at every feed scale: it is never 0
        self.stop_at, first = np.unique(b[stop_rows], return_index=True)  # the stop points ...
        self.stop_row = stop_rows[first]  # ... and the first zone of each
        # The points sorted by stable sorts of nearly sorted data (runs, which a merge sort
        # takes as they come): a few milliseconds each where one quicksort of them all took 20.
        ends = np.concatenate([np.sort(b, kind="stable"), np.sort(e, kind="stable")])
        ends = np.sort(ends, kind="stable")
        self.points = ends[np.concatenate([[True], ends[1:] != ends[:-1]])] if len(ends) else ends
        order = np.argsort(b, kind="stable")
        self.zb, self.ze, self.zv, self.zf, self.zk = b[order], e[order], v[order], feed[order], order

    def _stop_zone(self, k: int, scale: float) -> SpeedZone:
        """The caller's zone k of a stop point (one made alike when scaled or not given)."""
        z = self.objects[k] if self.objects is not None else None
        if z is None or (z.feed and scale != 1.0):
            b, e, _, f = self.rows[k].tolist()
            z = SpeedZone(b, e, 0.0, f == 1.0)
        return z

    def entries(self, scale: float, s_from: float = -math.inf) -> Iterator[_Entry]:
        """The pieces with the minimum cap of each, in path order, one at a time (the profile takes
        them as it goes), the end of the path last; from the last point at or before `s_from`
        on. Pieces ending after that point are as a sweep from the start gives them, but for
        where one that began before it begins."""
        zb, ze, points, stop_at = self.zb.item, self.ze.item, self.points.item, self.stop_at.item
        zv, zf, zk = self.zv.item, self.zf.item, self.zk.item
        n_points, n, n_stops = len(self.points), len(self.zb), len(self.stop_at)
        i0 = max(0, int(np.searchsorted(self.points, s_from, side="right")) - 1)
        p0 = points(i0) if n_points else math.inf
        nxt = int(np.searchsorted(self.zb, p0, side="left"))
        k_stop = int(np.searchsorted(self.stop_at, p0, side="left"))  # the next stop point

        def zone(j: int) -> tuple[float, float, int]:  # what the heap holds of a zone: its cap first
            return (zv(j) * scale if zf(j) and scale != 1.0 else zv(j), ze(j), zk(j))

        # The zones begun before that point and open at it: what a sweep from the start holds
        # there (its minimum is what counts), with their caps at this scale.
        heap = [zone(j) for j in np.flatnonzero(self.ze[:nxt] >= p0).tolist()]
        heapq.heapify(heap)
        c_left = math.inf  # the cap on the open piece before the point
        last: _Entry | None = None  # the piece not yet given out: the next point may extend it
        for i in range(i0, n_points):
            p = points(i)
            while nxt < n and zb(nxt) <= p:
                heapq.heappush(heap, zone(nxt))
                nxt += 1
            while heap and heap[0][1] < p:
                heapq.heappop(heap)
            c_point = heap[0][0] if heap else math.inf
            while heap and heap[0][1] <= p:
                heapq.heappop(heap)
            # Lazy deletion leaves zones that ended at p below the top: the top is what counts.
            c_open = heap[0][0] if heap else math.inf
            while k_stop < n_stops and stop_at(k_stop) < p:
                k_stop += 1
            at_stop = k_stop < n_stops and stop_at(k_stop) == p
            if c_point < min(c_left, c_open) or at_stop:
                if last is not None:
                    yield last
                stop = self._stop_zone(int(self.stop_row[k_stop]), scale) if at_stop else None
                last = _Entry(p, p, c_point, stop)
            if i + 1 < n_points and c_open < math.inf:
                if last is not None and last.e == p and last.b < last.e and last.c == c_open:
                    last = _Entry(last.b, points(i + 1), c_open, None)
                else:
                    if last is not None:
                        yield last
                    last = _Entry(p, points(i + 1), c_open, None)
            c_left = c_open
        if last is not None:
            yield last
        yield _Entry(self.length, self.length, 0.0, None)  # the end of the path


class SCurveProfile:
    """Jerk-limited generator along a path of `length_d` mm; see the module docstring."""

    __slots__ = (
        "length_d",
        "accel_a",
        "jerk_j",
        "step_t",
        "state",
        "feed_scale",
        "_sweep",
        "_ends",
        "_stops",
        "_n",
        "_more",
        "_cursor",
        "_skip",
        "_brake_v",
        "_brake_s",
    )

    def __init__(
        self,
        length_d: float,
        accel_a: float,
        jerk_j: float,
        step_t: float,
        zones: Sequence[SpeedZone] | np.ndarray = (),
        state: PathState | None = None,
    ):
        """`zones`: SpeedZones (`Zones`, or their `zone_rows`, for a big plan's)."""
        for name, x in (("length_d", length_d), ("accel_a", accel_a), ("jerk_j", jerk_j), ("step_t", step_t)):
            if not (math.isfinite(x) and x > 0.0):
                raise ValueError(f"SCurveProfile: {name} must be finite and > 0, got {x}")
        self.length_d = float(length_d)
        self.accel_a = float(accel_a)
        self.jerk_j = float(jerk_j)
        self.step_t = float(step_t)
        st = PathState(0.0, 0.0, 0.0) if state is None else PathState(state.s, state.v, state.a, state.j)
        if not all(math.isfinite(x) for x in (st.s, st.v, st.a, st.j)):
            raise ValueError(f"SCurveProfile: initial state must be finite, got {st}")
        if not (0.0 <= st.s <= self.length_d):
            raise ValueError(f"SCurveProfile: initial s = {st.s} is outside the path [0, {self.length_d}]")
        if st.v < 0.0 or abs(st.a) > self.accel_a:
            raise ValueError(f"SCurveProfile: initial state {st} needs v >= 0 and |a| <= {self.accel_a}")
        if st.a < 0.0 and st.v < st.a * st.a / (2.0 * self.jerk_j):
            raise ValueError(f"SCurveProfile: initial state {st} would drive the speed below zero")
        self.state = st
        objects = None if isinstance(zones, (np.ndarray, Zones)) else list(zones)
        self._sweep = _Sweep(_checked(zones, self.length_d), self.length_d, objects)
        self.feed_scale = 1.0
        self._build()
        self._cursor = 0
        self._skip = -1  # the stop point we are leaving
        self._brake_v = math.inf
        self._brake_s = math.inf
        self._drop_passed()
        cap = self._cap_here()
        if st.v > cap * (1.0 + 1e-9) + 1e-9:
            raise ValueError(f"SCurveProfile: initial v = {st.v} exceeds the zone cap {cap} at s = {st.s}")
        if st.v != 0.0 or st.a != 0.0:  # from rest every zone can be kept: nothing to check
            self._cover(math.inf)
        for b, c in zip(self._ends[0, self._cursor : self._n].tolist(), self._ends[2, self._cursor : self._n].tolist()):
            if b > st.s + _S_TOL and self._violates(st.s, st.v, st.a, b, c) > 1e-9:
                raise ValueError(f"SCurveProfile: from {st} the speed cannot come down to {c} mm/s by s = {b}")

    def _build(self, s_from: float = -math.inf) -> None:
        """The pieces at the feed scale from s_from on, taken from the sweep as the generator
        needs them."""
        # The pieces taken so far: their (begin, end, cap) as columns (the first _n), which the
        # compiled step reads, and the caller's zone of each stop point among them, by index.
        self._ends = np.empty((3, 64))
        self._n = 0
        self._stops: dict[int, SpeedZone] = {}
        self._more: Iterator[_Entry] | None = self._sweep.entries(self.feed_scale, s_from)

    def _cover(self, s: float) -> None:
        """Every piece that begins at or before s taken from the sweep (and the next after)."""
        more = self._more
        if more is None or (self._n and self._ends[0, self._n - 1] > s):
            return
        for en in more:
            n = self._n
            if n == self._ends.shape[1]:
                self._ends = np.concatenate([self._ends, np.empty_like(self._ends)], axis=1)
            self._ends[:, n] = (en.b, en.e, en.c)
            if en.stop is not None:
                self._stops[n] = en.stop
            self._n = n + 1
            if en.b > s:
                return
        self._more = None

    def set_feed_scale(self, scale: float) -> None:
        """Scale every feed zone's cap by `scale` (> 0, the operator's override) from now on.

        Raised, the generator speeds up to the new caps on its next steps; lowered, a zone it is
        in or can no longer slow down for in time makes it brake at once, as hard as its
        acceleration and jerk limits allow (never beyond them), so the new feed is reached as soon
        as it can be. Safety caps are untouched.
        """
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0.0):
            raise ValueError(f"SCurveProfile.set_feed_scale: scale must be finite and > 0, got {scale!r}")
        if scale == self.feed_scale:
            return
        leaving = self._ends[0, self._skip] if self._skip >= 0 else None
        self.feed_scale = float(scale)
        # The pieces already passed are not made again: a sweep from a point before s - _S_TOL
        # gives every piece that ends after it, which is all that _drop_passed keeps.
        self._build(self.state.s - 2.0 * _S_TOL)
        self._cursor = 0
        self._cover(self.state.s + _S_TOL)
        self._skip = next((k for k in self._stops if leaving is not None and self._ends[0, k] == leaving), -1)
        # A braking target planned for the old caps is re-planned on the next step.
        self._brake_v = math.inf
        self._brake_s = math.inf
        self._drop_passed()

    def set_accel(self, accel_a: float) -> None:
        """At rest, the acceleration limit from here on (the feed plan's for the stretch ahead):
        every plan of the generator starts from rest again, so they all agree with it."""
        st = self.state
        if st.v != 0.0 or st.a != 0.0:
            raise ValueError(f"SCurveProfile.set_accel: only at rest, not at {st}")
        if not (math.isfinite(accel_a) and accel_a > 0.0):
            raise ValueError(f"SCurveProfile.set_accel: accel_a must be finite and > 0, got {accel_a!r}")
        self.accel_a = float(accel_a)
        self._brake_v = math.inf
        self._brake_s = math.inf

    def raise_accel(self, accel_a: float) -> None:
        """A higher acceleration limit from here on, in motion too: every state the generator
        can save with the lower one it can save with this, so its plans only get shorter."""
        if not (math.isfinite(accel_a) and accel_a >= self.accel_a):
            raise ValueError(
                f"SCurveProfile.raise_accel: accel_a must be finite and >= {self.accel_a}, got {accel_a!r}"
            )
        self.accel_a = float(accel_a)
        self._brake_v = math.inf
        self._brake_s = math.inf

    # -- queries -------------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        """At the end of the path, at rest."""
        st = self.state
        return st.s == self.length_d and st.v == 0.0 and st.a == 0.0

    @property
    def resting_at_point(self) -> SpeedZone | None:
        """The stop-point zone (v_max = 0, s_begin == s_end, the caller's object) the generator
        has come to rest on, else None. It stays there while step(0.0) is called and leaves on
        the first step with v_set > 0."""
        st = self.state
        if st.v != 0.0 or st.a != 0.0:
            return None
        self._cover(st.s)
        for k in range(self._cursor, self._n):
            b = self._ends[0, k]
            if b > st.s:
                break
            if k in self._stops and b == st.s and k != self._skip:
                return self._stops[k]
        return None

    # -- stepping ------------------------------------------------------------------------------

    def step(self, v_set: float) -> PathState:
        """Advance one Ts toward the set speed v_set (mm/s, >= 0), respecting zones and the end."""
        if not (math.isfinite(v_set) and v_set >= 0.0):
            raise ValueError(f"SCurveProfile.step: v_set must be finite and >= 0, got {v_set}")
        st = self.state
        if self.done:
            st.j = 0.0
            return st
        if v_set > 0.0 and st.v == 0.0 and st.a == 0.0:
            self._leave_stop_point()
        while True:
            need, s, v, a, cursor, brake_v, brake_s = _step(
                st.s,
                st.v,
                st.a,
                v_set,
                self._ends,
                self._n,
                self._more is not None,
                self._cursor,
                self._skip,
                self._brake_v,
                self._brake_s,
                self.accel_a,
                self.jerk_j,
                self.step_t,
            )
            if need != need:
                break
            self._cover(need)  # the step reads pieces up to `need`: take them from the sweep, and again
        self._cursor, self._brake_v, self._brake_s = cursor, brake_v, brake_s
        st.j = (a - st.a) / self.step_t
        st.s, st.v, st.a = s, v, a
        return st

    # -- internals -----------------------------------------------------------------------------

    def _leave_stop_point(self) -> None:
        s = self.state.s
        self._cover(s)
        for k in range(self._cursor, self._n - 1):  # the end of the path is never left
            b = self._ends[0, k]
            if b > s:
                break
            if k in self._stops and b == s:
                self._skip = k

    def _drop_passed(self) -> None:
        s = self.state.s
        self._cover(s + _S_TOL)
        self._cursor = _dropped(s, self._ends, self._n, self._cursor, self._skip)

    def _cap_here(self) -> float:
        s = self.state.s
        self._cover(s + _S_TOL)
        return _cap_at(s, self._ends, self._n, self._cursor, self._skip)

    def _violates(self, s: float, v: float, a: float, b: float, c: float) -> float:
        return _violates(s, v, a, b, c, self.accel_a, self.jerk_j, self.step_t)


# The step, compiled: it runs every Ts, and as interpreted Python it cost about 15 us of the
# worker's step, mostly in the interpreter's overhead on a few floats. The functions below are
# pure; `_step` reads the pieces as three rows of an array (begin, end, cap), the first n valid,
# and asks for more (its `need`, else NaN) where the sweep may still give some and it would read
# beyond them. It is called again once they are there: it changed nothing when it asked.


@numba.njit("boolean(float64[:, ::1], int64, boolean, float64)", cache=True)
def _covered(ends: np.ndarray, n: int, more: bool, s: float) -> bool:
    """`SCurveProfile._cover(s)` has nothing to take: every piece that begins at or before s is there."""
    return not more or (n > 0 and ends[0, n - 1] > s)


@numba.njit("int64(float64, float64[:, ::1], int64, int64, int64)", cache=True)
def _dropped(s: float, ends: np.ndarray, n: int, k: int, skip: int) -> int:
    """The cursor past the pieces that end before s (and the stop point being left)."""
    while k < n - 1 and (ends[1, k] < s - _S_TOL or k == skip):
        k += 1
    return k


@numba.njit("float64(float64, float64[:, ::1], int64, int64, int64)", cache=True)
def _cap_at(s: float, ends: np.ndarray, n: int, cursor: int, skip: int) -> float:
    cap = math.inf
    for k in range(cursor, n):
        if ends[0, k] > s + _S_TOL:
            break
        if ends[1, k] >= s - _S_TOL and k != skip and ends[2, k] < cap:
            cap = ends[2, k]
    return cap


@numba.njit("UniTuple(float64, 3)(float64, float64, float64, float64, float64, float64, float64)", cache=True)
def _advance(
    s: float, v: float, a: float, target: float, tau: float, a_max: float, j_max: float
) -> tuple[float, float, float]:
    """Follow the minimum-time plan from (v, a) to (target, 0) exactly for tau seconds."""
    if tau <= 0.0:
        return s, v, a
    if v == target and a == 0.0:
        return s + v * tau, v, a  # cruising: the common case, and no plan to make
    direction, t1, t2, t3 = stop_phases(v - target, a, a_max, j_max)
    j = direction * j_max
    for jerk, t_phase in ((-j, t1), (0.0, t2), (j, t3)):
        if t_phase > 0.0:
            t = t_phase if t_phase < tau else tau
            s += v * t + a * t * t / 2.0 + jerk * t * t * t / 6.0
            v += a * t + jerk * t * t / 2.0
            a += jerk * t
            tau -= t
            if tau <= 0.0:
                return s, v, a
    if tau > 0.0:
        # The plan is complete: at the target exactly, not within rounding of it.
        v = target
        a = 0.0
        s += v * tau
    return s, v, a


@numba.njit("float64(float64, float64, float64, float64, float64, float64, float64, float64)", cache=True)
def _violates(s: float, v: float, a: float, b: float, c: float, a_max: float, j_max: float, step_t: float) -> float:
    """> 0 iff (s, v, a) can no longer be at or below c mm/s by s = b: min over the two
    conditions, both in mm (the release speed excess times Ts). A state whose release speed
    is at most c is safe by a margin, so that rest (release exactly 0 against a stop) is not
    mistaken for the boundary."""
    dv = v - c
    release = dv + a * abs(a) / (2.0 * j_max)
    if release <= 0.0:
        return release * step_t - _S_TOL
    direction, t1, t2, t3 = stop_phases(dv, a, a_max, j_max)
    over = s + phases_distance(direction, dv, a, j_max, t1, t2, t3) + c * (t1 + t2 + t3) - b
    return over if over < release * step_t else release * step_t


@numba.njit(
    "float64(float64, float64, float64, float64, float64, float64, float64, float64, float64, float64)", cache=True
)
def _boundary_time(
    s: float,
    v: float,
    a: float,
    target: float,
    remaining: float,
    b: float,
    c: float,
    a_max: float,
    j_max: float,
    step_t: float,
) -> float:
    """Last safe instant of the plan for the piece (b, c) (Illinois regula falsi on _violates,
    returning the safe end of the bracket so that the slowdown lands at or before s_b)."""
    lo, hi = 0.0, remaining
    f_lo = _violates(s, v, a, b, c, a_max, j_max, step_t)
    s1, v1, a1 = _advance(s, v, a, target, hi, a_max, j_max)
    f_hi = _violates(s1, v1, a1, b, c, a_max, j_max, step_t)
    if f_lo >= 0.0:
        return 0.0
    g_lo = f_lo  # the true value at lo; f_lo, f_hi get the Illinois halving
    side = 0
    for _ in range(100):
        if g_lo >= -1e-10 or hi - lo <= 1e-15:
            break
        t = (lo * f_hi - hi * f_lo) / (f_hi - f_lo)
        if not lo < t < hi:
            t = 0.5 * (lo + hi)
        s1, v1, a1 = _advance(s, v, a, target, t, a_max, j_max)
        f = _violates(s1, v1, a1, b, c, a_max, j_max, step_t)
        if f > 0.0:
            hi, f_hi = t, f
            if side == -1:
                f_lo *= 0.5
            side = -1
        else:
            lo, f_lo, g_lo = t, f, f
            if side == 1:
                f_hi *= 0.5
            side = 1
    return lo


@numba.njit(
    "Tuple((float64, float64, int64))(float64, float64, float64, float64, float64, float64, float64, float64, float64[:, ::1], int64, boolean, int64, int64, float64, float64, float64, float64)",
    cache=True,
)
def _first_violation(
    s: float,
    v: float,
    a: float,
    s1: float,
    v1: float,
    a1: float,
    target: float,
    remaining: float,
    ends: np.ndarray,
    n: int,
    more: bool,
    cursor: int,
    skip: int,
    brake_v: float,
    a_max: float,
    j_max: float,
    step_t: float,
) -> tuple[float, float, int]:
    """(need, tau, k): the earliest instant tau in (0, remaining] where the plan toward `target`
    would enter an unsavable state for a piece ahead, and that piece k (-1 if it never does);
    need as `_step`'s."""
    # Bounds on speed and acceleration anywhere in this step bound the reach of any slowdown:
    # a slowdown to c > 0 may take *more* distance than a full stop (it decelerates more
    # gently), but never more time than the stop, at no more than the release speed.
    a_hi = min(a_max, max(a, a1, 0.0) + j_max * remaining)
    v_hi = max(v, v1) + a_hi * remaining
    v_release_hi = v_hi + a_hi * a_hi / (2.0 * j_max)
    s_hi = max(s, s1)
    # The stop's time, a/J + W/A + A/J with its plateau, bounds it without one too (AM-GM):
    # pieces beyond that cheap reach (most steps, all of them) need no exact stop.
    t_hi = (a_hi / j_max + (v_hi + a_hi * a_hi / (2.0 * j_max)) / a_max + a_max / j_max) * (1.0 + 1e-9)
    reach_hi = s_hi + v_release_hi * t_hi + 1e-9
    if not _covered(ends, n, more, reach_hi):
        return reach_hi, 0.0, -1
    reach = math.nan
    best_tau, best_k = 0.0, -1
    # A piece can only be violated by a state whose release speed exceeds its cap.
    limit = min(brake_v, v_release_hi)
    for k in range(cursor, n):
        b, c = ends[0, k], ends[2, k]
        if b > reach_hi:
            break
        if b <= s + _S_TOL or c >= limit or k == skip:
            continue
        if reach != reach:
            _, t1, t2, t3 = stop_phases(v_hi, a_hi, a_max, j_max)
            reach = s_hi + v_release_hi * (t1 + t2 + t3)
        # (Sorted by s_begin: past the reach, so are all the pieces after.)
        if b > reach:
            break
        # A piece further on with a cap at least this one's is savable whenever this one is
        # (get down to this cap by here, then hold it): it cannot be violated first.
        limit = c
        if _violates(s1, v1, a1, b, c, a_max, j_max, step_t) <= 1e-9:
            continue
        tau = _boundary_time(s, v, a, target, remaining, b, c, a_max, j_max, step_t)
        if best_k < 0 or tau < best_tau:
            best_tau, best_k = tau, k
    return math.nan, best_tau, best_k


@numba.njit(
    "Tuple((float64, float64, float64, float64, int64, float64, float64))(float64, float64, float64, float64, float64[:, ::1], int64, boolean, int64, int64, float64, float64, float64, float64, float64)",
    cache=True,
)
def _step(
    s: float,
    v: float,
    a: float,
    v_set: float,
    ends: np.ndarray,
    n: int,
    more: bool,
    cursor: int,
    skip: int,
    brake_v: float,
    brake_s: float,
    a_max: float,
    j_max: float,
    step_t: float,
) -> tuple[float, float, float, float, int, float, float]:
    """One step of `SCurveProfile.step` from (s, v, a) with the generator's cursor, stop point
    left and braking target: (need, s, v, a, cursor, brake_v, brake_s) after it."""
    if not _covered(ends, n, more, s + _S_TOL):
        return s + _S_TOL, s, v, a, cursor, brake_v, brake_s
    cursor = _dropped(s, ends, n, cursor, skip)
    if s >= brake_s - _S_TOL:
        brake_v = math.inf
        brake_s = math.inf
    remaining = step_t
    target = min(v_set, _cap_at(s, ends, n, cursor, skip), brake_v)
    while True:
        s1, v1, a1 = _advance(s, v, a, target, remaining, a_max, j_max)
        need, tau, k = _first_violation(
            s, v, a, s1, v1, a1, target, remaining, ends, n, more, cursor, skip, brake_v, a_max, j_max, step_t
        )
        if need == need:
            return need, s, v, a, cursor, brake_v, brake_s
        if k < 0:
            s, v, a = s1, v1, a1
            break
        s, v, a = _advance(s, v, a, target, tau, a_max, j_max)
        remaining -= tau
        brake_v = ends[2, k]
        brake_s = ends[0, k]
        target = min(target, ends[2, k])
    if v == 0.0 and a == 0.0:
        # at rest within rounding of a stop point or the end: s goes on it exactly
        if not _covered(ends, n, more, s + _S_TOL):
            return s + _S_TOL, s, v, a, cursor, brake_v, brake_s
        for k in range(cursor, n):
            if ends[0, k] > s + _S_TOL:
                break
            if ends[2, k] == 0.0 and k != skip and abs(ends[0, k] - s) <= _S_TOL:
                s = ends[0, k]
                break
    return math.nan, s, v, a, cursor, brake_v, brake_s
