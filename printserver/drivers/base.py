"""The one interface every mechanism driver implements (one module per mechanism, as Klipper's
`klippy/kinematics/`), and the small helpers the drivers share.

Joint values at this interface are in the contract's units: degrees for revolute joints, mm for
prismatic ones. `inverse` is called every trajectory step with the previous step's joints as the
seed, so it returns the solution on the seed's branch, continuous with it (revolute joints are
unwrapped to the multiple of 360 degrees nearest the seed). Position limits are not enforced here:
the limiter and the dry run watch them. `inverse` raises `UnreachableError` only when no solution
exists.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import numpy as np

from printserver.config import ConfigError, PrinterConfig
from printserver.motion.pose import Pose

# A kinematics formula's values: one pose's floats, or arrays of many poses' (`inverse_many`).
Num = TypeVar("Num", float, np.ndarray)
# CPython's math.degrees and math.radians multiply by these; numba's divide, a last bit apart: the
# compiled kernels multiply by them, to be the interpreted drivers' bits
RAD_TO_DEG = 180.0 / math.pi
DEG_TO_RAD = math.pi / 180.0


class UnreachableError(ValueError):
    """No joint solution exists for a pose; the message says which pose and why."""


class Driver(ABC):
    kind: ClassVar[str]
    planar: ClassVar[bool] = False
    orientation: ClassVar[str | None] = None

    joint_names: tuple[str, ...]
    revolute: tuple[bool, ...]

    def __init__(self, printer: PrinterConfig):
        self.printer_name = printer.name
        self.joint_names = tuple(j.name for j in printer.joints)
        self._params: dict[str, Any] = dict(printer.driver)

    @abstractmethod
    def forward(self, q: Sequence[float] | np.ndarray) -> Pose:
        """Joint values (deg / mm) -> the tool pose."""

    @abstractmethod
    def inverse(self, pose: Pose, seed: np.ndarray) -> np.ndarray:
        """The joint values (deg / mm) reaching `pose` on the seed's branch, continuous with it: a
        fresh 1-D float64 array (the run's compiled tally takes no other)."""

    def load_kernels(self) -> None:
        """Load the compiled code the driver's inverse runs on, if it has any, so that no step of
        a real-time loop loads it (the worker's machine calls this when it makes the driver). A
        driver loads it on its first inverse otherwise: a process that makes drivers only for what
        they tell of their joints (the server) loads no numba, which costs 0.4 s and more."""
        return None  # nothing compiled: an interpreted driver's inverse

    def inverse_many(self, poses: Pose, seed: np.ndarray) -> np.ndarray:
        """`inverse` along a chain of poses (one per row of the arrays of `poses`), each seeded by
        the solution before it and the first by `seed`, as a run steps along them: one row of joints
        per pose up to the first that has no solution (then fewer rows than poses). This one solves
        pose by pose; a driver whose inverse vectorizes overrides it, with the same results."""
        out = []
        q = seed
        axis, quat = poses.axis, poses.quat
        for i, xyz in enumerate(poses.xyz):
            pose = Pose(xyz, axis=None if axis is None else axis[i], quat=None if quat is None else quat[i])
            try:
                q = np.asarray(self.inverse(pose, q), dtype=float)
            except UnreachableError:
                break
            out.append(q)
        return np.array(out, dtype=float).reshape(len(out), len(self.joint_names))

    # --- helpers for subclasses -------------------------------------------------------------

    def _config_error(self, key: str, why: str) -> ConfigError:
        return ConfigError(f"printer {self.printer_name}: [driver] {key}: {why}")

    def _take_float(self, key: str, default: float) -> float:
        v = self._params.pop(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self._config_error(key, f"must be a finite number, got {v!r}")
        return float(v)

    def _take_rows(self, key: str, width: int) -> list[list[float]]:
        """A required list of rows of `width` finite numbers (a single row is a plain list)."""
        if key not in self._params:
            raise self._config_error(key, "is required")
        v = self._params.pop(key)
        if not isinstance(v, list) or not v:
            raise self._config_error(key, f"must be a non-empty list, got {v!r}")
        rows = v if isinstance(v[0], list) else [v]
        out = []
        for i, row in enumerate(rows):
            if not isinstance(row, list) or len(row) != width:
                raise self._config_error(key, f"row {i} must be a list of {width} numbers, got {row!r}")
            for x in row:
                if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                    raise self._config_error(key, f"row {i} has a value that is not a finite number: {x!r}")
            out.append([float(x) for x in row])
        return out

    def _finish_config(self, n_joints: int, revolute: tuple[bool, ...]) -> None:
        """Reject unknown [driver] keys and a joint table of the wrong length."""
        if self._params:
            raise self._config_error(", ".join(sorted(self._params)), f"unknown key for the {self.kind} driver")
        if len(self.joint_names) != n_joints:
            raise ConfigError(
                f"printer {self.printer_name}: the {self.kind} driver needs {n_joints} [[joints]], "
                f"got {len(self.joint_names)}"
            )
        self.revolute = revolute

    def _joints(self, q: Sequence[float] | np.ndarray) -> list[float]:
        # tolist: a float array's values become Python floats in one call, much cheaper per step
        if isinstance(q, np.ndarray) and q.dtype == np.float64:
            vals = q.tolist()
        else:
            vals = [float(x) for x in (q.tolist() if isinstance(q, np.ndarray) else q)]
        if len(vals) != len(self.joint_names):
            raise ValueError(f"{self.kind}: expected {len(self.joint_names)} joint values, got {len(vals)}")
        # a sum of finite values is finite unless it overflows: then each is looked at
        if not math.isfinite(sum(vals)) and not all(map(math.isfinite, vals)):
            name, x = next((n, x) for n, x in zip(self.joint_names, vals) if not math.isfinite(x))
            raise ValueError(f"{self.kind}: joint {name} is not a finite number ({x})")
        return vals

    def _position(self, pose: Pose) -> tuple[float, float, float]:
        xyz = pose.xyz
        if isinstance(xyz, np.ndarray) and xyz.dtype == np.float64 and xyz.shape == (3,):
            x, y, z = xyz.tolist()
        else:
            x, y, z = (float(v) for v in (xyz.tolist() if isinstance(xyz, np.ndarray) else xyz))
        if not math.isfinite(x + y + z) and not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise UnreachableError(f"{self.kind}: pose position ({x}, {y}, {z}) is not finite")
        return x, y, z


def nearest_turn_deg(angle_deg: float, ref_deg: float) -> float:
    """`angle_deg` plus the multiple of 360 that puts it nearest `ref_deg` (no 360-degree jumps).
    numba compiles this source too, for the xyzac driver's kernel."""
    turns = round((ref_deg - angle_deg) / 360.0)
    return angle_deg + 360.0 * turns if turns else angle_deg  # keeps the sign of a zero


def fmt_pose(pose: Pose) -> str:
    text = "(" + ", ".join(f"{float(v):.4g}" for v in pose.xyz) + ")"
    if pose.axis is not None:
        text += " axis (" + ", ".join(f"{float(v):.4g}" for v in pose.axis) + ")"
    if pose.quat is not None:
        text += " quat (" + ", ".join(f"{float(v):.4g}" for v in pose.quat) + ")"
    return text
