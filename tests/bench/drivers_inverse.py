"""Microseconds per `Driver.inverse` call along a path, seeded by the previous step as in the worker.

Run: PYTHONPATH=. python tests/bench/drivers_inverse.py
Prints median and p99 per demo driver and of `forward` for the UR5; then, side by side on the same
poses (interleaved, so both see the same machine load): the closed forms' pruned branch search
against comparing all 8 branches (`prune = False`, the reference), and the UR5 closed form against
the damped least squares.
"""

from __future__ import annotations

import json
import math
import re
import time
from importlib import resources
from pathlib import Path

import numpy as np

from printserver.config import demo_printer, parse_printer
from printserver.drivers.registry import make_driver

STEPS = 3000
ROBOTS_JSON = Path(__file__).resolve().parents[1] / "data" / "machines" / "robots.json"


def path_joints(home: np.ndarray) -> np.ndarray:
    """A smooth joint-space sweep from home (about 0.01 deg or 0.01 mm per step)."""
    t = np.arange(STEPS)[:, None] * 1e-3
    return home + 10.0 * np.sin(2.0 * np.pi * t * (1.0 + np.arange(len(home))) / 6.0)


def run(driver, poses, q0) -> np.ndarray:
    q = q0
    out = np.empty(len(poses))
    for i, pose in enumerate(poses):
        t0 = time.perf_counter()
        q = driver.inverse(pose, q)
        out[i] = time.perf_counter() - t0
    return out * 1e6


def time_forward(driver, qs) -> np.ndarray:
    out = np.empty(len(qs))
    for i, q in enumerate(qs):
        t0 = time.perf_counter()
        driver.forward(q)
        out[i] = time.perf_counter() - t0
    return out * 1e6


def row(label: str, us: np.ndarray) -> None:
    print(f"{label:<22}{np.median(us):>12.1f}{np.percentile(us, 99):>10.1f}")


def side_by_side(label_a: str, a, label_b: str, b, home: np.ndarray) -> None:
    qs = path_joints(home)
    poses = [a.forward(q) for q in qs]
    a_us, b_us = [], []
    for _ in range(3):
        a_us.append(run(a, poses, qs[0]))
        b_us.append(run(b, poses, qs[0]))
    a_us, b_us = np.concatenate(a_us), np.concatenate(b_us)
    row(label_a, a_us)
    row(label_b, b_us)
    print(f"{'':<4}{label_b} / {label_a}, median: {np.median(b_us) / np.median(a_us):.2f}")


def puma():
    """The ur5 demo printer with the PUMA 560's DH table from robots.json (m, rad -> mm, deg)."""
    rec = next(r for r in json.loads(ROBOTS_JSON.read_text())["robots"] if r["name"].startswith("Unimation PUMA"))
    rows = ", ".join(
        f"[{j['a'] * 1000.0!r}, {j['d'] * 1000.0!r}, {math.degrees(j['alpha'])!r}, {math.degrees(j['offset'])!r}]"
        for j in rec["joints"]
    )
    toml = resources.files("printserver").joinpath("demo_printers", "ur5.toml").read_text()
    return parse_printer(re.sub(r"\[driver\]\n.*?(?=\n\[)", f"[driver]\ndh = [{rows}]\n", toml, flags=re.S))


def main() -> None:
    print(f"{'driver':<22}{'median us':>12}{'p99 us':>10}")
    for name in ("cartesian", "two-link", "xyzac", "ur5"):
        cfg = demo_printer(name)
        d = make_driver(cfg)
        qs = path_joints(np.array(cfg.printer.home))
        row(name, run(d, [d.forward(q) for q in qs], qs[0]))
    cfg = demo_printer("ur5")
    ur5_home = np.array(cfg.printer.home)
    row("ur5 forward", time_forward(make_driver(cfg), path_joints(ur5_home)))

    pruned, full = make_driver(cfg), make_driver(cfg)
    full.prune = False
    side_by_side("ur5 pruned", pruned, "ur5 all 8", full, ur5_home)
    pcfg = puma()
    pruned, full = make_driver(pcfg), make_driver(pcfg)
    full.prune = False
    side_by_side("puma pruned", pruned, "puma all 8", full, np.array([10.0, 30.0, -60.0, 20.0, 40.0, 10.0]))
    analytic, numeric = make_driver(cfg), make_driver(cfg)
    numeric.solver = "dls"
    side_by_side("ur5 ur", analytic, "ur5 dls", numeric, ur5_home)


if __name__ == "__main__":
    main()
