"""Benchmark: the corner blend's peak curvature against a tangent arc and a clothoid pair.

    PYTHONPATH=. python tests/bench/corner_blend.py [--tolerance MM]

For a corner between two long lines turning by each angle, with the blend's largest distance
from the lines at the tolerance: the peak curvature of the tangent arc (main's blend, curvature
jumping 0 -> 1/r at its ends), of a symmetric clothoid pair (curvature rising linearly to the
middle: the G2 blend of the `pyclothoids` kind, not a native move) and of our quintic (a NURBS
move of the converter, gcode.convert), and the speed each allows on the demo cartesian printer,
min(sqrt(accel / kappa), (jerk / kappa^2)^(1/3)), the caps the path planner puts on curves.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from scipy.special import fresnel

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from gcode import convert  # noqa: E402
from printserver.config import demo_printer  # noqa: E402


def _deviation(pts: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> float:
    """Largest distance of points to two rays from the origin (the corner): back along u1, on along u2."""
    a = np.clip(pts @ u1, None, 0.0)
    b = np.clip(pts @ u2, 0.0, None)
    return float(
        np.minimum(np.linalg.norm(pts - a[:, None] * u1, axis=1), np.linalg.norm(pts - b[:, None] * u2, axis=1)).max()
    )


def clothoid_peak(turn: float, tol: float) -> float:
    """Peak curvature of the symmetric clothoid pair turning `turn` whose deviation is tol."""
    half = 0.5 * turn
    # unit-length half: curvature k(s) = 2 half s, so theta(s) = half s^2 (Fresnel integrals)
    s = np.linspace(0.0, 1.0, 4001)
    sc = math.sqrt(2.0 * half / math.pi)
    fs, fc = fresnel(sc * s)
    first = np.stack([fc / sc, fs / sc], axis=1) if sc > 0 else np.stack([s, 0 * s], axis=1)
    t_end = np.array([math.cos(half), math.sin(half)])
    rel = first - first[-1]
    second = first[-1] + (rel - 2.0 * (rel @ t_end)[:, None] * t_end)[::-1]
    curve = np.vstack([first, second[1:]])
    u1, u2 = np.array([1.0, 0.0]), np.array([math.cos(turn), math.sin(turn)])
    corner = curve[-1] - (curve[-1][1] / u2[1]) * u2
    dev = _deviation(curve - corner, u1, u2)
    return 2.0 * half * dev / tol  # the peak, 2 half / length, scaled to the deviation tol


def quintic_peak(turn: float, tol: float) -> float:
    """Peak curvature of the converter's blend of a corner turning `turn` within tol."""
    x, y = 50.0 * math.cos(turn), 50.0 * math.sin(turn)
    job = convert(f"G21 G90 G64 P{tol} F600\nG0 X-50 Y0\nG1 X0 Y0\nG1 X{x:.9f} Y{y:.9f}\n").job
    (blend,) = [m for m in job["moves"] if m["type"] == "nurbs"]
    p = np.array(blend["points"])
    t = np.linspace(0.0, 1.0, 4001)[:, None]
    d1 = sum(math.comb(4, i) * t**i * (1 - t) ** (4 - i) * 5 * (p[i + 1] - p[i]) for i in range(5))
    d2 = sum(math.comb(3, i) * t**i * (1 - t) ** (3 - i) * 20 * (p[i + 2] - 2 * p[i + 1] + p[i]) for i in range(4))
    return float((np.linalg.norm(np.cross(d1, d2), axis=1) / np.linalg.norm(d1, axis=1) ** 3).max())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tolerance", type=float, default=0.05, help="mm")
    args = ap.parse_args()
    tol = args.tolerance
    cart = demo_printer("cartesian").cartesian

    def speed(kappa: float) -> float:
        return min(math.sqrt(cart.accel / kappa), (cart.jerk / kappa**2) ** (1 / 3))

    print(f"tolerance {tol} mm; peak curvature 1/mm (speed cap mm/s)")
    print(f"{'turn deg':>8s} {'arc':>16s} {'clothoid pair':>16s} {'quintic':>16s}")
    for deg in (5, 15, 30, 60, 90, 120, 150, 170):
        turn = math.radians(deg)
        arc = (1.0 - math.cos(0.5 * turn)) / tol  # an arc's distance to the lines is r (1 - cos(turn/2))
        clo, qui = clothoid_peak(turn, tol), quintic_peak(turn, tol)
        print(f"{deg:8d} " + " ".join(f"{k:8.3f} ({speed(k):5.1f})" for k in (arc, clo, qui)))


if __name__ == "__main__":
    main()
