"""The paper's planar two-link arm (sections 4.4 and 4.8).

Joint j1 is the shoulder angle from the base x axis, j2 the elbow angle relative to link 1, both in
degrees; `[driver] links = [L1, L2]` in mm. The tip is

    x = L1 cos j1 + L2 cos(j1 + j2),   y = L1 sin j1 + L2 sin(j1 + j2),   z = 0.

The inverse keeps the elbow branch of the seed (the sign of sin j2) for the whole job, so a path
that touches the stretched pose (j2 = 0) comes back on the side it left: there the solution is a
signed zero (-0.0 on the negative side), and a seed exactly at j2 = 0 keeps the side of its sign.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from printserver.config import PrinterConfig
from printserver.motion.pose import Pose

from .base import Driver, UnreachableError, fmt_pose, nearest_turn_deg

PLANAR_TOL_D = 1e-3  # mm: the contract's tolerance for "equal" points
REACH_TOL = 1e-9  # relative slack on cos(j2) for points on the workspace boundary


class TwoLinkDriver(Driver):
    kind = "two-link"
    planar = True

    def __init__(self, printer: PrinterConfig):
        super().__init__(printer)
        if "links" not in self._params:
            raise self._config_error("links", "is required: [L1, L2] in mm")
        (links,) = self._take_rows("links", 2)
        if min(links) <= 0.0:
            raise self._config_error("links", f"link lengths must be positive, got {links}")
        self.l1_d, self.l2_d = links
        self._finish_config(2, (True, True))

    def forward(self, q: Sequence[float] | np.ndarray) -> Pose:
        j1, j2 = (math.radians(v) for v in self._joints(q))
        return Pose(
            np.array(
                [
                    self.l1_d * math.cos(j1) + self.l2_d * math.cos(j1 + j2),
                    self.l1_d * math.sin(j1) + self.l2_d * math.sin(j1 + j2),
                    0.0,
                ]
            )
        )

    def _solve(self, x: float, y: float, c2: float, side: float, seed1: float, seed2: float) -> tuple[float, float]:
        s2 = math.copysign(math.sqrt(max(0.0, 1.0 - c2 * c2)), side)
        j2 = math.atan2(s2, c2)
        j1 = math.atan2(y, x) - math.atan2(self.l2_d * s2, self.l1_d + self.l2_d * c2)
        return nearest_turn_deg(math.degrees(j1), seed1), nearest_turn_deg(math.degrees(j2), seed2)

    def inverse(self, pose: Pose, seed: np.ndarray) -> np.ndarray:
        x, y, z = self._position(pose)
        if abs(z) > PLANAR_TOL_D:
            raise UnreachableError(f"two-link: pose {fmt_pose(pose)} is off the arm's plane: z must be 0")
        seed1, seed2 = float(seed[0]), float(seed[1])
        l1, l2 = self.l1_d, self.l2_d
        c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
        if not -1.0 - REACH_TOL <= c2 <= 1.0 + REACH_TOL:
            r = math.hypot(x, y)
            raise UnreachableError(
                f"two-link: pose {fmt_pose(pose)} is out of reach: distance {r:.4f} mm from the base, "
                f"the arm reaches {abs(l1 - l2):.4f} to {l1 + l2:.4f} mm"
            )
        c2 = min(1.0, max(-1.0, c2))
        # at j2 = 0 exactly the zero's sign bit carries the side (the solver returns -0.0 there)
        side = math.sin(math.radians(seed2)) or math.copysign(1.0, seed2)
        return np.array(self._solve(x, y, c2, side, seed1, seed2))
