"""The pose of the tool control frame, as the path produces it and the drivers consume it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Pose:
    """Tool pose in the printer's base frame.

    `xyz` is the position in mm. At most one orientation is carried, by the mechanisms that have
    one: `axis`, the unit tool axis (5-axis machines), or `quat`, a unit quaternion (w, x, y, z)
    of the flange frame (6-axis robots). Planar and Cartesian mechanisms ignore both.
    """

    xyz: np.ndarray
    axis: np.ndarray | None = None
    quat: np.ndarray | None = None
