"""Orientation along a move: great-circle interpolation of tool axes, slerp of quaternions.

Both are the same formula on a unit sphere (S^2 for an axis, S^3 for a quaternion):
    x(f) = (sin((1-f) w) a + sin(f w) b) / sin(w),   w = angle between a and b,
with f the move's arc-length fraction. A quaternion and its negative are the same rotation, so
b is flipped into a's hemisphere first (the short way round). Two opposite tool axes have no
unique great circle between them; the caller refuses such a move.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

SAME_R = 1e-9  # below this angle the two orientations are taken as equal


@dataclass(frozen=True, slots=True)
class Slerp:
    a: np.ndarray
    b: np.ndarray
    angle_r: float

    @classmethod
    def between(cls, a: np.ndarray, b: np.ndarray, *, quaternion: bool) -> Slerp:
        a = np.asarray(a, dtype=float)
        b = np.asarray(b, dtype=float)
        dot = float(np.dot(a, b))
        if quaternion and dot < 0.0:
            b, dot = -b, -dot
        return cls(a, b, math.acos(max(-1.0, min(1.0, dot))))

    @property
    def opposite(self) -> bool:
        return self.angle_r > math.pi - 1e-6

    def at(self, f: float) -> np.ndarray:
        if f >= 1.0:
            return self.b
        if f <= 0.0 or self.angle_r < SAME_R:
            return self.a
        s = math.sin(self.angle_r)
        ka, kb = math.sin((1.0 - f) * self.angle_r) / s, math.sin(f * self.angle_r) / s
        # on plain floats: this runs every step, on vectors too short for numpy to pay
        return np.array([ka * x + kb * y for x, y in zip(self.a.tolist(), self.b.tolist())])

    @staticmethod
    def at_many(slerps: Sequence[Slerp], k: np.ndarray, f: np.ndarray) -> np.ndarray:
        """`slerps[k[i]].at(f[i])` for every i at once."""
        a, b = np.array([o.a for o in slerps])[k], np.array([o.b for o in slerps])[k]
        w = np.array([o.angle_r for o in slerps])[k]
        s = np.sin(w)
        with np.errstate(divide="ignore", invalid="ignore"):
            mid = (np.sin((1.0 - f) * w) / s)[:, None] * a + (np.sin(f * w) / s)[:, None] * b
        return np.where((f >= 1.0)[:, None], b, np.where(((f <= 0.0) | (w < SAME_R))[:, None], a, mid))
