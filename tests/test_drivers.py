"""Mechanism drivers: round trips, branch continuity, reference kinematics, registry."""

from __future__ import annotations

import json
import math
import re
import sys
import textwrap

import numpy as np
import pytest

from printserver.config import DEMO_PRINTERS, ConfigError, demo_printer, parse_printer
from printserver.drivers.base import Driver, UnreachableError
from printserver.drivers.dh_robot import matrix_to_quat, quat_to_matrix
from printserver.drivers.registry import driver_class, driver_kinds, make_driver
from printserver.motion.pose import Pose


def demo_text(name: str) -> str:
    from importlib import resources

    return resources.files("printserver").joinpath("demo_printers", f"{name}.toml").read_text()


def with_driver_table(name: str, table: str) -> str:
    """The demo printer `name` with its [driver] table replaced by `table` (TOML lines)."""
    text = demo_text(name)
    if "[driver]" in text:
        text = re.sub(r"\[driver\]\n.*?(?=\n\[)", "[driver]\n" + table + "\n", text, flags=re.S)
    else:
        text = text.replace("[cartesian]", "[driver]\n" + table + "\n\n[cartesian]", 1)
    return text


def printer(name: str, table: str | None = None):
    return demo_printer(name) if table is None else parse_printer(with_driver_table(name, table))


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


# --- cartesian -----------------------------------------------------------------------------------


def test_cartesian_round_trip():
    d = make_driver(demo_printer("cartesian"))
    assert d.joint_names == ("x", "y", "z") and d.revolute == (False, False, False)
    r = rng(1)
    for _ in range(100):
        q = r.uniform(-250, 250, 3)
        pose = d.forward(q)
        np.testing.assert_allclose(pose.xyz, q)
        np.testing.assert_allclose(d.inverse(pose, q + 1.0), q)
    with pytest.raises(UnreachableError, match="not finite"):
        d.inverse(Pose(np.array([0.0, math.nan, 0.0])), np.zeros(3))


# --- two-link ------------------------------------------------------------------------------------


def test_two_link_home_tip():
    d = make_driver(demo_printer("two-link"))
    assert d.planar and d.revolute == (True, True)
    np.testing.assert_allclose(d.forward([0.0, 90.0]).xyz, [300.0, 300.0, 0.0], atol=1e-12)


def test_two_link_round_trip_keeps_seed_branch():
    d = make_driver(demo_printer("two-link"))
    r = rng(2)
    for _ in range(500):
        q = np.array([r.uniform(-180, 90), r.choice([-1, 1]) * r.uniform(2, 170)])
        pose = d.forward(q)
        np.testing.assert_allclose(d.inverse(pose, q + r.normal(0, 0.5, 2)), q, atol=1e-9)
        # a seed a whole turn away gets the solution on its own turn
        np.testing.assert_allclose(d.inverse(pose, q + [360.0, 0.0]), q + [360.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_two_link_elbow_kept_across_stretched_pose(side):
    d = make_driver(demo_printer("two-link"))
    # out to the boundary (r = 600, j2 = 0), along it, and back in, 1 mm per step
    path = [(x, 0.0) for x in np.arange(300.0, 600.0, 1.0)] + [(600.0, 0.0)] * 3
    path += [(600.0 * math.cos(math.radians(t)), 600.0 * math.sin(math.radians(t))) for t in np.arange(0, 20, 0.1)]
    path += [(x * math.cos(math.radians(20)), x * math.sin(math.radians(20))) for x in np.arange(600.0, 300.0, -1.0)]
    q = d.inverse(Pose(np.array([300.0, 0.0, 0.0])), np.array([0.0, side * 90.0]))
    for x, y in path:
        new = d.inverse(Pose(np.array([x, y, 0.0])), q)
        assert np.abs(new - q).max() < 10.0, (x, y, q, new)  # the stretched pose is a singularity
        assert new[1] * side >= 0.0
        q = new
    assert q[1] * side > 100.0  # back inside, on the side it started


def test_two_link_unreachable():
    d = make_driver(demo_printer("two-link"))
    with pytest.raises(UnreachableError, match=r"out of reach.*700\.0000 mm.*0\.0000 to 600\.0000"):
        d.inverse(Pose(np.array([700.0, 0.0, 0.0])), np.array([0.0, 90.0]))
    with pytest.raises(UnreachableError, match="plane"):
        d.inverse(Pose(np.array([300.0, 300.0, 0.1])), np.array([0.0, 90.0]))
    short = make_driver(printer("two-link", "links = [300.0, 200.0]"))
    with pytest.raises(UnreachableError, match="reaches 100.0000 to 500.0000"):
        short.inverse(Pose(np.array([50.0, 0.0, 0.0])), np.array([0.0, 90.0]))


def test_driver_config_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"\[driver\] links: is required"):
        make_driver(printer("two-link", ""))
    with pytest.raises(ConfigError, match=r"\[driver\] links: .*positive"):
        make_driver(printer("two-link", "links = [300.0, -1.0]"))
    with pytest.raises(ConfigError, match=r"\[driver\] lnks: unknown key"):
        make_driver(printer("two-link", "links = [300.0, 300.0]\nlnks = 1"))
    with pytest.raises(ConfigError, match=r"\[driver\] y_offset: must be a finite number"):
        make_driver(printer("xyzac", 'y_offset = "a lot"'))
    with pytest.raises(ConfigError, match=r"\[driver\] dh: needs 6 rows"):
        make_driver(printer("ur5", "dh = [[0.0, 1.0, 0.0, 0.0]]"))
    with pytest.raises(ConfigError, match=r"\[driver\] dh: row 1 must be a list of 4"):
        make_driver(printer("ur5", "dh = [[0.0, 1.0, 0.0, 0.0], [1.0]]"))
    two_joints = demo_text("cartesian").split('[[joints]]\nname = "z"')[0]
    with pytest.raises(ConfigError, match="needs 3 \\[\\[joints\\]\\], got 2"):
        make_driver(parse_printer(two_joints.replace("home = [0.0, 0.0, 0.0]", "home = [0.0, 0.0]")))


# --- xyzac ---------------------------------------------------------------------------------------


def trt_formulas(test_data):
    return json.loads((test_data / "machines" / "xyzac-trt.json").read_text())


def eval_trt(expr: str, names: dict[str, float]) -> float:
    """Evaluate one of LinuxCNC's trtfuncs.c expressions as written in xyzac-trt.json."""
    return eval(expr, {"__builtins__": {}, "sin": math.sin, "cos": math.cos}, names)  # noqa: S307


XYZAC_OFFSETS = {
    "zero": "",
    "linuxcnc": "y_offset = 20.0\nz_offset = 10.0",
    "all": "y_offset = 20.0\nz_offset = 10.0\nx_rot_point = 5.0\ny_rot_point = -7.5\nz_rot_point = 12.0\ntool_offset = 15.0",
}


@pytest.mark.parametrize("offsets", sorted(XYZAC_OFFSETS))
def test_xyzac_matches_linuxcnc_trt(test_data, offsets):
    trt = trt_formulas(test_data)
    assert trt["kinematic_offsets"]["conventional_directions"] is False
    d = make_driver(printer("xyzac", XYZAC_OFFSETS[offsets]))
    consts = {
        "con": -1.0,
        "dy": d.y_offset_d,
        "dz": d.z_offset_d + d.tool_offset_d,
        "xr": d.x_rot_point_d,
        "yr": d.y_rot_point_d,
        "zr": d.z_rot_point_d,
    }
    fwd, inv = trt["forward_kinematics_trtfuncs_c"], trt["inverse_kinematics_trtfuncs_c"]
    r = rng(3)
    for _ in range(200):
        q = np.concatenate([r.uniform(-150, 150, 3), [r.uniform(-145, 145), r.uniform(-720, 720)]])
        names = dict(consts, Jx=q[0], Jy=q[1], Jz=q[2], a=math.radians(q[3]), c=math.radians(q[4]))
        pose = d.forward(q)
        np.testing.assert_allclose(pose.xyz, [eval_trt(fwd[k], names) for k in "xyz"], atol=1e-9)
        names.update(x=pose.xyz[0], y=pose.xyz[1], z=pose.xyz[2])
        expect_joints = [eval_trt(inv[k], names) for k in ("Jx", "Jy", "Jz")]
        got = d.inverse(pose, q + r.normal(0, 0.5, 5))
        np.testing.assert_allclose(got[:3], expect_joints, atol=1e-9)
        np.testing.assert_allclose(got, q, atol=1e-9)


def test_xyzac_shared_axis_convention():
    d = make_driver(demo_printer("xyzac"))
    assert d.orientation == "axis" and d.revolute == (False, False, False, True, True)
    r = rng(4)
    for _ in range(100):
        q = np.concatenate([r.uniform(-150, 150, 3), r.uniform(-145, 145, 1), r.uniform(-400, 400, 1)])
        a, c = np.radians(q[3:])
        pose = d.forward(q)
        np.testing.assert_allclose(
            pose.axis, [math.sin(a) * math.sin(c), math.sin(a) * math.cos(c), math.cos(a)], atol=1e-12
        )
        # zero offsets: machine = Rx(A) Rz(C) workpiece
        rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
        rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
        np.testing.assert_allclose(rx @ rz @ pose.xyz, q[:3], atol=1e-9)
        np.testing.assert_allclose(rx @ rz @ pose.axis, [0, 0, 1], atol=1e-12)


def test_xyzac_c_unwraps_around_z_axis():
    d = make_driver(demo_printer("xyzac"))
    q = np.array([0.0, 0.0, 0.0, 30.0, 0.0])
    cs = []
    for t in np.arange(0.0, 3.0 * 360.0 + 0.5, 0.5):  # the tool axis circles z three times
        axis = np.array(
            [
                math.sin(math.radians(30)) * math.sin(math.radians(t)),
                math.sin(math.radians(30)) * math.cos(math.radians(t)),
                math.cos(math.radians(30)),
            ]
        )
        new = d.inverse(Pose(np.array([10.0, 20.0, 5.0]), axis=axis), q)
        assert abs(new[4] - q[4]) < 0.5 + 1e-9 and abs(new[3] - 30.0) < 1e-9
        q = new
        cs.append(q[4])
    assert np.all(np.diff(cs) > 0)
    assert cs[-1] == pytest.approx(1080.0, abs=1e-9)
    # the other way round, from there, back down to 0 and past it
    for t in np.arange(1080.0, -360.5, -0.5):
        axis = np.array([0.5 * math.sin(math.radians(t)), 0.5 * math.cos(math.radians(t)), math.cos(math.radians(30))])
        new = d.inverse(Pose(np.zeros(3), axis=axis), q)
        assert abs(new[4] - q[4]) < 0.5 + 1e-9
        q = new
    assert q[4] == pytest.approx(-360.0, abs=1e-9)


def test_xyzac_singularity_and_branches():
    d = make_driver(demo_printer("xyzac"))
    seed = np.array([0.0, 0.0, 0.0, 0.0, 77.0])
    q = d.inverse(Pose(np.zeros(3), axis=np.array([0.0, 0.0, 1.0])), seed)
    assert q[3] == 0.0 and q[4] == 77.0
    # the axis sweeps through z in the plane of C = 77: A changes sign, C stays (no 180 flip)
    q = np.array([0.0, 0.0, 0.0, 10.0, 77.0])
    c = math.radians(77.0)
    for a_d in np.arange(10.0, -10.01, -0.25):
        a = math.radians(a_d)
        new = d.inverse(
            Pose(np.zeros(3), axis=np.array([math.sin(a) * math.sin(c), math.sin(a) * math.cos(c), math.cos(a)])), q
        )
        assert abs(new[3] - q[3]) < 0.26 and abs(new[4] - 77.0) < 1e-9
        q = new
    assert q[3] == pytest.approx(-10.0, abs=1e-9)
    # the negative-A branch of an axis is A -> -A, C -> C + 180 (nearest the seed's turn)
    axis = d.forward([0, 0, 0, 40.0, 30.0]).axis
    np.testing.assert_allclose(
        d.inverse(Pose(np.zeros(3), axis=axis), np.array([0, 0, 0, -35.0, 200.0]))[3:], [-40.0, 210.0]
    )
    # a pose without an axis keeps the seed's A and C
    seed = np.array([1.0, 2.0, 3.0, 20.0, 400.0])
    q = d.inverse(Pose(np.array([5.0, 6.0, 7.0])), seed)
    np.testing.assert_allclose(q[3:], [20.0, 400.0])
    np.testing.assert_allclose(d.forward(q).xyz, [5.0, 6.0, 7.0], atol=1e-12)


@pytest.mark.parametrize("offsets", sorted(XYZAC_OFFSETS))
def test_xyzac_compiled_inverse_is_the_interpreted_one(offsets):
    """The compiled pose path and the interpreted one (`_checked_inverse`, which lists, ints and
    poses near the axis's singularity take) give the same joints to the bit: on both branches,
    unwrapped C, at the singularity and a hair off it, on either side of the hypot threshold."""
    from printserver.drivers.xyzac import SINGULAR_SIN_A

    d = make_driver(printer("xyzac", XYZAC_OFFSETS[offsets]))
    r = rng(9)
    axes = [d.forward([0, 0, 0, a, c]).axis for a, c in r.uniform([-140.0, -720.0], [140.0, 720.0], (200, 2))]
    axes.append(np.array([0.0, 0.0, 1.0]))
    for rho in (0.5, 1.0 - 1e-16, 1.0, 1.0 + 1e-16, 2.0):  # times SINGULAR_SIN_A, about the threshold
        axes.append(np.array([rho * SINGULAR_SIN_A, 0.0, 1.0]))
    for axis in axes:
        pose = Pose(r.uniform(-200.0, 200.0, 3), axis=axis)
        seed = np.concatenate([r.uniform(-50.0, 50.0, 3), r.uniform(-400.0, 400.0, 2)])
        got = d.inverse(pose, seed)
        assert type(got) is np.ndarray and got.dtype == np.float64
        np.testing.assert_array_equal(got, d._checked_inverse(pose, seed))
        np.testing.assert_array_equal(got, d.inverse(Pose(pose.xyz.tolist(), axis=axis.tolist()), seed.tolist()))
    # a C seed that is not finite cannot be unwrapped to: refused as the interpreted code refuses it
    with pytest.raises(ValueError, match="NaN"):
        d.inverse(Pose(np.zeros(3), axis=axes[0]), np.array([0.0, 0.0, 0.0, 10.0, math.nan]))


def test_xyzac_a_limits_pick_the_branch():
    # LinuxCNC's sim machine: A in [-100, 50]
    text = with_driver_table("xyzac", "y_offset = 20.0\nz_offset = 10.0").replace(
        "lower = -145.0\nupper = 145.0", "lower = -100.0\nupper = 50.0"
    )
    d = make_driver(parse_printer(text))
    axis = d.forward([0, 0, 0, -80.0, 30.0]).axis
    # the seed is on the positive branch, but +80 is beyond the upper limit of 50
    q = d.inverse(Pose(np.zeros(3), axis=axis), np.array([0, 0, 0, 10.0, 200.0]))
    np.testing.assert_allclose(q[3:], [-80.0, 30.0], atol=1e-9)
    # A = +-120 is beyond both limits: the machine cannot point that axis
    axis = d.forward([0, 0, 0, 120.0, 0.0]).axis
    with pytest.raises(UnreachableError, match=r"cannot point.*A = \+-120\.0000 deg.*joint a.*\[-100\.0, 50\.0\]"):
        d.inverse(Pose(np.zeros(3), axis=axis), np.zeros(5))
    with pytest.raises(UnreachableError, match="non-zero"):
        d.inverse(Pose(np.zeros(3), axis=np.zeros(3)), np.zeros(5))


# --- chains of poses (the feed plan's scan) --------------------------------------------------------


def _chain(d: Driver, poses: list[Pose], seed: np.ndarray) -> np.ndarray:
    out, q = [], seed
    for pose in poses:
        try:
            q = np.asarray(d.inverse(pose, q), dtype=float)
        except UnreachableError:
            break
        out.append(q)
    return np.array(out).reshape(len(out), len(seed))


def _stacked(poses: list[Pose]) -> Pose:
    def rows(name: str) -> np.ndarray | None:
        v = [getattr(p, name) for p in poses]
        return None if v[0] is None else np.array(v)

    return Pose(rows("xyz"), axis=rows("axis"), quat=rows("quat"))


@pytest.mark.parametrize("name", [*DEMO_PRINTERS, "Unimation PUMA 560"])
def test_inverse_many_is_the_chain_of_inverse(test_data, name):
    """Each pose seeded by the solution before it, exactly as pose by pose, up to the first pose
    without one; on xyzac through the vertical tool axis (A changes sign, C is undetermined) and
    round the z axis more than once (C unwraps); the PUMA for the spherical wrist's closed form."""
    p = printer("ur5", robot_table(test_data, name)[0]) if "PUMA" in name else demo_printer(name)
    d = make_driver(p)
    seed = np.array(p.printer.home, dtype=float)
    r = rng(7)
    steps = r.normal(0.0, 0.4, (400, len(seed)))
    if name == "xyzac":
        seed[3] = 6.0
        steps[:, 3] = -0.05  # A from 6 down to -14 degrees
        steps[:, 4] = 3.0  # C three turns and more
    if name == "two-link":
        seed = np.array([20.0, 60.0])
    walk = seed + np.cumsum(steps, axis=0)
    poses = [d.forward(q) for q in walk]
    got = d.inverse_many(_stacked(poses), seed)
    np.testing.assert_array_equal(got, _chain(d, poses, seed))
    assert got.shape == (400, len(seed))
    broken = [*poses[:250], Pose(np.array([0.0, math.nan, 0.0]), axis=poses[0].axis, quat=poses[0].quat), *poses[251:]]
    got = d.inverse_many(_stacked(broken), seed)
    assert got.shape == (250, len(seed))
    np.testing.assert_array_equal(got, _chain(d, broken, seed))
    if name == "xyzac":
        # an axis the machine cannot point (A = +-160 is beyond both limits), and no axis at all
        away = [*poses[:100], Pose(poses[100].xyz, axis=d.forward([0, 0, 0, 160.0, 0.0]).axis), *poses[101:]]
        assert d.inverse_many(_stacked(away), seed).shape == (100, 5)
        bare = [Pose(pose.xyz) for pose in poses]
        np.testing.assert_array_equal(d.inverse_many(_stacked(bare), seed), _chain(d, bare, seed))


# --- registry ------------------------------------------------------------------------------------


def test_registry_builtins():
    assert {"cartesian", "two-link", "xyzac", "dh-robot"} <= set(driver_kinds())
    for name in DEMO_PRINTERS:
        cfg = demo_printer(name)
        d = make_driver(cfg)
        assert isinstance(d, Driver) and d.kind == cfg.printer.driver
        assert type(d) is driver_class(cfg.printer.driver)
        assert d.joint_names == tuple(j.name for j in cfg.joints)
        assert len(d.revolute) == len(d.joint_names)
    with pytest.raises(ConfigError, match=r"unknown driver kind 'delta'.*cartesian.*dh-robot.*two-link.*xyzac"):
        driver_class("delta")
    cfg = parse_printer(demo_text("cartesian").replace('driver = "cartesian"', 'driver = "corexy"'))
    with pytest.raises(ConfigError, match="unknown driver kind 'corexy'"):
        make_driver(cfg)


PLUGIN = '''
import numpy as np
from printserver.drivers.base import Driver, UnreachableError
from printserver.drivers.dh_robot import matrix_to_quat, quat_to_matrix
from printserver.motion.pose import Pose


class PolarDriver(Driver):
    """Radius r (mm) and angle t (deg) in the xy plane."""
    kind = "polar"
    planar = True

    def __init__(self, printer):
        super().__init__(printer)
        self._finish_config(2, (False, True))

    def forward(self, q):
        r, t = self._joints(q)
        return Pose(np.array([r * np.cos(np.radians(t)), r * np.sin(np.radians(t)), 0.0]))

    def inverse(self, pose, seed):
        x, y, _ = self._position(pose)
        return np.array([np.hypot(x, y), np.degrees(np.arctan2(y, x))])


class NotADriver:
    kind = "bogus"
'''


def test_registry_entry_point_discovery(tmp_path, monkeypatch):
    (tmp_path / "polar_plugin.py").write_text(textwrap.dedent(PLUGIN))
    dist = tmp_path / "polar_plugin-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: polar-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(
        "[partprinter.drivers]\npolar = polar_plugin:PolarDriver\nbogus = polar_plugin:NotADriver\n"
        "cartesian = polar_plugin:PolarDriver\nmissing = polar_plugin:Nothing\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    assert {"polar", "bogus", "missing", "cartesian"} <= set(driver_kinds())
    text = with_driver_table("two-link", "").replace('driver = "two-link"', 'driver = "polar"')
    d = make_driver(parse_printer(text))
    assert type(d).__name__ == "PolarDriver" and d.joint_names == ("j1", "j2")
    np.testing.assert_allclose(d.forward([300.0, 90.0]).xyz, [0.0, 300.0, 0.0], atol=1e-12)
    assert driver_class("cartesian").__module__ == "printserver.drivers.cartesian"  # a plugin cannot replace a built-in
    with pytest.raises(ConfigError, match="'bogus'.*not a Driver subclass"):
        driver_class("bogus")
    with pytest.raises(ConfigError, match="'missing'.*cannot be loaded"):
        driver_class("missing")
    monkeypatch.delitem(sys.modules, "polar_plugin", raising=False)


# --- dh-robot ------------------------------------------------------------------------------------


def robot_table(test_data, name: str) -> tuple[str, dict]:
    """The [driver] dh line (mm, deg) of a robot in robots.json (m, rad), and its record."""
    robots = json.loads((test_data / "machines" / "robots.json").read_text())["robots"]
    rec = next(r for r in robots if r["name"].startswith(name))
    rows = ", ".join(
        f"[{j['a'] * 1000.0!r}, {j['d'] * 1000.0!r}, {math.degrees(j['alpha'])!r}, {math.degrees(j['offset'])!r}]"
        for j in rec["joints"]
    )
    return f"dh = [{rows}]", rec


def robot(test_data, name: str):
    table, rec = robot_table(test_data, name)
    return make_driver(printer("ur5", table)), rec


ROBOTS = {"Unimation PUMA 560": "spherical-wrist", "Universal Robots UR5": "ur", "Universal Robots UR10": "ur"}


def rot_err_r(r1: np.ndarray, r2: np.ndarray) -> float:
    """The angle between two rotations (well conditioned at small angles, unlike acos of the trace)."""
    return float(np.linalg.norm(r1.T @ r2 - np.eye(3))) / math.sqrt(2.0)


def sigma_min(d, q: np.ndarray) -> float:
    """Smallest singular value of the numerical Jacobian (mm/rad; rotation scaled by 300 mm)."""
    t0 = d.flange(q)
    cols = []
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = 1e-4
        t1 = d.flange(q + dq)
        w = t1[:3, :3] @ t0[:3, :3].T
        rv = 0.5 * np.array([w[2, 1] - w[1, 2], w[0, 2] - w[2, 0], w[1, 0] - w[0, 1]])
        cols.append(np.concatenate([t1[:3, 3] - t0[:3, 3], 300.0 * rv]) / math.radians(1e-4))
    return float(np.linalg.svd(np.array(cols).T, compute_uv=False)[-1])


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_dh_forward_matches_robots_json(test_data, name):
    d, rec = robot(test_data, name)
    assert d.solver == ROBOTS[name] and d.orientation == "quat"
    for sample in rec["reference_fk_by_us"]["samples"]:
        t_ref = np.array(sample["T_0_6"])
        t = d.flange(np.degrees(sample["q_rad"]))
        np.testing.assert_allclose(t[:3, :3], t_ref[:3, :3], atol=1e-8)
        np.testing.assert_allclose(t[:3, 3], t_ref[:3, 3] * 1000.0, atol=1e-6)
        pose = d.forward(np.degrees(sample["q_rad"]))
        np.testing.assert_allclose(quat_to_matrix(pose.quat), t_ref[:3, :3], atol=1e-8)
        assert pose.quat[0] >= 0.0


def dls_robot(test_data):
    """UR5 with a 5 mm a5: no closed form applies, so the damped least squares solves it."""
    table, _ = robot_table(test_data, "Universal Robots UR5")
    rows = json.loads(table.split("=", 1)[1])
    rows[4][0] = 5.0
    rows[5][3] = 30.0
    d = make_driver(printer("ur5", f"dh = {json.dumps(rows)}"))
    assert d.solver == "dls"
    return d


@pytest.mark.parametrize("name", sorted(ROBOTS) + ["dls"])
def test_dh_round_trip_on_seed_branch(test_data, name):
    d = dls_robot(test_data) if name == "dls" else robot(test_data, name)[0]
    r = rng(5)
    done = 0
    while done < (60 if name == "dls" else 300):
        q = r.uniform(-175.0, 175.0, 6)
        if sigma_min(d, q) < 20.0:  # away from singularities, where branches are well apart
            continue
        done += 1
        pose = d.forward(q)
        got = d.inverse(pose, q + r.normal(0.0, 0.5, 6))
        np.testing.assert_allclose(got, q, atol=1e-7)
        t = d.flange(got)
        assert np.linalg.norm(t[:3, 3] - pose.xyz) < 1e-8
        # a seed a turn away on one joint gets the solution on that turn
        shifted = q.copy()
        shifted[r.integers(6)] += 360.0
        np.testing.assert_allclose(d.inverse(pose, shifted), shifted, atol=1e-7)


@pytest.mark.parametrize("name", ["Universal Robots UR5", "Unimation PUMA 560", "dls"])
def test_dh_path_is_continuous(test_data, name):
    d = dls_robot(test_data) if name == "dls" else robot(test_data, name)[0]
    q = (
        np.array(demo_printer("ur5").printer.home)
        if "PUMA" not in name
        else np.array([10.0, 30.0, -60.0, 20.0, 40.0, 10.0])
    )
    start = d.forward(q)
    r0 = quat_to_matrix(start.quat)
    direction = np.array([0.6, 0.5, -0.6] if "PUMA" not in name else [-0.6, -0.5, 0.2])
    for k in range(1, 301):  # 1 mm steps of a 300 mm line, the tool turning 30 deg about x meanwhile
        a = math.radians(0.1 * k)
        rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
        pose = Pose(start.xyz + direction * k / np.linalg.norm(direction), quat=matrix_to_quat(r0 @ rx))
        new = d.inverse(pose, q)
        assert np.abs(new - q).max() < 1.0, (k, q, new)
        t = d.flange(new)
        assert np.linalg.norm(t[:3, 3] - pose.xyz) < 1e-8 and rot_err_r(t[:3, :3], quat_to_matrix(pose.quat)) < 1e-9
        q = new


def test_dh_pose_without_orientation_keeps_it(test_data):
    d = make_driver(demo_printer("ur5"))
    home = np.array(demo_printer("ur5").printer.home)
    t0 = d.flange(home)
    q = d.inverse(Pose(t0[:3, 3] + [20.0, -10.0, 5.0]), home)
    t = d.flange(q)
    np.testing.assert_allclose(t[:3, 3], t0[:3, 3] + [20.0, -10.0, 5.0], atol=1e-9)
    np.testing.assert_allclose(t[:3, :3], t0[:3, :3], atol=1e-12)


@pytest.mark.parametrize("name", sorted(ROBOTS) + ["dls"])
def test_dh_out_of_reach(test_data, name):
    d = dls_robot(test_data) if name == "dls" else robot(test_data, name)[0]
    seed = np.array([0.0, -90.0, 90.0, -90.0, -90.0, 0.0])
    with pytest.raises(UnreachableError, match=r"pose \(3000, 0, 500\).*out of the arm's reach"):
        d.inverse(Pose(np.array([3000.0, 0.0, 500.0]), quat=np.array([1.0, 0.0, 0.0, 0.0])), seed)
    with pytest.raises(UnreachableError, match="quat must be"):
        d.inverse(Pose(np.zeros(3), quat=np.zeros(4)), seed)


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_dh_closed_form_takes_any_vectors_alike(test_data, name):
    """The compiled pose path (float64 arrays) and the checked one (lists, ints, read-only views)
    give the same joints to the bit, and the same refusals: a seed or a position not finite."""
    d, _ = robot(test_data, name)
    r = rng(5)
    for _ in range(50):
        q = r.uniform(-120.0, 120.0, 6)
        pose = d.forward(q)
        seed = q + r.normal(0.0, 0.5, 6)
        want = d.inverse(pose, seed)
        frozen = [a.copy() for a in (pose.xyz, pose.quat, seed)]
        for a in frozen:
            a.flags.writeable = False
        for xyz, quat, s in ((pose.xyz.tolist(), pose.quat.tolist(), seed.tolist()), frozen):
            got = d.inverse(Pose(xyz, quat=quat), s)  # type: ignore[arg-type]
            assert type(got) is np.ndarray and got.dtype == np.float64
            np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="not a finite number"):
        d.inverse(pose, np.array([0.0, math.nan, 0.0, 0.0, 0.0, 0.0]))
    with pytest.raises(UnreachableError, match="not finite"):
        d.inverse(Pose(np.array([0.0, math.inf, 0.0]), quat=pose.quat), seed)
    with pytest.raises(ValueError, match="expected 6 joint values"):
        d.inverse(pose, np.zeros(5))


def test_ur5_demo_home(test_data):
    cfg = demo_printer("ur5")
    d = make_driver(cfg)
    assert d.solver == "ur"
    table, _ = robot_table(test_data, "Universal Robots UR5")
    np.testing.assert_allclose(d.a_d, [r[0] for r in json.loads(table.split("=", 1)[1])])
    home = np.array(cfg.printer.home)
    pose = d.forward(home)
    np.testing.assert_allclose(pose.xyz, [-486.9, -109.15, 431.859], atol=1e-9)
    np.testing.assert_allclose(quat_to_matrix(pose.quat)[:, 2], [0.0, 0.0, -1.0], atol=1e-12)  # tool down
    assert sigma_min(d, home) > 50.0
    np.testing.assert_allclose(d.inverse(pose, home), home, atol=1e-9)


@pytest.mark.parametrize("name", ["Universal Robots UR5", "Unimation PUMA 560"])
def test_dh_wrist_singularity_keeps_seed(test_data, name):
    d, _ = robot(test_data, name)
    kept = 5 if d.solver == "ur" else 3  # the joint that keeps the seed's value at theta5 = 0
    q = np.array([20.0, -70.0, 60.0, 30.0, 0.0, 40.0])
    pose = d.forward(q)
    seed = q.copy()
    seed[kept] += 7.0
    got = d.inverse(pose, seed)
    assert got[kept] == seed[kept]
    t = d.flange(got)
    assert np.linalg.norm(t[:3, 3] - pose.xyz) < 1e-9 and rot_err_r(t[:3, :3], quat_to_matrix(pose.quat)) < 1e-12
    if d.solver == "spherical-wrist":  # joints 4 and 6 share one axis: only their sum is set
        np.testing.assert_allclose(got[3] + got[5], q[3] + q[5], atol=1e-9)
        np.testing.assert_allclose(got[:3], q[:3], atol=1e-9)
    # UR: joint 6 is then parallel to joints 2-4, which absorb the kept value (a valid solution)


@pytest.mark.parametrize("name", ["Universal Robots UR5", "Universal Robots UR10", "Unimation PUMA 560"])
def test_dh_pruned_branch_search_equals_all_branches(test_data, name):
    """The pruned search (the default) returns exactly what comparing all 8 branches returns, also at
    and near the wrist and elbow singularities and for seeds nearer another branch than their own."""
    fast, _ = robot(test_data, name)
    full, _ = robot(test_data, name)
    full.prune = False
    r = rng(6)
    other_branch = 0
    for k in range(1500):
        q = r.uniform(-180.0, 180.0, 6)
        if k % 3 == 0:
            q[4] = r.choice([0.0, 1e-7, -1e-5, 180.0, 0.3])
        if k % 4 == 0:
            q[2] = r.choice([0.0, 1e-6, -1e-4, 0.5])
        seed = q + r.normal(0.0, r.choice([0.5, 30.0, 120.0]), 6)
        pose = fast.forward(q)
        try:
            want = full.inverse(pose, seed)
        except UnreachableError:
            with pytest.raises(UnreachableError):
                fast.inverse(pose, seed)
            continue
        got = fast.inverse(pose, seed)
        np.testing.assert_array_equal(got, want)
        other_branch += np.abs(want - q).max() > 1e-3
    assert other_branch > 100  # far seeds do pick other branches: the pruning was put to the test


def test_the_server_loads_no_compiled_kernels_for_its_printers_joint_units():
    """The server makes every printer's driver for its joints' units (the printer resource); the
    drivers' numba kernels (0.4 s and more to import, 140 MB of LLVM) load only on their first
    inverse or when the worker's machine asks: so the server process loads no numba."""
    import subprocess

    code = textwrap.dedent(
        """
        import sys
        from printserver.config import demo_printers
        from printserver.spooler import _joint_units
        units = [_joint_units(p) for p in demo_printers()]
        assert ("deg",) * 6 in units and ("mm", "mm", "mm", "deg", "deg") in units, units
        print("numba" in sys.modules)
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False"]
    # and a machine that steps loads them before its first step
    from printserver.worker.machine import Machine

    driver = Machine(demo_printer("ur5")).driver
    assert driver._arm is not None
