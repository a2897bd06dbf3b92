"""The feed plan of a job: its path, the reachability scan along it, and the highest path speed
every joint and tool limit allows at each point, computed once before the job runs.

TOPP-RA (Pham & Pham, "A new approach to time-optimal path parameterization based on
reachability analysis", IEEE T-RO 34(3), 2018) on the scan's grid: with x = v^2 (v = ds/dt) and
u = dv/dt = (1/2) dx/ds, every constraint is linear in (u, x) at a grid point (their eq. 2):

- joint speed, |q'| v <= qdot_max: x <= (qdot_max / |q'|)^2;
- joint acceleration, |q'' x + q' u| <= qddot_max (q' = dq/ds, q'' = d2q/ds2, finite differences
  of the scan's joint values);
- the tool's feed, x <= feed_max^2; its normal acceleration, kappa x <= accel, and the path's other
  caps (the S-curve's jerk on curves, corners, dwells) as caps on x; its tangential acceleration,
  |u| <= accel;
- where two moves meet, q' may step: the joint's speed then steps by |delta q'| v within one step,
  so v <= qddot_max Ts / |delta q'| there (a point cap; below KINK_STOP_V a stop point).

With u held over each grid interval (x_{i+1} = x_i + 2 ds_i u_i, their eq. 5), the backward pass
computes the controllable sets K_i = [0, x_i] (their Algorithm 1, eq. 9): the largest x from
which the path can still brake in time for everything after it, a one-dimensional linear program
per point that, with one lower bound on u per constraint, is a minimum of affine functions of
x_{i+1}. The forward pass (their Algorithm 2, eq. 10) then accelerates greedily from rest inside
those sets. The result is the time-optimal speed along s without a jerk limit.

The S-curve does not follow that speed itself: per stretch between stop points it gets a path
acceleration, and speed zones (the joints' caps at that acceleration, runs whose caps differ by
less than PLAN_MERGE at the lowest of them) under which every joint keeps its limits whatever
the S-curve does below them, braking for them with its own jerk limit (`_pieces`). The
acceleration is chosen by the passes above; their speed is the plan's jerk-free traversal. The
predictive limiter guards only runs without such a plan (its paper mode).

Before the plan: the start pose (`start_joints`, the one rule), the path, and the scan, which
probes the inverse kinematics along the path on a grid refined where the tool's path curves (at
most TURN_R of tangent turn per interval) and, bisecting, where a joint is steep, following the
inverse kinematics from the left as the run does step by step. The scan finds where the run must
end early (an unreachable pose, a singular stretch, a joint leaving its range), the poles of the
mechanism (a pose that does not depend on one joint, where that joint turns at rest) and the
true jumps of a joint (singular poses).
"""

from __future__ import annotations

import dataclasses
import math
import pickle
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from printserver.config import PrinterConfig
from printserver.drivers.base import Driver, UnreachableError
from printserver.jobdoc import JobDoc, JobError
from printserver.motion.columns import Columns, Floats
from printserver.motion.path import Path, build_path
from printserver.motion.predictive_limiter import LimiterMode
from printserver.motion.run_state import StopKind, StopReason
from printserver.motion.scurve import SpeedZone, Zones, zone_rows
from printserver.motion.soft_limits import soft_range

SCAN_D = 0.5  # mm between probes of the path on straight stretches
TURN_R = 0.05  # rad of the tool's tangent turn at most between two probes on curves
MIN_D = 0.01  # mm: the curvature refinement goes no finer than this
SCAN_CHUNK = (64, 8192)  # probes the scan hands the driver at once: from, up to
GRID_BLOCK = 8192  # points whose acceleration bounds are paired at once
SINGULAR_T = 30.0  # s: a stretch the joints let through no faster than this counts as singular
REFINE_V = 1.0  # mm/s: probes a joint cannot follow at this path speed are refined ...
REFINE_T = 0.05  # s: ... until it moves no more than this long at its full speed between two
JUMP_D = 1e-6  # mm: a joint that still moves over a step's worth within this has a jump there
UNREACHABLE_BACKOFF_D = 10.0  # mm kept before the last reachable probe and a singular stretch
POSITION_MARGIN_D = 0.3  # mm kept before a joint would leave its (soft) range
POLE_LEAVE_D = 1e-4  # mm past a pole where the joint's new value is taken (the path's limit there)
POLE_XYZ_D = 1e-6  # mm: turning the joint must leave the tool point within this ...
POLE_AXIS = 1e-9  # ... and the tool axis / orientation within this, for a pole
KINK_STOP_V = 0.1  # mm/s: a junction whose kink of the joints allows less than this is a stop point
SPEED_MARGIN = 0.99  # share of each joint speed limit the plan uses
ACCEL_MARGIN = 0.90  # share of each joint acceleration limit the plan uses
PLAN_MERGE = 1.03  # neighbouring intervals whose planned speeds differ less share one zone
TANGENTIAL_SHARE = 0.98  # of the joints' tangential headroom at rest, the most a stretch's S-curve takes
RISE_STEP = 1.02  # the S-curve's acceleration on a stretch rises by steps of this ratio
ACCEL_CANDIDATES = (1.0, 0.75, 0.55, 0.4, 0.3, 0.2, 0.13, 0.08)  # shares of that tried per stretch
JOINT_BINDS = 0.995  # the joints bind where their caps are below the path's own by this
START_TOL = 1e-3  # deg / mm: a job's start.joints count as where the machine stands within this


@dataclass(frozen=True, slots=True)
class Pole:
    """At s mm the pose does not depend on joint `joint`, which must turn by delta there."""

    s: float
    joint: int
    delta: float


@dataclass(frozen=True, slots=True)
class Piece:
    """A stretch from stop point to stop point: the S-curve's acceleration on it (mm/s^2) from
    its beginning, the points past which it may rise (s, mm/s^2, in path order, each above the
    last: every joint takes it from there to the stretch's end)."""

    s_begin: float
    s_end: float
    accel_a: float
    rises: tuple[tuple[float, float], ...] = ()

    def accel_at(self, s: float) -> float:
        """The S-curve's acceleration at rest on s in the stretch."""
        a = self.accel_a
        for s_r, a_r in self.rises:
            if s_r > s:
                break
            a = a_r
        return a


class Pieces(Columns[Piece]):
    """The plan's stretches as columns (a big job has one per stop point, a hundred thousand):
    `head` rows (s_begin, s_end, accel_a) in path order, `counts` the rises of each, `rises` all
    of them (s, accel_a) in order."""

    __slots__ = ("head", "counts", "rises", "_first")

    def __init__(self, head: np.ndarray, counts: np.ndarray, rises: np.ndarray) -> None:
        self.head = head.reshape(-1, 3)
        self.counts = counts
        self.rises = rises.reshape(-1, 2)
        self._first = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def __len__(self) -> int:
        return len(self.head)

    def _make(self, k: int) -> Piece:
        b, e, a = self.head[k].tolist()
        f = int(self._first[k])
        rises = self.rises[f : f + int(self.counts[k])].tolist()
        return Piece(b, e, a, tuple((s_r, a_r) for s_r, a_r in rises))

    def at(self, s: float) -> Piece | None:
        """The piece of s_begin <= s < s_end, if any (they follow each other in path order)."""
        k = int(np.searchsorted(self.head[:, 0], s, side="right")) - 1
        return self[k] if k >= 0 and s < self.head[k, 1] else None


_NO_PIECES = Pieces(np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros((0, 2)))


@dataclass(frozen=True, slots=True)
class FeedPlan:
    """Everything `JobRun` steps along; see the module docstring. Distances in mm, speeds mm/s."""

    printer: PrinterConfig
    # The job, or its pickle until it is first asked for (`job`): a big job's moves take a
    # quarter of a second to unpickle, and what steps the plan needs none of them.
    job_doc: JobDoc | bytes
    start_joints: tuple[float, ...]
    path: Path
    end_d: float  # the run ends here (the path's length unless end_reason)
    end_reason: StopReason | None
    scan_s: np.ndarray  # the probes up to end_d (pole probes left out) ...
    scan_q: np.ndarray  # ... and the joints there, rows by s
    # The probes and joints over all of the path the scan reached, not cut at end_d: where the
    # path would take the joints (the door's position-limit rule reads them).
    probe_s: np.ndarray
    probe_q: np.ndarray
    poles: tuple[Pole, ...]
    junctions: Sequence[float]  # where one move meets the next
    zones: Sequence[SpeedZone]  # what the S-curve follows: path caps, stops, feeds, the plan
    feeds: Sequence[float]  # per move, the programmed feed (capped at feed_max)
    job_feed: float
    speed: np.ndarray  # at scan_s: the time-optimal speed without jerk (the plan)
    limiter: bool  # the run is guarded by the limiter ([limiter] enabled)
    planned: bool  # the joint limits are in the plan (the limiter's predictive mode)
    pieces: Pieces  # stop to stop, covering [0, end_d]

    @property
    def job(self) -> JobDoc:
        doc = self.job_doc
        if isinstance(doc, bytes):
            doc = pickle.loads(doc)
            object.__setattr__(self, "job_doc", doc)
        return doc

    def piece_at(self, s: float) -> Piece:
        """The stretch the motion leaves s on, from rest, and its acceleration. Without pieces (the
        joints not in the plan) the tool's acceleration everywhere, and the limiter guards."""
        p = self.pieces.at(s)
        return p if p is not None else Piece(0.0, math.inf, float(self.printer.cartesian.accel))

    @property
    def end_joints(self) -> tuple[float, ...]:
        """Where the run leaves the joints, at end_d, as the scan found them (between the two
        probes around it when the run ends early)."""
        if len(self.scan_s) == 0:
            return self.start_joints
        return tuple(float(np.interp(self.end_d, self.scan_s, q)) for q in self.scan_q.T)

    @property
    def motion_t(self) -> float:
        """The plan's traversal time without a jerk limit, s (a lower bound of the run's)."""
        return _traversal_t(self.scan_s, self.speed)

    def __reduce__(self) -> tuple:
        # A plan crosses processes (door, server, dry run): its zones and pieces as arrays, not an
        # object each, and the scan's probes once when the run's are their first ones (always, as
        # plan_job makes them).
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        n = len(self.scan_s)
        if np.array_equal(self.scan_s, self.probe_s[:n]) and np.array_equal(self.scan_q, self.probe_q[:n]):
            fields["scan_s"] = fields["scan_q"] = n
        fields["job_doc"] = pickle.dumps(self.job, pickle.HIGHEST_PROTOCOL)
        fields["zones"] = zone_rows(self.zones)
        fields["junctions"] = np.asarray(self.junctions, dtype=float)
        fields["feeds"] = np.asarray(self.feeds, dtype=float)
        fields["pieces"] = (self.pieces.head, self.pieces.counts, self.pieces.rises)
        return (_plan_from, (fields,))


def _plan_from(fields: dict) -> FeedPlan:
    if isinstance(fields["scan_s"], int):
        n = fields["scan_s"]
        fields["scan_s"], fields["scan_q"] = fields["probe_s"][:n], fields["probe_q"][:n]
    fields["zones"] = Zones(fields["zones"])
    fields["junctions"], fields["feeds"] = Floats(fields["junctions"]), Floats(fields["feeds"])
    fields["pieces"] = Pieces(*fields["pieces"])
    return FeedPlan(**fields)


def stands_at(q: Sequence[float], here: Sequence[float]) -> bool:
    """Joint values `q` are where the machine stands, `here` (within START_TOL, deg / mm)."""
    return all(abs(a - b) <= START_TOL for a, b in zip(q, here, strict=True))


def start_joints(
    printer: PrinterConfig, job: JobDoc, here: Sequence[float] | None = None, *, here_known: bool = True
) -> tuple[float, ...]:
    """Where a job starts (contract 2.4), the one rule of it: its `start.joints`, else `here`
    (where the machine stands, or will stand when the job starts), else the printer's home.
    JobError when they do not fit the printer, and when `start.joints` is not `here`: the
    drives would have to jump. `here_known=False`: `here` is a guess (jobs queued ahead may yet
    leave the machine elsewhere), so a `start.joints` away from it is taken as it is: the plan
    the machine makes when the job starts checks it."""
    q0: Sequence[float]
    if job.start is not None:
        q0, where = job.start.joints, "start.joints"
    elif here is not None:
        q0, where = here, "start joints"
    else:
        q0, where = printer.printer.home, "printer.home"
    q = tuple(float(x) for x in q0)
    n = len(printer.joints)
    if len(q) != n:
        raise JobError.at(where, f"has {len(q)} values for the {n} joints of printer {printer.name}")
    if not all(math.isfinite(x) for x in q):
        raise JobError.at(where, "values must be finite numbers")
    if job.start is not None:
        # Accepted at the door, a start beyond a joint's travel would only abort on the machine.
        for j, x in zip(printer.joints, q):
            if j.lower is not None and j.upper is not None and not (j.lower <= x <= j.upper):
                raise JobError.at(where, f"joint {j.name} at {x:g} is outside its limits [{j.lower:g}, {j.upper:g}]")
        if here is not None and here_known and not stands_at(q, here):
            raise JobError.at(
                where,
                f"{[round(x, 4) for x in q]} is not where the machine stands ({[round(x, 4) for x in here]}); "
                "drop start to begin there",
            )
    return q


def plan_job(
    printer: PrinterConfig,
    job: JobDoc,
    driver: Driver,
    *,
    here: Sequence[float] | None = None,
    here_known: bool = True,
    limiter: bool | None = None,
) -> FeedPlan:
    """The feed plan of a parsed job on `printer` through its kinematics `driver`, from
    `start_joints(printer, job, here, here_known=here_known)`. JobError when a move's end cannot
    be reached or the path is bad; `limiter=False` (or the printer's [limiter] off, or its paper
    mode) leaves the joint limits out of the plan, as the comparison runs need."""
    q0 = start_joints(printer, job, here, here_known=here_known)
    cart = printer.cartesian
    # The path's own zones are the safety caps (curvature, corners, dwells). The programmed feeds
    # are feed zones of their own, which the override scales.
    path = build_path(job, driver.forward(q0), cart, planar=bool(getattr(driver, "planar", False)), at_feed_max=True)
    feeds = tuple(min(m.feed if m.feed is not None else job.feed, cart.feed_max) for m in job.moves)
    job_feed = min(job.feed, cart.feed_max)
    scan = _Scan(printer, driver, path)
    end_d, end_reason, S, Q = scan.run(np.array(q0, dtype=float))
    poles = scan.poles(end_d)
    pole_s = {p.s for p in poles}
    if poles:
        # The finite differences must not cross the jump: a pole probe belongs to neither side.
        keep = ~np.isin(S, list(pole_s))
        S, Q = S[keep], Q[keep]
    probe_s, probe_q = S, Q
    junctions = tuple(sorted({e for _, _, e in path.move_bounds()}))
    enabled = printer.limiter.enabled if limiter is None else bool(limiter)
    planned = enabled and LimiterMode(printer.limiter.mode) is LimiterMode.PREDICTIVE
    stops = sorted({z.s_begin for z in path.zones() if z.v_max == 0.0} | pole_s)
    extra: list[SpeedZone] = [SpeedZone(p.s, p.s, 0.0) for p in poles]
    speed = np.full(len(S), float(cart.feed_max))
    pieces = _NO_PIECES
    if planned and len(S) >= 2:
        # The grid goes before the plan's zones are made: it is most of a big job's memory.
        grid = _Grid(printer, path, S, Q, stops, junctions, scan.jumps)
        end_d, end_reason, speed, pieces, joint_zones = _joint_plan(grid, end_d, end_reason, feeds, job_feed)
        del grid
        extra += joint_zones
        S, Q = S[: len(speed)], Q[: len(speed)]
    else:
        n_keep = int(np.searchsorted(S, end_d, side="right"))
        S, Q, speed = S[:n_keep], Q[:n_keep], speed[:n_keep]
    # An unreachable or singular stretch ends the path early: zones beyond that end are cut off.
    feed_zones = [SpeedZone(b, e, feeds[i] if i >= 0 else job_feed, True) for i, b, e in path.move_bounds()]
    zones = tuple(
        z if z.s_end <= end_d else SpeedZone(z.s_begin, end_d, z.v_max, z.feed)
        for z in [*path.zones(), *extra, *feed_zones]
        if z.s_begin <= end_d
    )
    return FeedPlan(
        printer,
        job,
        q0,
        path,
        end_d,
        end_reason,
        S,
        Q,
        probe_s,
        probe_q,
        tuple(poles),
        junctions,
        zones,
        feeds,
        job_feed,
        speed,
        enabled,
        planned,
        pieces,
    )


def _joint_plan(
    grid: _Grid, end_d: float, end_reason: StopReason | None, feeds: tuple[float, ...], job_feed: float
) -> tuple[float, StopReason | None, np.ndarray, Pieces, list[SpeedZone]]:
    """The joints' part of `plan_job` on the scan's grid: the run's end and why, the speed at the
    probes up to it, the pieces, and the zones of the kinks that stop and where the joints bind."""
    S, path = grid.S, grid.path
    end_d, end_reason = grid.ends(end_d, end_reason)
    n_keep = int(np.searchsorted(S, end_d, side="right"))
    S = S[:n_keep]
    zones = grid.kink_stops(end_d)
    if n_keep < 2:
        return end_d, end_reason, np.zeros(n_keep), _NO_PIECES, zones  # the run's start alone, at rest
    x_feed = np.full(n_keep, np.inf)
    bounds = path.move_bounds()
    f = np.array([feeds[i] if i >= 0 else job_feed for i, _, _ in bounds])
    _lower(S, x_feed, np.array([b for _, b, _ in bounds]), np.array([e for _, _, e in bounds]), f * f)
    caps, speed, pieces = _pieces(grid, n_keep, end_d, x_feed)
    # The S-curve keeps the path's own caps by itself: zones go only where the joints cap the
    # speed below them.
    binding = caps < JOINT_BINDS * np.sqrt(grid.x_path[:n_keep])
    rest = grid.stop_node[:n_keep].copy()
    rest[-1] = True  # the run's end: the intervals next to it keep their other node's cap
    zones += _plan_zones(S, caps, rest, binding, grid.v_chord[: n_keep - 1])
    return end_d, end_reason, speed, pieces, zones


def _lower(S: np.ndarray, x: np.ndarray, b: np.ndarray, e: np.ndarray, cap: np.ndarray) -> None:
    """x lowered to cap[k] at the points of S within [b[k], e[k]] (1e-9 either side), every k."""
    lo, hi = np.searchsorted(S, b - 1e-9), np.searchsorted(S, e + 1e-9)
    n = np.maximum(hi - lo, 0)
    at = np.repeat(lo - np.cumsum(n) + n, n) + np.arange(int(n.sum()))
    np.minimum.at(x, at, np.repeat(cap, n))


def _rows(s: list[np.ndarray], q: list[np.ndarray], n: int) -> tuple[np.ndarray, np.ndarray]:
    """Pieces of probes (s, and joints rows by s) as one array each."""
    if not s:
        return np.zeros(0), np.zeros((0, n))
    return np.concatenate(s), np.concatenate(q).reshape(-1, n)


def _traversal_t(s: np.ndarray, v: np.ndarray) -> float:
    if len(s) < 2:
        return 0.0
    with np.errstate(divide="ignore"):
        return float(np.sum(2.0 * np.diff(s) / (v[:-1] + v[1:])))


# -- the scan -------------------------------------------------------------------------------------


class _Scan:
    """Probes of the inverse kinematics along the path (module docstring)."""

    def __init__(self, printer: PrinterConfig, driver: Driver, path: Path):
        self.printer = printer
        self.driver = driver
        self.path = path
        self.step_t = printer.step_t
        self.v_lim = np.array([j.velocity for j in printer.joints])
        self.jumps: list[tuple[float, float, int, np.ndarray]] = []

    def probes(self) -> np.ndarray:
        path = self.path
        length = path.length_d
        ends = sorted({e for _, _, e in path.move_bounds()})
        # Move ends and stop points are probed exactly (differences are not taken across a stop);
        # grid probes next to them would make finite differences of rounding errors.
        must = np.unique([*ends, *(z.s_begin for z in path.zones() if z.v_max == 0.0)])
        grid = [np.arange(0.0, length, SCAN_D)]
        for a, b, kappa in path.curvature_pieces():
            d = TURN_R / kappa if kappa > 0.0 else SCAN_D
            if d < SCAN_D:
                grid.append(np.arange(a, b, max(d, MIN_D)))
        g = np.unique(np.concatenate(grid))
        k = np.clip(np.searchsorted(must, g), 1, len(must) - 1) if len(must) > 1 else np.zeros(len(g), int)
        near = np.minimum(np.abs(g - must[k]), np.abs(g - must[k - 1]) if len(must) > 1 else np.inf)
        return np.unique(np.concatenate([g[near > 1e-3], must]))

    def run(self, q0: np.ndarray) -> tuple[float, StopReason | None, np.ndarray, np.ndarray]:
        """Probe the inverse kinematics along the path; where it fails, the run must end before.

        Returns the usable length, the stop reason (None when the whole path is reachable) and the
        probes (s and joints, rows by s) up to the last reachable one. A move's end that cannot be
        reached refuses the job.

        The probes go to the driver a chunk at a time (`Driver.inverse_many`, each seeded by the one
        before, as below); only a probe where the joints are steep or the chain breaks takes the
        one-probe way, after which the chunk's rest stands if that probe's joints did not change.
        """
        path, driver = self.path, self.driver
        S = self.probes()
        kept_s: list[np.ndarray] = []
        kept_q: list[np.ndarray] = []
        q, s_prev = q0, math.nan  # the last probe kept (none yet: q0 only seeds the first)
        i, chunk = 0, SCAN_CHUNK[0]
        while i < len(S):
            s_c = S[i : i + chunk]
            Q = np.asarray(driver.inverse_many(path.poses(s_c), q), dtype=float).reshape(-1, len(q0))
            m = len(Q)
            prev = np.vstack([q[None, :], Q[:-1]])
            odd = self._steep(prev, Q, s_c[:m] - np.concatenate([[s_prev], s_c[:m][:-1]])) >= 0
            a = 0
            for j in [*np.flatnonzero(odd).tolist(), *([m] if m < len(s_c) else [])]:
                if j > a:
                    kept_s.append(s_c[a:j])
                    kept_q.append(Q[a:j])
                    q, s_prev = Q[j - 1], float(s_c[j - 1])
                s = float(s_c[j])
                try:
                    q_new = Q[j] if j < m else np.asarray(driver.inverse(path.pose(s), q), dtype=float)
                except UnreachableError as e:
                    end_d, reason = self._unreachable(s, q, e, 0.0 if math.isnan(s_prev) else s_prev)
                    return end_d, reason, *_rows(kept_s, kept_q, len(q0))
                pts: list[tuple[float, np.ndarray]] = [(s, q_new)]
                if not math.isnan(s_prev):
                    pts = []
                    self._refine(s_prev, q, s, q_new, pts)
                    pts = self._coarsen(s_prev, q, pts)
                kept_s.append(np.array([p[0] for p in pts]))
                kept_q.append(np.array([p[1] for p in pts]))
                q, s_prev = pts[-1][1], s
                a = j + 1
                if j == m or not np.array_equal(q, Q[j]):
                    break  # the chunk's rest followed other joints
            else:
                if m > a:
                    kept_s.append(s_c[a:m])
                    kept_q.append(Q[a:m])
                    q, s_prev = Q[m - 1], float(s_c[m - 1])
                a = m
            # Chunks grow while the chain holds and shrink where it keeps breaking.
            chunk = min(2 * chunk, SCAN_CHUNK[1]) if a == len(s_c) else max(a, SCAN_CHUNK[0])
            i += a
        return path.length_d, None, *_rows(kept_s, kept_q, len(q0))

    def _unreachable(self, s: float, q: np.ndarray, e: UnreachableError, last_ok: float) -> tuple[float, StopReason]:
        """The run's end before the unreachable probe s (q: the joints of the probe before it), or
        JobError when the move's target itself cannot be reached."""
        path, inverse = self.path, self.driver.inverse
        idx = path.move_index(min(s, path.length_d))
        move_end = next((e2 for i, _, e2 in path.move_bounds() if i == idx and e2 >= s), None)
        name = "the approach move" if idx < 0 else f"moves[{idx}]"
        if move_end is not None and math.isclose(move_end, s, abs_tol=1e-9):
            raise JobError.at(
                f"moves[{idx}].to" if idx >= 0 else "start", f"the mechanism cannot reach this target: {e}"
            ) from None
        # The target itself may still be reachable: probe it to tell the two cases apart.
        if move_end is not None:
            try:
                inverse(path.pose(move_end), q)
            except UnreachableError as e2:
                raise JobError.at(
                    f"moves[{idx}].to" if idx >= 0 else "start", f"the mechanism cannot reach this target: {e2}"
                ) from None
        # Next to the edge of the workspace the mechanism is near a singularity, where
        # joint rates blow up: the stop comes a few probes earlier.
        # (None of it usable: the job ends where it starts, without a step.)
        return (
            max(0.0, last_ok - UNREACHABLE_BACKOFF_D),
            StopReason(StopKind.UNREACHABLE, f"unreachable pose in {name} at s = {s:.1f} mm: {e}"),
        )

    def _steep(self, qa: np.ndarray, qb: np.ndarray, ds: np.ndarray | float) -> np.ndarray:
        """The joint that moves between two probes ds apart more than REFINE_T at its full speed
        and faster than a path speed of REFINE_V lets it (the most such), or -1; per row of qa, qb."""
        t = np.abs(qb - qa) / self.v_lim
        j = np.argmax(t, axis=-1)
        t_j = np.take_along_axis(t, np.expand_dims(j, -1), axis=-1)[..., 0]
        return np.where((t_j > REFINE_T) & (t_j * REFINE_V > ds), j, -1)

    def _refine(self, a: float, qa: np.ndarray, b: float, qb: np.ndarray, out: list[tuple[float, np.ndarray]]) -> None:
        """Probes in (a, b] where the joints are steep, appended to out, the inverse kinematics
        followed from the left (seeded by the last probe) as the run follows them step by step.

        A steep but continuous q(s) moves less and less as the interval halves; a jump does not:
        where a joint still moves more than a step at its full speed within JUMP_D it is recorded
        in `jumps` (the run cannot follow it at any speed unless the path leaves a pole there).
        """
        j = int(self._steep(qa, qb, b - a))
        if j < 0:
            out.append((b, qb))
            return
        if b - a <= JUMP_D:
            if abs(qb[j] - qa[j]) > self.v_lim[j] * self.step_t:
                self.jumps.append((a, b, j, qa))
            out.append((b, qb))
            return
        m = 0.5 * (a + b)
        try:
            qm = np.asarray(self.driver.inverse(self.path.pose(m), qa), dtype=float)
        except UnreachableError:
            # Between two reachable probes: the mechanism cannot follow the path there.
            self.jumps.append((a, b, j, qa))
            out.append((b, qb))
            return
        self._refine(a, qa, m, qm, out)
        qm = out[-1][1]
        try:
            qb = np.asarray(self.driver.inverse(self.path.pose(b), qm), dtype=float)
        except UnreachableError:
            pass
        self._refine(m, qm, b, qb, out)

    def _coarsen(self, a: float, qa: np.ndarray, pts: list[tuple[float, np.ndarray]]) -> list[tuple[float, np.ndarray]]:
        """The refined probes that are needed: one whose neighbours would not be steep apart is
        dropped. Bisecting towards a jump leaves probes ever closer to it on its smooth side,
        where the joints' finite differences would be rounding noise (acos next to a pole)."""
        kept: list[tuple[float, np.ndarray]] = []
        s0, q0 = a, qa
        for k, (s_k, q_k) in enumerate(pts[:-1]):
            s1, q1 = pts[k + 1]
            if self._steep(q0, q1, s1 - s0) >= 0:
                kept.append((s_k, q_k))
                s0, q0 = s_k, q_k
        kept.append(pts[-1])
        return kept

    def poles(self, end_d: float) -> list[Pole]:
        """The jumps of the scan where the path leaves a pole: the pose at the jump's first probe
        is the same with the joint at its new value, within POLE_XYZ_D and POLE_AXIS. The other
        jumps stay in `jumps`: singular poses."""
        poles: list[Pole] = []
        rest = []
        for jump in self.jumps:
            a, b, j, qa = jump
            pole = self._pole_at(a, b, qa, j) if a < end_d else None
            if pole is not None:
                poles.append(pole)
            else:
                rest.append(jump)
        self.jumps = rest
        return poles

    def _pole_at(self, s: float, s_next: float, q: np.ndarray, j: int) -> Pole | None:
        drv = self.driver
        try:
            target = float(drv.inverse(self.path.pose(s + min(POLE_LEAVE_D, 0.5 * (s_next - s))), q)[j])
            seed = np.array(q, dtype=float)
            seed[j] = target
            turned = drv.inverse(self.path.pose(s), seed)
        except UnreachableError:
            return None
        if abs(target - q[j]) <= 1e-9 or abs(float(turned[j]) - target) > 1e-9:
            return None
        before, after = drv.forward(q), drv.forward(turned)
        if np.linalg.norm(before.xyz - after.xyz) > POLE_XYZ_D:
            return None
        for name in ("axis", "quat"):
            a, b = getattr(before, name, None), getattr(after, name, None)
            if a is None and b is None:
                continue
            if a is None or b is None:
                return None
            a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
            # A quaternion and its negative are the same orientation.
            err = min(np.linalg.norm(a - b), np.linalg.norm(a + b)) if name == "quat" else np.linalg.norm(a - b)
            if err > POLE_AXIS:
                return None
        return Pole(s, j, target - float(q[j]))


# -- the constraints on the grid ----------------------------------------------------------------------


class _Grid:
    """The constraints at the scan's points (module docstring): the bound on x from speeds and
    caps, and per point one lower and one upper bound on u per joint and the tool, u >= L0 + L1 x
    and u <= H0 + H1 x."""

    def __init__(
        self,
        printer: PrinterConfig,
        path: Path,
        S: np.ndarray,
        Q: np.ndarray,
        stops: Sequence[float],
        junctions: Sequence[float],
        jumps: list,
    ):
        self.printer = printer
        self.path = path
        self.S, self.Q = S, Q
        self.jumps = jumps
        cart = printer.cartesian
        names = [j.name for j in printer.joints]
        self.names = names
        n, N = len(names), len(S)
        v_lim = np.array([j.velocity for j in printer.joints]) * SPEED_MARGIN
        a_lim = np.array([j.acceleration for j in printer.joints]) * ACCEL_MARGIN
        h = np.diff(S)
        # No difference across a stop point strictly inside an interval (a pole), nor a joint jump.
        st = np.asarray(stops, dtype=float)
        broken = np.zeros(N - 1, dtype=bool)
        if len(st):
            k = np.searchsorted(S, st, side="right") - 1
            inside = (k >= 0) & (k < N - 1) & (np.abs(S[np.clip(k, 0, N - 1)] - st) > 1e-9)
            broken[k[inside]] = True
        self.stop_node = np.zeros(N, dtype=bool)
        if len(st):
            k = np.clip(np.searchsorted(S, st), 0, N - 1)
            on = np.abs(S[k] - st) <= 1e-9
            self.stop_node[k[on]] = True
        self.stop_node[0] = True  # the run starts at rest
        jn = np.zeros(N, dtype=bool)
        if len(junctions):
            k = np.clip(np.searchsorted(S, np.asarray(junctions)), 0, N - 1)
            jn[k[np.abs(S[k] - np.asarray(junctions)) <= 1e-9]] = True
        jn[0] = jn[-1] = False
        self.junction = jn & ~self.stop_node
        # Per point: the left and right interval (absent at the ends and across a break).
        has_l = np.zeros(N, dtype=bool)
        has_r = np.zeros(N, dtype=bool)
        has_l[1:] = ~broken
        has_r[:-1] = ~broken
        hl = np.concatenate([h[:1], h])
        hr = np.concatenate([h, h[-1:]])
        hw, half = hl + hr, 0.5 * (hl + hr)
        both = has_l & has_r & ~self.stop_node & ~self.junction
        kinked = np.flatnonzero(self.junction & has_l & has_r)
        dg = np.empty((len(kinked), n))  # the step of the chord slope there
        # Joint by joint, and the temporaries let go as soon as they are used: the peak memory of
        # a big job is then a few columns of the joints, not a few arrays of all of them.
        p_all, self.c, self.slope = np.empty((N, n)), np.empty((N, n)), np.empty((N, n))
        # Where the joint's q' and q'' surely have one sign, the same (`_relieved_caps`).
        self.adds = np.zeros((N, n), dtype=bool)
        xv, jv = np.full(N, np.inf), np.zeros(N, dtype=int)  # the lowest speed bound and its joint
        self.v_chord = np.full(N - 1, np.inf)
        for j in range(n):
            g = np.diff(Q[:, j]) / h  # chord slope per interval
            dg[:, j] = g[kinked] - g[kinked - 1]
            with np.errstate(divide="ignore", invalid="ignore"):
                self.v_chord = np.minimum(self.v_chord, v_lim[j] / np.abs(g))
            gl = np.concatenate([g[:1], g])  # the interval on the left of i
            gr = np.concatenate([g, g[-1:]])  # ... and on the right
            del g
            p = np.where(has_r, gr, gl)
            p = np.where(both, (hr * gl + hl * gr) / hw, p)
            c = np.where(both, (gr - gl) / half, 0.0)
            slope = np.maximum(np.where(has_l, np.abs(gl), 0.0), np.where(has_r, np.abs(gr), 0.0))
            self.slope[:, j] = slope = np.maximum(slope, np.abs(p))
            up = (p > 0.0) & (~has_l | (gl > 0.0)) & (~has_r | (gr > 0.0))
            down = (p < 0.0) & (~has_l | (gl < 0.0)) & (~has_r | (gr < 0.0))
            del gl, gr
            p_all[:, j] = p
            del p
            # Sampling flattens a narrow peak of q'': each point takes the largest of its neighbours'.
            pad = np.abs(c)
            pad = np.concatenate([pad[:1], pad, pad[-1:]])
            c_big = np.maximum(np.maximum(pad[:-2], pad[1:-1]), pad[2:])
            del pad
            self.c[:, j] = np.where(c >= 0.0, c_big, -c_big)
            pad = np.concatenate([c[:1], c, c[-1:]])
            lo = np.minimum(np.minimum(pad[:-2], pad[1:-1]), pad[2:])
            hi = np.maximum(np.maximum(pad[:-2], pad[1:-1]), pad[2:])
            self.adds[:, j] = (up & (c > 0.0) & (lo >= 0.0)) | (down & (c < 0.0) & (hi <= 0.0))
            del c, c_big, pad, lo, hi, up, down
            # x bounds from the joints' speeds: the lowest, the first joint of it (as argmin).
            with np.errstate(divide="ignore", invalid="ignore"):
                x_vel = (v_lim[j] / slope) ** 2
            del slope
            lower = x_vel < xv
            xv, jv = np.where(lower, x_vel, xv), np.where(lower, j, jv)
            del x_vel, lower
        # From the accelerations, a block of points at a time (the pairs of bounds of a point).
        xa, ja = np.empty(N), np.empty(N, dtype=int)
        for r in range(0, N, GRID_BLOCK):
            xa[r : r + GRID_BLOCK], ja[r : r + GRID_BLOCK] = _x_acc(
                p_all[r : r + GRID_BLOCK], self.c[r : r + GRID_BLOCK], a_lim, float(cart.accel)
            )
        self.range_s, self.range_joint = self._range_crossing(p_all)
        del p_all
        # The joint that binds each point, and how.
        self.by_acc = xa < xv
        self.joint = np.where(self.by_acc, ja, jv)
        x_joint = np.minimum(xv, xa)
        self.x_vel = xv
        self.a_full = a_lim / ACCEL_MARGIN
        # Junctions: the step of q' within one step.
        kink = np.full(N, np.inf)
        if len(kinked):
            with np.errstate(divide="ignore"):
                vk = a_lim * printer.step_t / np.abs(dg)
            wk = np.argmin(vk, axis=1)
            kink[kinked] = vk[np.arange(len(kinked)), wk]
            self.joint[kinked] = np.where(kink[kinked] ** 2 < x_joint[kinked], wk, self.joint[kinked])
        self.kink = kink
        self.x_joint = np.minimum(x_joint, kink**2)
        # The path's own caps (curvature, jerk on curves, corners) and the feed ceiling.
        x_path = np.full(N, float(cart.feed_max) ** 2)
        zb, ze, zv = np.array([(z.s_begin, z.s_end, z.v_max) for z in path.zones()]).reshape(-1, 3).T
        _lower(S, x_path, zb, ze, zv * zv)
        self.x_path = x_path
        self.h = h
        self.broken = broken

    def ends(self, end_d: float, end_reason: StopReason | None) -> tuple[float, StopReason | None]:
        """The earliest of the scan's end, a singular stretch (paper section 5) and a joint leaving
        its range, with the reason.

        Singular poses are judged by time, not speed: a 0.5 mm move that turns the tool axis by
        40 deg needs a tenth of a mm/s and four seconds, which is what the program asks for. A
        stretch is singular when it takes longer than SINGULAR_T at the speed the joints allow, or
        where a joint jumps (no speed is slow enough).
        """
        S = self.S
        best: tuple[float, float, StopReason] | None = None  # (where the stretch is, end, reason)
        for a, _, j, _ in self.jumps:
            if a < end_d:
                best = (
                    a,
                    max(0.0, a - UNREACHABLE_BACKOFF_D),
                    self._singular(a, j, f"jumps at s = {a:.4f} mm (no speed is slow enough)"),
                )
                break
        # Runs of intervals at about the same joint speed; one that takes too long is singular.
        with np.errstate(divide="ignore"):
            v_node = np.sqrt(np.where(np.isfinite(self.x_joint), self.x_joint, np.inf))
        v_node = np.where(self.junction, np.inf, v_node)  # a kink is a point, not a stretch
        v_int = np.minimum(v_node[:-1], v_node[1:])
        slow = np.flatnonzero((v_int * SINGULAR_T < self.h) | (v_int < 1e-3))
        k = 0
        while k < len(slow):
            i0 = int(slow[k])
            # Next to a jump the curvature makes the probes around it slow too: the jump is the reason.
            if S[i0] >= end_d or (best is not None and S[i0] >= best[0] - 2.0 * SCAN_D):
                break
            lo, length, i = v_int[i0], 0.0, i0
            while i < len(v_int) and v_int[i] <= 1.05 * lo and not self.broken[i]:
                lo = min(lo, v_int[i])
                length += self.h[i]
                i += 1
            t_d = length / lo if lo > 0.0 else math.inf
            if t_d > SINGULAR_T:
                j = int(self.joint[i0] if v_node[i0] <= v_node[i0 + 1] else self.joint[i0 + 1])
                kind = "acceleration" if self.by_acc[i0] else "velocity"
                why = f"exceeds its {kind} limit at any speed above {lo:.3g} mm/s ({t_d:.0f} s for {length:.2f} mm)"
                best = (
                    float(S[i0]),
                    max(0.0, float(S[i0]) - UNREACHABLE_BACKOFF_D),
                    self._singular(float(S[i0]), j, why),
                )
                break
            k = int(np.searchsorted(slow, i, side="left")) if i > i0 else k + 1
        if best is not None and best[1] < end_d:
            end_d, end_reason = best[1], best[2]
        return self._range_end(end_d, end_reason)

    def _singular(self, where: float, j: int, why: str) -> StopReason:
        idx = self.path.move_index(where)
        name = "the approach move" if idx < 0 else f"moves[{idx}]"
        return StopReason(
            StopKind.SINGULAR, f"singular pose in {name} at s = {where:.1f} mm: {self.names[j]} {why}", self.names[j]
        )

    def _range_end(self, end_d: float, end_reason: StopReason | None) -> tuple[float, StopReason | None]:
        """Where a joint would first leave its range before end_d, less POSITION_MARGIN_D."""
        stop_d = max(0.0, self.range_s - POSITION_MARGIN_D)
        if self.range_joint >= 0 and stop_d < end_d:
            return stop_d, StopReason.position_limit(self.names[self.range_joint])
        return end_d, end_reason

    def _range_crossing(self, p: np.ndarray) -> tuple[float, int]:
        """Where a joint would first leave its range (narrowed by the soft buffer), less the stray
        of q(s) from its chord between probes (q' = p), and the joint (-1: none does)."""
        S, Q = self.S, self.Q
        lim = self.printer.limiter
        first = math.inf
        who = -1
        for i, jc in enumerate(self.printer.joints):
            lo, hi = soft_range(jc.lower, jc.upper, lim.soft_buffer, jc.name)
            if lo == -math.inf and hi == math.inf:
                continue
            out = np.flatnonzero((Q[:, i] > hi) | (Q[:, i] < lo))
            if not len(out):
                continue
            k = int(out[0])
            if k == 0:
                s_c = 0.0
            else:
                q_a, q_b = Q[k - 1, i], Q[k, i]
                edge = hi if q_b > hi else lo
                s_c = float(S[k - 1] + (S[k] - S[k - 1]) * (edge - q_a) / (q_b - q_a))
                # Where q(s) bends towards the limit it may cross before the chord does.
                curv = abs(float(self.c[k, i]))
                slope = abs(float(p[k, i])) + 1e-12
                s_c -= min(curv * (S[k] - S[k - 1]) ** 2 / 8.0 / slope, S[k] - S[k - 1])
            if s_c < first:
                first, who = s_c, i
        return first, who

    def kink_stops(self, end_d: float) -> list[SpeedZone]:
        """A junction the joints pass only at a crawl is a stop: at rest the kink costs nothing,
        and the S-curve's acceleration just after it would add to the kink's within the same step."""
        k = np.flatnonzero(self.kink < KINK_STOP_V)
        out = []
        for i in k.tolist():
            if self.S[i] <= end_d:
                self.stop_node[i] = True
                out.append(SpeedZone(float(self.S[i]), float(self.S[i]), 0.0))
        return out


def _x_acc(p: np.ndarray, c: np.ndarray, a_lim: np.ndarray, A: float) -> tuple[np.ndarray, np.ndarray]:
    """The largest x the joints' accelerations allow at points of q' = p, q'' = c (rows), with
    the tool's tangential acceleration A, and the joint that sets it: where the u-interval of the
    bounds closes (u >= L0 + L1 x and u <= H0 + H1 x per joint and the tool)."""
    N, n = p.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        ap = np.abs(p)
        tiny = ap < 1e-12
        H0 = np.where(tiny, np.inf, a_lim / ap)
        H1 = np.where(tiny, 0.0, -c / np.where(tiny, 1.0, p))
        x_turn = np.where(tiny & (np.abs(c) > 0.0), a_lim / np.abs(c), np.inf)
    L0 = np.hstack([-H0, np.full((N, 1), -A)])
    H0 = np.hstack([H0, np.full((N, 1), A)])
    H1 = np.hstack([H1, np.zeros((N, 1))])
    # l_k(x) <= h_m(x) for every pair (L1 = H1): (L0_k - H0_m) + (H1_k - H1_m) x <= 0.
    D0 = L0[:, :, None] - H0[:, None, :]
    D1 = H1[:, :, None] - H1[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        x_pair = np.where(D1 > 0.0, -D0 / D1, np.inf)
    x_pair = np.where(np.isnan(x_pair), np.inf, x_pair)
    x_acc = np.minimum(x_pair.min(axis=2)[:, :n], x_pair.min(axis=1)[:, :n])
    x_acc = np.minimum(x_acc, x_turn)
    ja = np.argmin(x_acc, axis=1)
    return x_acc[np.arange(N), ja], ja


def _reachability(x_cap: np.ndarray, h: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The backward and forward passes of TOPP-RA (module docstring) for caps x_cap at the nodes
    and the path acceleration u >= 0 allowed on each interval (|dv/dt| <= u there): the
    time-optimal speed at each node, from rest to rest.

    With one bound on u per interval the controllable set of node i is
    K_i = min_{j >= i} (x_cap_j + 2 (U_j - U_i)), U the running integral of u over s, and the
    forward pass x_i = min_{j <= i} (K_j - 2 U_j) + 2 U_i: two running minima, no loop."""
    U = np.concatenate([[0.0], np.cumsum(2.0 * h * u)])
    K = np.minimum.accumulate((x_cap + U)[::-1])[::-1] - U
    X = np.minimum.accumulate(np.concatenate([[0.0], (K - U)[1:]])) + U
    return np.sqrt(np.maximum(np.minimum(X, K), 0.0))


def _interval_t(v: np.ndarray, h: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Each interval's time at constant acceleration between its nodes' speeds (rest at both ends:
    up and down within it at u)."""
    vs = v[:-1] + v[1:]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(vs > 0.0, 2.0 * h / np.where(vs > 0.0, vs, 1.0), 2.0 * np.sqrt(h / u))


def _pieces(grid: _Grid, n: int, end_d: float, x_feed: np.ndarray) -> tuple[np.ndarray, np.ndarray, Pieces]:
    """The speed caps at the nodes, the plan's speed, and per stretch between stop points the
    S-curve's acceleration, over the first n points.

    The S-curve moves at a path acceleration of at most u_p. Joint j keeps its
    acceleration limit a_j at path speed v = sqrt(x) and any |u| <= u_p where
    |q''| x + |q'| u_p <= a_j, so with the caps x <= (a_j - |q'| u_p) / |q''| and the joints'
    speed caps the S-curve is safe wherever it is below them, whatever it does there (braking for
    a cap, an override, a pause): it brakes for the caps itself, so the zones are the caps, not
    the plan's braking ramps. The S-curve cannot lower its acceleration in motion (its plans
    for the caps ahead assume it), but it may raise it at any time: so u_p at a point is what the
    joints take at rest there and everywhere after it up to the next stop point (a running
    minimum from the stretch's end), and rises past the last point that held it down. A lower
    u_p raises the caps on curved stretches of q(s) and lowers everything else: per stretch, the
    share r of that schedule whose time-optimal traversal (`_reachability` under those caps, the
    programmed feeds x_feed and u_p) is shortest is taken; that traversal is the plan's speed."""
    A = float(grid.printer.cartesian.accel)
    S = grid.S[:n]
    h = grid.h[: n - 1]
    stop = grid.stop_node[:n].copy()
    stop[0] = stop[n - 1] = True
    broken = grid.broken[: n - 1]
    slope, c, adds = grid.slope[:n], grid.c[:n], grid.adds[:n]
    a_full = grid.a_full
    jerk_j = float(grid.printer.cartesian.jerk)
    # Stretches of intervals: a new one after each stop node and across a break (a pole).
    start = np.zeros(n - 1, dtype=bool)
    start[0] = True
    start[1:] = stop[1:-1] | broken[:-1]
    piece = np.cumsum(start) - 1
    n_p = int(piece[-1]) + 1
    # The tangential headroom at rest, the most any u_p can be on the stretch.
    head = np.full(n, np.inf)
    for j, a_j in enumerate(a_full.tolist()):
        with np.errstate(divide="ignore"):
            head = np.minimum(head, np.where(slope[:, j] > 0.0, a_j / slope[:, j], np.inf))
    head_int = np.minimum(np.minimum(head[:-1], head[1:]), A / TANGENTIAL_SHARE) * TANGENTIAL_SHARE
    # The running minimum from each stretch's end: offsets keep the stretches apart (later ones
    # above every earlier value, so a minimum never reaches back across a stretch's end).
    lift = (piece * (2.0 * A + 1.0)).astype(float)
    u_max = np.minimum.accumulate((head_int + lift)[::-1])[::-1] - lift
    x_fixed = np.minimum(grid.x_vel[:n], grid.kink[:n] ** 2)
    x_fixed = np.minimum(x_fixed, grid.x_path[:n])
    x_fixed = np.where(stop, 0.0, x_fixed)
    ends = np.flatnonzero(broken) + 1
    best_t = np.full(n_p, np.inf)
    best_r = np.ones(n_p)
    for r in ACCEL_CANDIDATES:
        u_int = r * u_max
        caps = _accel_caps(x_fixed, slope, c, a_full, u_int, adds, jerk_j)
        v = _speed(np.minimum(caps, x_feed[:n]), h, u_int, ends)
        t = np.bincount(piece, weights=_interval_t(v, h, u_int), minlength=n_p)
        better = t < best_t
        best_t = np.where(better, t, best_t)
        best_r = np.where(better, r, best_r)
    u_int = best_r[piece] * u_max
    # Down to a geometric grid below the tool's: the acceleration rises by whole steps, not
    # on every interval where the headroom grows a little.
    u_int = A * RISE_STEP ** np.floor(np.log(np.maximum(u_int, 1e-9) / A) / math.log(RISE_STEP) + 1e-9)
    caps = _accel_caps(x_fixed, slope, c, a_full, u_int, adds, jerk_j)
    v = _speed(np.minimum(caps, x_feed[:n]), h, u_int, ends)
    first = np.flatnonzero(start)
    begins = S[first]
    begins[0] = 0.0
    # The rises: an interval whose acceleration is above the one before it in its stretch.
    up = 1 + np.flatnonzero(~start[1:] & (u_int[1:] > u_int[:-1] * (1.0 + 1e-12)))
    out = Pieces(
        np.column_stack([begins, np.append(S[first[1:]], end_d + 1.0), u_int[first]]),
        np.bincount(piece[up], minlength=n_p),
        np.column_stack([S[up], u_int[up]]),
    )
    return np.sqrt(caps), v, out


def _accel_caps(
    x_fixed: np.ndarray,
    slope: np.ndarray,
    c: np.ndarray,
    a_full: np.ndarray,
    u_int: np.ndarray,
    adds: np.ndarray,
    jerk_j: float,
) -> np.ndarray:
    """The caps on x at the nodes for the intervals' accelerations u_int (`_pieces`), under the
    caps x_fixed that do not depend on them; q'' is c. Joint by joint, as in `_Grid`; where a
    joint's q' and q'' have one sign (`adds`), `_relieved_caps`."""
    u_node = np.maximum(np.concatenate([u_int[:1], u_int]), np.concatenate([u_int, u_int[-1:]]))
    x = x_fixed
    for j, a_j in enumerate(a_full.tolist()):
        room = a_j - slope[:, j] * u_node
        curv = np.abs(c[:, j])
        with np.errstate(divide="ignore", invalid="ignore"):
            # The sampled q'' is the uncertain part (second differences): its share has the margin.
            x_acc = np.where(
                curv > 0.0, ACCEL_MARGIN * np.maximum(room, 0.0) / curv, np.where(room >= 0.0, np.inf, 0.0)
            )
        k = np.flatnonzero(adds[:, j] & (x_acc < x) & (room > 0.0))
        if len(k):
            x_acc[k] = _relieved_caps(x_acc[k], curv[k] / ACCEL_MARGIN, slope[k, j], u_node[k], a_j, jerk_j)
        x = np.minimum(x, x_acc)
    return x


# nogil: a plan made beside the real-time loop leaves it the interpreter meanwhile
@numba.njit("float64[::1](float64[:], float64[:], float64[:], float64[:], float64, float64)", cache=True, nogil=True)
def _relieved_caps(
    x_old: np.ndarray, q2: np.ndarray, q1: np.ndarray, u: np.ndarray, a_j: float, jerk_j: float
) -> np.ndarray:
    """Higher caps on x for a joint whose q'' x and q' u add when the path accelerates (q2 = |q''|
    with its margin, q1 = |q'|, u the S-curve's acceleration there).

    Braking takes from such a joint, so |q2 v^2 - q1 b| <= a_j for any braking b <= u once
    q2 c^2 <= a_j (and q1 u <= a_j, the stretch's tangential headroom). Accelerating states of
    the jerk-limited S-curve below a cap c keep their release speed v + a^2/(2J) at most c (it
    never overshoots its target, and enters a lower zone no faster than its cap): with
    w = c - v, a <= min(u, sqrt(2 J w)). So only q2 v^2 + q1 a must stay within a_j, and it is at
    most q2 c^2 - k w + q1 sqrt(2 J w) for w <= w_max = min(u^2/(2J), c), with
    k = q2 (2c - w_max) (as w^2 <= w_max w); its largest value over w has a closed form. The
    worst case the old caps take, q2 c^2 + q1 u, bounds it, so the largest c that keeps the bound
    within a_j (bisected: the bound grows with c) is at least the old cap's speed.

    Compiled, node by node: as numpy over all nodes at once, its 40 bisection steps took a third
    of a plan's time."""
    out = np.empty(len(x_old))
    root_2j = math.sqrt(2.0 * jerk_j)
    for i in range(len(x_old)):
        lo = math.sqrt(x_old[i])
        hi = math.sqrt(a_j / q2[i])
        m = q1[i] * root_2j
        delta = u[i] * u[i] / (2.0 * jerk_j)
        for _ in range(40):
            cv = 0.5 * (lo + hi)
            w_max = min(delta, cv)
            k = q2[i] * (2.0 * cv - w_max)
            root = m / (2.0 * max(k, 1e-300))  # sqrt of the unconstrained best w
            if root * root <= w_max:
                inner = m * m / (4.0 * max(k, 1e-300))
            else:
                inner = m * math.sqrt(w_max) - k * w_max
            if q2[i] * cv * cv + inner <= a_j:
                lo = cv
            else:
                hi = cv
        out[i] = max(x_old[i], lo * lo)
    return out


def _speed(caps: np.ndarray, h: np.ndarray, u_int: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """The time-optimal speed under the caps, the passes cut where the scan breaks (`ends`: the
    first node after each break)."""
    v = np.empty(len(caps))
    for a, b in zip([0, *ends.tolist()], [*ends.tolist(), len(caps)]):
        # Across a break the two sides are planned apart: the pole between them is a stop.
        cut = caps[a:b].copy()
        cut[0] = cut[-1] = 0.0
        v[a:b] = _reachability(cut, h[a : b - 1], u_int[a : b - 1])
    return v


def _plan_zones(
    S: np.ndarray, v: np.ndarray, stop_node: np.ndarray, binding: np.ndarray, v_chord: np.ndarray
) -> list[SpeedZone]:
    """The caps as the S-curve's speed zones where the joints bind (at either end of an
    interval): per interval the lower of its ends' caps (a stop point is a zone of its own, so
    next to one the other end counts; between two, the joints' speeds along the interval's own
    chord), runs whose caps differ by less than PLAN_MERGE at the lowest of them."""
    va, vb = v[:-1], v[1:]
    sa, sb = stop_node[:-1], stop_node[1:]
    cap = np.where(sa & ~sb, vb, np.where(sb & ~sa, va, np.minimum(va, vb)))
    cap = np.where(sa & sb, v_chord, cap)
    bind = binding[:-1] | binding[1:] | (sa & sb)
    on = np.flatnonzero(bind & (cap > 0.0))  # the intervals that get a zone, in runs
    out: list[SpeedZone] = []
    run: list[float] | None = None  # [s_begin, s_end, lowest, highest, last interval] of the open run
    for i, b, e, c in zip(on.tolist(), S[on].tolist(), S[on + 1].tolist(), cap[on].tolist()):
        if run is not None and run[4] == i - 1 and max(run[3], c) <= PLAN_MERGE * min(run[2], c):
            run[1], run[2], run[3], run[4] = e, min(run[2], c), max(run[3], c), i
            continue
        if run is not None:
            out.append(SpeedZone(run[0], run[1], run[2]))
        run = [b, e, c, c, i]
    if run is not None:
        out.append(SpeedZone(run[0], run[1], run[2]))
    return out
