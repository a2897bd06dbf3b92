"""The paper's experiments as job documents, shared by tests/test_paper_experiments.py and the
benchmark tests/bench/limiter.py (not collected by pytest: no test_ prefix)."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from printserver.config import PrinterConfig, demo_printer
from printserver.jobdoc import JobDoc, parse_job
from printserver.motion.pose import Pose


@dataclass(frozen=True)
class Experiment:
    name: str
    printer: PrinterConfig
    job: JobDoc


def with_limiter(printer: PrinterConfig, **limiter) -> PrinterConfig:
    d = printer.model_dump()
    d["limiter"].update(limiter)
    return PrinterConfig.model_validate(d)


def _two_link_start(xy: tuple[float, float]) -> list[float]:
    from printserver.drivers.registry import make_driver

    p = demo_printer("two-link")
    q = make_driver(p).inverse(Pose(np.array([xy[0], xy[1], 0.0])), np.array(p.printer.home, dtype=float))
    return [float(x) for x in q]


def line_past_limit() -> Experiment:
    """Section 4.4: a straight line whose inverse kinematics takes j1 past its 90 degree limit."""
    doc = {
        "name": "line-past-90",
        "feed": 800.0,
        "start": {"joints": [0.0, 90.0]},
        "moves": [{"type": "line", "to": [-400.0, 300.0, 0.0]}],
    }
    return Experiment("1 two-link line past 90 deg", demo_printer("two-link"), parse_job(doc))


# Section 4.8: centre and radius chosen so that at 800 mm/s (the path caps it at sqrt(3000 r) =
# 671 mm/s) both joint limits are exceeded without the limiter: j1 peaks at 1.42x its speed limit
# and 1.14x its acceleration limit.
CIRCLE_CENTRE = (250.0, 100.0)
CIRCLE_R = 150.0


def circle() -> Experiment:
    cx, cy = CIRCLE_CENTRE
    start = (cx + CIRCLE_R, cy)
    doc = {
        "name": "circle",
        "feed": 800.0,
        "start": {"joints": _two_link_start(start)},
        "moves": [{"type": "arc", "to": [start[0], start[1], 0.0], "center": [cx, cy, 0.0], "turns": 1}],
    }
    return Experiment("2 two-link circle 800 mm/s", demo_printer("two-link"), parse_job(doc))


def _axis(a_deg: float, c_deg: float) -> list[float]:
    a, c = math.radians(a_deg), math.radians(c_deg)
    return [math.sin(a) * math.sin(c), math.sin(a) * math.cos(c), math.cos(a)]


XYZAC_MOVES = [
    {"type": "line", "to": [140.0, 0.0, -40.0]},
    {"type": "line", "to": [140.0, 140.0, -40.0]},
    {"type": "line", "to": [-140.0, 140.0, -40.0]},
    {"type": "line", "to": [-140.0, -120.0, -40.0], "axis": _axis(12.0, 0.0)},
    {"type": "line", "to": [0.0, -120.0, -40.0], "axis": _axis(12.0, 40.0)},
    {"type": "line", "to": [0.0, 0.0, 0.0], "axis": _axis(0.5, 40.0)},
    {"type": "line", "to": [140.0, 0.0, 0.0]},
]


def xyzac(soft_buffer: float) -> Experiment:
    """Section 6: linear moves at 300 mm/s up to 140 mm from the centre (limits at 150), tilting
    A by 12 degrees and turning C by 40 on the way."""
    doc = {"name": "xyzac-moves", "feed": 300.0, "moves": XYZAC_MOVES}
    p = with_limiter(demo_printer("xyzac"), soft_buffer=soft_buffer)
    return Experiment(f"3 xyzac 300 mm/s buffer {soft_buffer:g}", p, parse_job(doc))


def paper_experiments() -> list[Experiment]:
    return [line_past_limit(), circle(), xyzac(6.6), xyzac(0.0)]


# -- experiment 4: a seeded corpus of random jobs over every demo printer -----------------------


def _workspace(name: str, rng: np.random.Generator, home: np.ndarray) -> np.ndarray:
    """A random point the printer can plausibly reach (reachability is still the pipeline's job)."""
    if name == "two-link":
        r = rng.uniform(150.0, 560.0)
        a = rng.uniform(-1.2, 1.9)
        return np.array([r * math.cos(a), r * math.sin(a), 0.0])
    if name == "cartesian":
        return np.array([rng.uniform(-140.0, 490.0), rng.uniform(-140.0, 290.0), rng.uniform(-100.0, 90.0)])
    if name == "xyzac":
        return np.array([rng.uniform(-130.0, 130.0), rng.uniform(-130.0, 130.0), rng.uniform(-80.0, 80.0)])
    return home + rng.uniform(-150.0, 150.0, 3)


def random_job(printer: PrinterConfig, rng: np.random.Generator, n_moves: int = 4) -> dict:
    """Lines, arcs (in the xy plane) and NURBS at feeds up to the printer's maximum."""
    from printserver.drivers.registry import make_driver

    home = np.asarray(make_driver(printer).forward(printer.printer.home).xyz, dtype=float)
    planar = printer.printer.driver == "two-link"
    cur = home.copy()
    moves: list[dict] = []
    for _ in range(n_moves):
        kind = rng.choice(["line", "arc", "nurbs"])
        feed = float(rng.uniform(0.2, 1.0) * printer.cartesian.feed_max)
        if kind == "line":
            to = _workspace(printer.name, rng, home)
            moves.append({"type": "line", "to": to.tolist(), "feed": feed})
            cur = to
        elif kind == "arc":
            r = rng.uniform(20.0, 80.0)
            phi = rng.uniform(0.0, 2 * math.pi)
            centre = cur + r * np.array([math.cos(phi), math.sin(phi), 0.0])
            turn = rng.uniform(0.5, 2 * math.pi)
            a0 = math.atan2(cur[1] - centre[1], cur[0] - centre[0])
            to = centre + r * np.array([math.cos(a0 + turn), math.sin(a0 + turn), 0.0])
            to[2] = cur[2]
            moves.append({"type": "arc", "to": to.tolist(), "center": centre.tolist(), "feed": feed})
            cur = to
        else:
            pts = [cur]
            for _ in range(3):
                step = rng.uniform(-60.0, 60.0, 3)
                if planar:
                    step[2] = 0.0
                pts.append(pts[-1] + step)
            moves.append({"type": "nurbs", "degree": 3, "points": [p.tolist() for p in pts], "feed": feed})
            cur = pts[-1]
        if printer.name == "xyzac" and rng.random() < 0.5:
            # Tilted axes only: at A = 0 the C angle is undetermined and the driver keeps the
            # seed's, so leaving the vertical makes C jump (a singularity, paper section 5).
            a, c = rng.uniform(5.0, 20.0), rng.uniform(-60.0, 60.0)
            moves[-1]["axis"] = _axis(a, c)
    doc = {"name": "random", "feed": float(printer.cartesian.feed_max), "moves": moves}
    if printer.name == "xyzac":
        doc["start"] = {"joints": [0.0, 0.0, 0.0, 10.0, 0.0]}
    return doc


def planned_run(printer: PrinterConfig, job: JobDoc, *, limiter: bool | None = None, here=None):
    """The job's plan and its run on the printer's own kinematics (as the worker makes them)."""
    from printserver.drivers.registry import make_driver
    from printserver.motion.feed_plan import plan_job
    from printserver.motion.job_run import JobRun

    driver = make_driver(printer)
    return JobRun(plan_job(printer, job, driver, here=here, limiter=limiter), driver)


# -- the yardstick: TOPP-RA's time-optimal timing of the same path (no jerk limit) ------------------


@dataclass(frozen=True)
class _Sampled:
    """A stretch [s0, s1] of a run's path on n stations, for the time-optimal solvers: u in m
    from s0, and per station the joints (radians, metres: both solvers are better conditioned
    so), the tool point (m) and u itself as the coordinates; their speed limits (the programmed
    feed, or feed_max, on the tool's three axes and on u) and acceleration limits (the tool's
    accel on each axis and on u, so tangentially too)."""

    u: np.ndarray
    coords: np.ndarray
    v_joint: np.ndarray  # per joint
    feed: Callable[[float], float]  # m/s at u (m)
    a_max: np.ndarray  # per coordinate

    def v_max(self, u_m: float) -> np.ndarray:
        return np.concatenate([self.v_joint, [self.feed(u_m)] * 4])


def _sampled(r, s0: float, s1: float, n: int, programmed: bool) -> _Sampled:
    p = r.printer
    s = np.linspace(s0, s1, n)
    q = np.asarray(r.driver.inverse(r.path.pose(s0), np.asarray(r.start_joints, dtype=float)), dtype=float)
    rows = []
    for si in s:
        q = np.asarray(r.driver.inverse(r.path.pose(float(si)), q), dtype=float)
        rows.append(q)
    rev = np.array(r.driver.revolute, dtype=bool)
    scale = np.where(rev, math.pi / 180.0, 1e-3)
    xyz = np.array([r.path.position(float(si)) for si in s]) * 1e-3
    u = (s - s0) * 1e-3
    coords = np.hstack([np.array(rows) * scale, xyz, u[:, None]])
    acc_c = p.cartesian.accel * 1e-3
    a_max = np.concatenate([[j.acceleration for j in p.joints] * scale, [acc_c] * 4])
    plan = r.plan
    bounds = plan.path.move_bounds()

    def feed_at(u_m: float) -> float:
        # The programmed feed of the move at that point; where two meet, the lower of them.
        if not programmed:
            return p.cartesian.feed_max * 1e-3
        s_d = s0 + float(u_m) * 1e3
        here = [plan.feeds[i] if i >= 0 else plan.job_feed for i, b, e in bounds if b - 1e-9 <= s_d <= e + 1e-9]
        return min(here or [plan.job_feed]) * 1e-3

    v_joint = np.array([j.velocity for j in p.joints]) * scale
    return _Sampled(u, coords, v_joint, feed_at, a_max)


def _piece_bound(r, s0: float, s1: float, n: int, programmed: bool) -> float:
    import toppra as ta
    import toppra.algorithm as ta_algo
    import toppra.constraint as ta_c

    logging.getLogger("toppra").setLevel(logging.ERROR)
    st = _sampled(r, s0, s1, n, programmed)
    path = ta.SplineInterpolator(st.u, st.coords)

    def vlim(u_m: float) -> np.ndarray:
        v = st.v_max(u_m)
        return np.vstack([-v, v]).T

    pcv = ta_c.JointVelocityConstraintVarying(vlim)
    pca = ta_c.JointAccelerationConstraint(np.vstack([-st.a_max, st.a_max]).T)
    grid = np.linspace(0.0, st.u[-1], n)
    inst = ta_algo.TOPPRA([pcv, pca], path, gridpoints=grid, parametrizer="ParametrizeConstAccel")
    traj = inst.compute_trajectory(0.0, 0.0)
    return float(traj.duration)


def topp3_time(r, s_end: float, *, programmed: bool = True) -> float | None:
    """Sum of rest-to-rest times between the path's stop points, up to s_end, of copp-py's
    jerk-limited time-optimal path parameterization (TOPP3, solved as a second-order cone
    program): `topp_bound`'s constraints and the path's jerk |d3s/dt3| <= the tool's jerk, as the
    S-curve keeps it. None when a stretch cannot be solved.

    Not a bound: the jerk rows are linearised about a reference profile (TOPP-RA's first, then
    each solution's own, while that still gains), so the result is a jerk-limited timing that a
    planner can reach, within about 1 % of ruckig's exact optimum on straight stretches. What it
    shows is what the jerk costs on the path: no jerk-limited run reaches `topp_bound`."""
    total = 0.0
    for a, b in _stretches(r, s_end):
        t = _piece_topp3(r, a, b, max(200, min(400, int(b - a))), programmed)
        if t is None:
            return None
        total += t
    return total


def _piece_topp3(r, s0: float, s1: float, n: int, programmed: bool) -> float | None:
    import copp_py as copp

    # Clarabel gives up on some finer grids (InsufficientProgress, MaxIterations) where it
    # solves the same stretch on a coarser one: then the LP form, then 200 stations.
    for stations in dict.fromkeys((n, 200)):
        for solver in (copp.solver.topp3_socp, copp.solver.topp3_lp):
            t = _topp3_on(r, s0, s1, stations, programmed, solver)
            if t is not None:
                return t
    return None


def _topp3_on(r, s0: float, s1: float, n: int, programmed: bool, solver) -> float | None:
    from scipy.interpolate import CubicSpline

    st = _sampled(r, s0, s1, n, programmed)
    f = CubicSpline(st.u, st.coords)
    d1, d2, d3 = f(st.u, 1), f(st.u, 2), f(st.u, 3)
    d1[:, -1], d2[:, -1], d3[:, -1] = 1.0, 0.0, 0.0  # u is the path's own coordinate
    # Only the path's jerk is limited, as the S-curve limits it; the joints' and axes' is free.
    j_max = np.full(st.coords.shape[1], 1e9)
    j_max[-1] = r.printer.cartesian.jerk * 1e-3
    v = np.array([st.v_max(x) for x in st.u])
    return topp3_rest_to_rest(st.u, (st.coords, d1, d2, d3), v, st.a_max, j_max, solver)


def topp3_rest_to_rest(u, q: tuple, v_max, a_max, j_max, solver=None) -> float | None:
    """copp-py's TOPP3 time from rest to rest along u (n stations) of the coordinates q (a tuple
    of their values and first, second and third derivatives in u, rows by station) with speed
    limits v_max (per station and coordinate) and acceleration and jerk limits a_max, j_max (per
    coordinate); None when it cannot be solved. The jerk rows are linearised about TOPP-RA's
    profile, then about each solution's own while that still gains."""
    import copp_py as copp

    solver = solver or copp.solver.topp3_socp
    n = len(u)
    robot = copp.Robot(q[0].shape[1])
    robot.append_s(u)
    robot.set_q(q[0], q[1], q[2], 0, dddq=q[3])
    robot.add_velocity_limits(v_max, -v_max, start_idx_s=0, length=n)
    robot.add_acceleration_limits(a_max, -a_max, start_idx_s=0, length=n)
    robot.add_jerk_limits(j_max, -j_max, start_idx_s=0, length=n)
    topp2 = copp.solver.topp2_ra
    try:
        a_ref = topp2.solve(topp2.Problem(robot.constraints, (0, n - 1), (0.0, 0.0)))
    except copp.CoppError:
        return None
    best, b_ref = None, None
    for _ in range(4):
        try:
            prof = solver.solve(solver.Problem(robot.constraints, np.maximum(a_ref, 1e-6), b_linearization=b_ref))
        except copp.CoppError:
            break  # the last solved linearisation stands
        t, _ = copp.interpolation.s_to_t_topp3(u, prof)
        gained = best is None or t < best * (1.0 - 1e-3)
        best = t if best is None else min(best, t)
        if not gained:
            break
        a_ref, b_ref = np.asarray(prof.a), np.asarray(prof.b)
    return best


def _jerk_floor(r, s0: float, s1: float) -> float:
    """Ruckig's time-optimal rest-to-rest motion over s1 - s0 mm with the tool's acceleration and
    jerk and the highest programmed feed of the moves on it: no jerk-limited traversal of that
    stretch is faster, whatever the joints allow."""
    p, plan = r.printer, r.plan
    feeds = [plan.feeds[i] if i >= 0 else plan.job_feed for i, b, e in plan.path.move_bounds() if b < s1 and e > s0]
    v_max = min(max(feeds, default=plan.job_feed), p.cartesian.feed_max)
    return ruckig_rest_to_rest(s1 - s0, v_max, p.cartesian.accel, p.cartesian.jerk)


def ruckig_rest_to_rest(distance: float, v_max: float, a_max: float, j_max: float) -> float:
    """Ruckig's time-optimal one-dimensional motion over `distance` from rest to rest."""
    import ruckig

    otg, inp, out = ruckig.Ruckig(1), ruckig.InputParameter(1), ruckig.Trajectory(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
    inp.target_position, inp.target_velocity, inp.target_acceleration = [distance], [0.0], [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v_max], [a_max], [j_max]
    otg.calculate(inp, out)
    return float(out.duration)


def topp_bound(r, s_end: float, *, programmed: bool = True, jerk: bool = False) -> float:
    """Sum of rest-to-rest TOPP-RA times between the path's stop points, up to s_end.

    `programmed`: each move at most at its programmed feed, as the run keeps it; else every move
    at the printer's feed_max (the ceiling the plan itself is computed for, which the override
    may raise the feeds to). `jerk`: per stretch the larger of that and `_jerk_floor`, a bound
    of jerk-limited runs that still knows nothing of the path's curves and joints."""
    total = 0.0
    for a, b in _stretches(r, s_end):
        t = _piece_bound(r, a, b, max(200, min(3000, int((b - a) * 4))), programmed)
        total += max(t, _jerk_floor(r, a, b)) if jerk else t
    return total


def _stretches(r, s_end: float) -> list[tuple[float, float]]:
    """The path from stop point to stop point up to s_end, stretches of under 1 um left out."""
    stops = sorted({z.s_begin for z in r.path.zones() if z.v_max == 0.0 and 0.0 < z.s_begin < s_end})
    edges = [0.0, *stops, s_end]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b - a > 1e-3]
