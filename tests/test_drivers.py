"""Mechanism drivers: round trips, branch continuity, reference kinematics, registry."""

from __future__ import annotations

import json
import math
import re
import sys
import textwrap

import numpy as np
import pytest

from drivers.base import Driver, UnreachableError
from drivers.registry import driver_class, driver_kinds, make_driver
from printserver.config import DEMO_PRINTERS, ConfigError, demo_printer, parse_printer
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
    two_joints = demo_text("cartesian").split("[[joints]]\nname = \"z\"")[0]
    with pytest.raises(ConfigError, match="needs 3 \\[\\[joints\\]\\], got 2"):
        make_driver(parse_printer(two_joints.replace("home = [0.0, 0.0, 0.0]", "home = [0.0, 0.0]")))
