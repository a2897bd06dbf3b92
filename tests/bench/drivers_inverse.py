"""Microseconds per `Driver.inverse` call along a path, seeded by the previous step as in the worker.

Run: PYTHONPATH=. python tests/bench/drivers_inverse.py
Prints median and p99 per demo driver, and the UR5 closed form against the damped least squares
on the same poses (side by side).
"""

from __future__ import annotations

import time

import numpy as np

from drivers.registry import make_driver
from printserver.config import demo_printer

STEPS = 3000


def path_poses(driver, home: np.ndarray) -> list:
    """Poses of a smooth joint-space sweep from home (about 0.01 deg or 0.01 mm per step)."""
    t = np.arange(STEPS)[:, None] * 1e-3
    qs = home + 10.0 * np.sin(2.0 * np.pi * t * (1.0 + np.arange(len(home))) / 6.0)
    return [driver.forward(q) for q in qs], qs


def run(driver, poses, q0) -> np.ndarray:
    q = q0
    out = np.empty(len(poses))
    for i, pose in enumerate(poses):
        t0 = time.perf_counter()
        q = driver.inverse(pose, q)
        out[i] = time.perf_counter() - t0
    return out * 1e6


def main() -> None:
    print(f"{'driver':<14}{'median us':>12}{'p99 us':>10}")
    for name in ("cartesian", "two-link", "xyzac", "ur5"):
        cfg = demo_printer(name)
        d = make_driver(cfg)
        poses, qs = path_poses(d, np.array(cfg.printer.home))
        us = run(d, poses, qs[0])
        print(f"{name:<14}{np.median(us):>12.1f}{np.percentile(us, 99):>10.1f}")
    cfg = demo_printer("ur5")
    analytic, numeric = make_driver(cfg), make_driver(cfg)
    numeric.solver = "dls"
    poses, qs = path_poses(analytic, np.array(cfg.printer.home))
    a_us, n_us = [], []
    for _ in range(3):  # interleaved so both see the same machine load
        a_us.append(run(analytic, poses, qs[0]))
        n_us.append(run(numeric, poses, qs[0]))
    a_us, n_us = np.concatenate(a_us), np.concatenate(n_us)
    print(f"{'ur5 ur':<14}{np.median(a_us):>12.1f}{np.percentile(a_us, 99):>10.1f}")
    print(f"{'ur5 dls':<14}{np.median(n_us):>12.1f}{np.percentile(n_us, 99):>10.1f}")
    print(f"dls / closed form, median: {np.median(n_us) / np.median(a_us):.2f}")


if __name__ == "__main__":
    main()
