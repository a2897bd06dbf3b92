"""Cartesian mechanism: joints x, y, z (mm) are the tool position; orientation is ignored."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from printserver.config import PrinterConfig
from printserver.motion.pose import Pose

from .base import Driver


class CartesianDriver(Driver):
    kind = "cartesian"

    def __init__(self, printer: PrinterConfig):
        super().__init__(printer)
        self._finish_config(3, (False, False, False))

    def forward(self, q: Sequence[float] | np.ndarray) -> Pose:
        return Pose(np.array(self._joints(q)))

    def inverse(self, pose: Pose, seed: np.ndarray) -> np.ndarray:
        return np.array(self._position(pose))

    def inverse_many(self, poses: Pose, seed: np.ndarray) -> np.ndarray:
        xyz = np.array(poses.xyz, dtype=float)
        finite = np.isfinite(xyz).all(axis=1)
        return xyz if finite.all() else xyz[: int(np.argmin(finite))]
