"""Native paths by arc length: exactness, NURBS accuracy against independent geomdl quadrature,
validation messages, orientation and speed zones."""

import json
import math

import numpy as np
import pytest
from geomdl import NURBS
from scipy.integrate import quad
from scipy.optimize import brentq

from printserver.config import CartesianLimits
from printserver.jobdoc import JobError, parse_job
from printserver.motion.nurbs import clamped_uniform_knots
from printserver.motion.path import APPROACH, build_path
from printserver.motion.pose import Pose
from printserver.motion.scurve import SpeedZone

CART = CartesianLimits(feed_max=1000.0, accel=3000.0, jerk=40000.0)
ORIGIN = Pose(np.zeros(3))
SHARED_CURVES = [
    "geomdl_ex_curve04_unit_circle",
    "geomdl_ex_curve3d01_bspline3d",
    "linuxcnc_G6.2_Curva_Chitarra",
    "linuxcnc_G6.2_Curva_Scrool_M",
]


def job(*moves, feed=100.0):
    return parse_job({"name": "t", "feed": feed, "moves": list(moves)})


def path_of(*moves, start=ORIGIN, planar=False, feed=100.0, **kw):
    return build_path(job(*moves, feed=feed), start, CART, planar=planar, **kw)


def refused(*moves, start=ORIGIN, planar=False) -> JobError:
    with pytest.raises(JobError) as ei:
        path_of(*moves, start=start, planar=planar)
    return ei.value


class Oracle:
    """Arc length of a geomdl curve by adaptive quadrature of |C'(u)|, and its inverse."""

    def __init__(self, degree, points, weights, knots):
        c = NURBS.Curve()
        c.degree = degree
        c.ctrlpts = [list(p) for p in points]
        c.weights = list(weights)
        c.knotvector = list(knots)
        self.c = c
        self.kn = sorted(set(c.knotvector))
        self.cum = [0.0]
        for a, b in zip(self.kn[:-1], self.kn[1:]):
            self.cum.append(self.cum[-1] + self._quad(a, b))

    def _speed(self, u):
        return float(np.linalg.norm(self.c.derivatives(u, 1)[1]))

    def _quad(self, a, b):
        return quad(self._speed, a, b, epsabs=1e-13, epsrel=1e-13, limit=200)[0]

    def s_at(self, u):
        j = min(max(np.searchsorted(self.kn, u, side="right") - 1, 0), len(self.kn) - 2)
        return self.cum[j] + self._quad(self.kn[j], u)

    def point_at_s(self, s):
        j = min(max(np.searchsorted(self.cum, s, side="right") - 1, 0), len(self.kn) - 2)
        u = brentq(lambda x: self.cum[j] + self._quad(self.kn[j], x) - s, self.kn[j], self.kn[j + 1], xtol=1e-14)
        return np.array(self.c.evaluate_single(u))

    @property
    def length(self):
        return self.cum[-1]


def shared_curve(test_data, name):
    d = json.loads((test_data / "nurbs" / f"{name}.json").read_text())
    pts = [list(p) + [0.0] * (3 - len(p)) for p in d["control_points"]]
    move = {"type": "nurbs", "degree": d["degree"], "points": pts, "weights": d["weights"], "knots": d["knots"]}
    return d, pts, move


@pytest.mark.parametrize("name", SHARED_CURVES)
def test_shared_nurbs_length_and_reference_samples(test_data, name):
    d, pts, move = shared_curve(test_data, name)
    p = path_of(move, start=Pose(np.array(pts[0])))
    oracle = Oracle(d["degree"], pts, d["weights"], d["knots"])
    assert p.length_d == pytest.approx(oracle.length, rel=1e-9)
    assert p.move_bounds() == [(0, 0.0, p.length_d)]
    for sample in d["reference_evaluation"]["samples"]:
        ref = np.array(sample["point"] + [0.0] * (3 - len(sample["point"])))
        s = oracle.s_at(sample["u_normalized"])
        # the references carry 10 digits; the table itself is built to 1e-8 of the control polygon
        assert np.linalg.norm(p.position(s) - ref) < 1e-6 * p.length_d + 1e-8


def test_shared_unit_circle_is_two_pi(test_data):
    _, pts, move = shared_curve(test_data, "geomdl_ex_curve04_unit_circle")
    p = path_of(move, start=Pose(np.array(pts[0])))
    assert p.length_d == pytest.approx(2 * math.pi, rel=2e-5)
    r = np.linalg.norm(p.polyline(500), axis=1)
    assert np.all(np.abs(r - 1.0) < 1e-4)  # the source's 0.707 weights bend the radius by ~1e-4 at most


def test_shared_curve_is_planar_and_a_tilted_one_is_refused(test_data):
    _, pts, move = shared_curve(test_data, "geomdl_ex_curve3d01_bspline3d")
    err = refused(move, start=Pose(np.array(pts[0])), planar=True)
    assert err.where.startswith("moves[0].points[") and "z = 0" in err.reason


def random_nurbs(rng, degree, n, rational):
    pts = np.cumsum(rng.uniform(-20, 20, size=(n, 3)), axis=0)
    w = rng.uniform(0.3, 3.0, size=n) if rational else np.ones(n)
    return {"type": "nurbs", "degree": degree, "points": pts.tolist(), "weights": w.tolist()}


def test_random_nurbs_positions_are_on_the_curve_at_the_right_length():
    rng = np.random.default_rng(11)
    for trial in range(6):
        degree = int(rng.integers(1, 5))
        move = random_nurbs(rng, degree, int(rng.integers(degree + 1, degree + 9)), rational=trial % 2 == 1)
        p = path_of(move, start=Pose(np.array(move["points"][0])))
        oracle = Oracle(degree, move["points"], move["weights"], clamped_uniform_knots(len(move["points"]), degree))
        assert p.length_d == pytest.approx(oracle.length, rel=1e-9)
        for s in rng.uniform(0, p.length_d, 3):
            assert np.linalg.norm(p.position(s) - oracle.point_at_s(s)) < 1e-6 * p.length_d


def random_moves(rng, n):
    """A chain of lines, arcs (some helical, some with turns) and NURBS, each starting where the last ended."""
    moves, cur = [], np.zeros(3)
    for k in range(n):
        kind = k % 3
        if kind == 0:
            to = cur + rng.uniform(-50, 50, 3)
            moves.append({"type": "line", "to": to.tolist()})
        elif kind == 1:
            normal = rng.normal(size=3)
            normal /= np.linalg.norm(normal)
            radial = np.cross(normal, rng.normal(size=3))
            radial *= rng.uniform(1, 40) / np.linalg.norm(radial)
            center = cur - radial
            angle = rng.uniform(0.1, 6.2)
            rot = radial * math.cos(angle) + np.cross(normal, radial) * math.sin(angle)
            rise = rng.uniform(-10, 10) if k % 2 else 0.0
            to = center + rot + rise * normal
            moves.append(
                {
                    "type": "arc",
                    "to": to.tolist(),
                    "center": center.tolist(),
                    "normal": normal.tolist(),
                    "turns": int(rng.integers(0, 2)),
                }
            )
        else:
            pts = cur + np.cumsum(rng.uniform(-15, 15, size=(5, 3)), axis=0)
            pts[0] = cur
            to = pts[-1]
            moves.append(
                {"type": "nurbs", "degree": 3, "points": pts.tolist(), "weights": rng.uniform(0.5, 2, 5).tolist()}
            )
        cur = np.asarray(to, dtype=float)
    return moves


def test_arc_length_property_on_random_chains():
    rng = np.random.default_rng(5)
    p = path_of(*random_moves(rng, 30))
    ds = 1e-3
    for s in rng.uniform(0, p.length_d - ds, 2000):
        chord = np.linalg.norm(p.position(s + ds) - p.position(s))
        # chord of a curve with curvature <= 1/mm over 1 um differs from the arc by < 1e-7 relative
        assert chord == pytest.approx(ds, rel=2e-6)
        t = p.tangent(s)
        assert np.linalg.norm(t) == pytest.approx(1.0, abs=1e-9)
    # continuity: no jumps at the move boundaries
    for _, _a, b in p.move_bounds():
        assert np.linalg.norm(p.position(b - 1e-9) - p.position(b)) < 1e-6


def test_random_arcs_stay_on_their_circle_and_end_at_to():
    moves = random_moves(np.random.default_rng(3), 60)
    p = path_of(*moves)
    for idx, a, b in p.move_bounds():
        m = moves[idx]
        if m["type"] != "arc":
            continue
        c, n = np.array(m["center"]), np.array(m["normal"])
        start = p.position(a)
        r0 = np.linalg.norm((start - c) - ((start - c) @ n) * n)
        for s in np.linspace(a, b, 7):
            q = p.position(s) - c
            assert np.linalg.norm(q - (q @ n) * n) == pytest.approx(r0, rel=1e-9)
        assert np.linalg.norm(p.position(b) - np.array(m["to"])) < 1e-6
        # counter-clockwise about the normal
        t0 = p.tangent(a)
        assert np.cross(start - c, t0) @ n > 0


def test_full_circle_and_turns():
    p = path_of(
        {"type": "line", "to": [10, 0, 0]},
        {"type": "arc", "to": [10, 0, 0], "center": [0, 0, 0], "turns": 1},
        {"type": "arc", "to": [0, 10, 0], "center": [0, 0, 0], "turns": 2},
    )
    (_, a0, b0), (_, a1, b1), (_, a2, b2) = p.move_bounds()
    assert b1 - a1 == pytest.approx(2 * math.pi * 10, rel=1e-12)
    assert b2 - a2 == pytest.approx(2 * math.pi * 10 * 2.25, rel=1e-12)
    assert np.allclose(p.position(a1 + math.pi * 5), [0, 10, 0], atol=1e-9)  # a quarter turn, counter-clockwise
    cw = path_of(
        {"type": "line", "to": [10, 0, 0]}, {"type": "arc", "to": [0, 10, 0], "center": [0, 0, 0], "normal": [0, 0, -1]}
    )
    assert cw.length_d - 10 == pytest.approx(2 * math.pi * 10 * 0.75, rel=1e-12)


def test_helix_rises_uniformly():
    p = path_of({"type": "line", "to": [10, 0, 0]}, {"type": "arc", "to": [10, 0, 6], "center": [0, 0, 0], "turns": 1})
    assert p.length_d - 10 == pytest.approx(math.hypot(2 * math.pi * 10, 6), rel=1e-12)
    half = p.position(10 + 0.5 * (p.length_d - 10))
    assert np.allclose(half, [-10, 0, 3], atol=1e-9)


def test_approach_line_only_before_a_first_nurbs():
    nurbs = {"type": "nurbs", "degree": 2, "points": [[10, 0, 0], [20, 10, 0], [30, 0, 0]]}
    p = path_of(nurbs)
    assert p.move_index(1.0) == APPROACH and p.move_index(p.length_d) == 0
    assert np.allclose(p.position(0), 0) and np.allclose(p.position(10.0), [10, 0, 0])
    assert np.allclose(p.position(p.length_d), [30, 0, 0])
    p = path_of({"type": "dwell", "seconds": 1}, nurbs)  # a leading dwell does not count as a move
    assert p.move_index(1.0) == APPROACH and p.dwells == ((0.0, 1.0),)
    err = refused({"type": "line", "to": [1, 0, 0]}, nurbs)
    assert err.where == "moves[1].points[0]" and "9 mm" in err.reason


def test_a_first_line_to_the_start_is_done_already():
    """The same circle job run twice: the machine stands where its first line goes, so that line
    is left out (it used to refuse the job, and abort it on the machine, as a zero-length line)."""
    here = Pose(np.array([10.0, 0.0, 0.0]))
    line, circle = {"type": "line", "to": [10, 0, 0.0005]}, {"type": "arc", "to": [10, 0, 0], "center": [0, 0, 0]}
    circle["turns"] = 1
    p = path_of(line, circle, start=here)
    assert p.length_d == pytest.approx(2 * math.pi * 10, rel=1e-12)
    assert p.move_index(0.0) == 1 and p.move_index(p.length_d) == 1  # the moves keep their indices
    assert path_of({"type": "dwell", "seconds": 1}, line, circle, start=here).length_d == p.length_d
    # Only the first: a later line that goes nowhere is the document's own mistake.
    err = refused(line, {"type": "line", "to": [10, 0, 0]}, circle, start=here)
    assert err.where == "moves[1].to" and "zero-length" in err.reason
    # A first line that turns the tool where it stands is no done move: it is refused as before.
    tilted = Pose(here.xyz, axis=np.array([0.0, 0.0, 1.0]))
    err = refused(line | {"axis": [0, 1, 1]}, circle, start=tilted)
    assert err.where == "moves[0].to" and "zero-length" in err.reason
    assert path_of(line | {"axis": [0, 0, 1]}, circle, start=tilted).length_d == p.length_d
    err = refused(line, start=here)
    assert err.where == "moves" and "a first line to its start" in err.reason


@pytest.mark.parametrize(
    "moves,where,words",
    [
        ([{"type": "line", "to": [5, 0, 0]}, {"type": "line", "to": [5, 0, 0.0005]}], "moves[1].to", "zero-length"),
        (
            [{"type": "arc", "to": [10, 0, 0], "center": [5, 0, 0], "normal": [0, 0, 0]}],
            "moves[0].normal",
            "zero vector",
        ),
        ([{"type": "arc", "to": [10.5, 0, 0], "center": [5, 0, 0]}], "moves[0].center", "not equidistant"),
        ([{"type": "arc", "to": [10, 0, 0], "center": [5, 0, 1]}], "moves[0].center", "off the arc's plane"),
        ([{"type": "arc", "to": [0, 0, 0], "center": [0, 0, 0]}], "moves[0].center", "coincides"),
        ([{"type": "arc", "to": [0, 0, 0], "center": [5, 0, 0]}], "moves[0].to", "turns: 1"),
        ([{"type": "nurbs", "degree": 2, "points": [[0, 0, 0]] * 3}], "moves[0].points", "zero-length curve"),
        ([{"type": "dwell", "seconds": 1}], "moves", "only dwells"),
        (
            [
                {"type": "line", "to": [1, 0, 0], "axis": [0, 0, 1]},
                {"type": "line", "to": [2, 0, 0], "axis": [0, 0, -1]},
            ],
            "moves[1].axis",
            "half round",
        ),
    ],
)
def test_geometry_errors_name_move_and_field(moves, where, words):
    err = refused(*moves)
    assert err.where == where and words in err.reason, str(err)
    assert str(err) == f"{err.where}: {err.reason}"


def test_planar_errors_and_every_problem_listed():
    err = refused(
        {"type": "line", "to": [1, 0, 2]},
        {"type": "arc", "to": [1, 0, 0], "center": [0, 0, 0], "normal": [0, 1, 0]},
        {"type": "line", "to": [1, 0, 0]},
        planar=True,
    )
    assert [w for w, _ in err.errors] == ["moves[0].to", "moves[1].normal", "moves[2].to"]


def test_structural_nurbs_errors_come_from_the_document():
    for move, where in [
        ({"type": "nurbs", "degree": 3, "points": [[0, 0, 0]] * 3}, "moves[0].points"),
        ({"type": "nurbs", "degree": 1, "points": [[0, 0, 0], [1, 0, 0]], "knots": [0, 0, 1]}, "moves[0].knots"),
        (
            {"type": "nurbs", "degree": 1, "points": [[0, 0, 0], [1, 0, 0], [2, 0, 0]], "knots": [0, 0, 1, 0.5, 1]},
            "moves[0].knots[3]",
        ),
        ({"type": "nurbs", "degree": 1, "points": [[0, 0, 0], [1, 0, 0]], "weights": [1, -1]}, "moves[0].weights[1]"),
    ]:
        with pytest.raises(JobError) as ei:
            job(move)
        assert ei.value.where == where


def zones_at(p, s):
    return [z for z in p.zones() if z.s_begin <= s <= z.s_end]


def test_zones_feed_curvature_corners_and_dwells():
    p = path_of(
        {"type": "line", "to": [100, 0, 0], "feed": 5000.0},  # capped by feed_max
        {"type": "arc", "to": [100, 300, 0], "center": [100, 150, 0]},  # tangent: flows through
        {"type": "line", "to": [0, 300, 0], "feed": 50.0},  # tangent again
        {"type": "dwell", "seconds": 0.25},
        {"type": "line", "to": [0, 200, 0]},  # a 90 degree corner
        feed=800.0,
    )
    zones = p.zones()
    assert zones[0] == SpeedZone(0.0, 100.0, 1000.0)
    arc_len = math.pi * 150
    v_arc = math.sqrt(3000.0 * 150)  # the centripetal cap; the jerk cap (40000 * 150^2)^(1/3) is higher
    assert zones[1] == pytest.approx(SpeedZone(100.0, 100.0 + arc_len, v_arc))
    corner = 100.0 + arc_len + 100.0
    assert [z for z in zones if z.s_begin == z.s_end] == [SpeedZone(corner, corner, 0.0)]
    assert p.dwells == ((corner, 0.25),)
    assert zones[-1] == pytest.approx(SpeedZone(corner, corner + 100.0, 800.0))
    # the zones cover the path without gaps
    spans = [z for z in zones if z.s_end > z.s_begin]
    assert spans[0].s_begin == 0.0 and spans[-1].s_end == pytest.approx(p.length_d)
    assert all(a.s_end == pytest.approx(b.s_begin) for a, b in zip(spans, spans[1:]))


def test_corner_cap_with_a_step_time():
    p = path_of({"type": "line", "to": [100, 0, 0]}, {"type": "line", "to": [200, 1, 0]}, feed=800.0, step_t=0.001)
    ang = math.atan2(1, 100)
    (pt,) = [z for z in p.zones() if z.s_begin == z.s_end]
    assert pt.v_max == pytest.approx(3000.0 * 0.001 / (2 * math.sin(ang / 2)))
    p = path_of({"type": "line", "to": [100, 0, 0]}, {"type": "line", "to": [200, 0.1, 0]})
    assert not [z for z in p.zones() if z.s_begin == z.s_end]  # 0.057 degrees: below the corner threshold


def test_tight_nurbs_gets_curvature_zones(test_data):
    _, pts, move = shared_curve(test_data, "linuxcnc_G6.2_Curva_Chitarra")
    p = path_of(dict(move, feed=1000.0), start=Pose(np.array(pts[0])))
    spans = [z for z in p.zones() if z.s_end > z.s_begin]
    assert min(z.v_max for z in spans) < 1000.0 and max(z.v_max for z in spans) == 1000.0
    rng = np.random.default_rng(2)
    for s in rng.uniform(0, p.length_d, 200):  # sampled curvature by finite differences stays within the caps
        h = 1e-3
        k = np.linalg.norm(p.position(s + h) - 2 * p.position(s) + p.position(s - h)) / h**2
        (z,) = [z for z in spans if z.s_begin <= s < z.s_end]
        assert z.v_max**2 * k <= 3000.0 * 1.1


def test_orientation_axis_great_circle_and_quaternion_slerp():
    start = Pose(np.zeros(3), axis=np.array([0.0, 0.0, 1.0]))
    p = path_of({"type": "line", "to": [10, 0, 0], "axis": [1, 0, 0]}, {"type": "line", "to": [20, 0, 0]}, start=start)
    assert np.allclose(p.pose(5.0).axis, [math.sqrt(0.5), 0, math.sqrt(0.5)])
    assert np.allclose(p.pose(15.0).axis, [1, 0, 0]) and p.pose(15.0).quat is None
    q90 = [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]
    p = path_of(
        {"type": "line", "to": [10, 0, 0], "orientation": q90}, start=Pose(np.zeros(3), quat=np.array([1.0, 0, 0, 0]))
    )
    assert np.allclose(p.pose(5.0).quat, [math.cos(math.pi / 8), 0, 0, math.sin(math.pi / 8)])
    # the short way round: -q is the same rotation
    p = path_of(
        {"type": "line", "to": [10, 0, 0], "orientation": [-x for x in q90]},
        start=Pose(np.zeros(3), quat=np.array([1.0, 0, 0, 0])),
    )
    assert abs(np.dot(p.pose(5.0).quat, [math.cos(math.pi / 8), 0, 0, math.sin(math.pi / 8)])) == pytest.approx(1.0)
    carried = Pose(np.zeros(3), axis=np.array([0.0, 1.0, 0.0]))
    pose = path_of({"type": "line", "to": [10, 0, 0]}, start=carried).pose(3.0)
    assert np.allclose(pose.xyz, [3, 0, 0]) and np.allclose(pose.axis, [0, 1, 0])


@pytest.mark.parametrize("orient", [None, "axis", "orientation"])
def test_poses_at_once_are_pose_at_each_s(orient):
    """The scan's poses at many s at once are `pose` at each, to the last bit: lines, arcs, a
    helix, a NURBS, the tool axis or quaternion along them, and s before and past the path."""
    moves = [
        {"type": "line", "to": [10, 0, 0]},
        {"type": "arc", "to": [20, 0, 0], "center": [15, 0, 0], "normal": [0, 0, -1]},
        {"type": "dwell", "seconds": 1},
        {"type": "arc", "to": [20, 0, 4], "center": [25, 0, 0], "turns": 1},
        {"type": "nurbs", "degree": 3, "points": [[20, 0, 4], [30, 5, 4], [35, -5, 0], [40, 0, 0]]},
        {"type": "line", "to": [40, 10, 0]},
    ]
    start = ORIGIN
    if orient == "axis":
        start = Pose(np.zeros(3), axis=np.array([0.0, 0.0, 1.0]))
        moves[1]["axis"], moves[4]["axis"] = [0.0, 0.6, 0.8], [0.6, 0.0, 0.8]
    elif orient == "orientation":
        start = Pose(np.zeros(3), quat=np.array([1.0, 0.0, 0.0, 0.0]))
        moves[0]["orientation"], moves[5]["orientation"] = [0.8, 0.6, 0.0, 0.0], [0.0, 0.0, 0.6, 0.8]
    p = path_of(*moves, start=start)
    ends = [x for _, b, e in p.move_bounds() for x in (b, e)]
    s = np.sort(np.concatenate([np.linspace(-1.0, p.length_d + 1.0, 2001), ends]))
    many = p.poses(s)
    for i, x in enumerate(s.tolist()):
        one = p.pose(x)
        for name in ("xyz", "axis", "quat"):
            a, b = getattr(one, name), getattr(many, name)
            assert (a is None) == (b is None)
            if a is not None:
                np.testing.assert_array_equal(b[i], a)


def test_move_index_and_polyline():
    p = path_of(
        {"type": "line", "to": [10, 0, 0]},
        {"type": "dwell", "seconds": 1},
        {"type": "arc", "to": [20, 0, 0], "center": [15, 0, 0], "normal": [0, 0, -1]},
    )
    assert [p.move_index(s) for s in (0.0, 5.0, 10.0, 12.0, p.length_d)] == [0, 0, 2, 2, 2]
    pts = p.polyline(40)
    assert 2 <= len(pts) <= 40 and pts.shape[1] == 3
    assert np.allclose(pts[0], 0) and np.allclose(pts[-1], [20, 0, 0])
    assert any(np.allclose(q, [10, 0, 0]) for q in pts)  # the corner is in the preview
    with pytest.raises(ValueError):
        p.polyline(1)
