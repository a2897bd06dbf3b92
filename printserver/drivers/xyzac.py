"""Table-rotary-tilting X-Y-Z-A-C 5-axis machine (paper section 6; the demo is its Table III).

Kinematics are LinuxCNC's xyzac-trt (`src/emc/kinematics/trtfuncs.c`) with
`conventional_directions = false`, i.e. con = -1. Positions and the tool axis are in the workpiece
(programmed) frame; joints x, y, z in mm, a, c in degrees. `[driver]` keys, all in mm and all
defaulting to 0 (the paper's machine): y_offset, z_offset (A-axis centre relative to the C-axis
centre), x_rot_point, y_rot_point, z_rot_point (C-axis centre relative to machine zero) and
tool_offset (tool length, added to z_offset as LinuxCNC's dz).

The shared convention (the G-code converter turns A/C words into a tool axis with the same
formula): with zero offsets machine = Rx(A) @ Rz(C) @ workpiece, and the tool axis (the spindle,
machine +z) seen in the workpiece frame is

    axis(A, C) = (sin A sin C, sin A cos C, cos A).

Inverse: A = +-acos(k), C = atan2(i, j) (+180 degrees on the negative-A branch). The branch nearest
the seed is taken among those within the A joint's limits (none within them: UnreachableError,
the machine cannot point that axis); C is unlimited and unwrapped to the turn
nearest the seed's C; at the singularity (sin A = 0) C keeps the seed's value. A pose without an
axis keeps the seed's A and C.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from printserver.config import PrinterConfig
from printserver.motion.pose import Pose

from .base import Driver, Num, UnreachableError, fmt_pose, nearest_turn_deg

CON = -1.0  # LinuxCNC conventional_directions = false
SINGULAR_SIN_A = 1e-9  # below this |sin A| the C angle is undetermined: keep the seed's


# The inverse's two formulas, written once: the interpreted code calls them, and numba compiles
# their source into the compiled inverse of one pose (`xyzac_kernel`).


def joints_xyz(
    x: Num, y: Num, z: Num, sa: Num, ca: Num, sc: Num, cc: Num, offsets: tuple[float, ...]
) -> tuple[Num, Num, Num]:
    """The linear joints reaching the tool point (x, y, z) with the rotary axes at the sines and
    cosines sa, ca (A) and sc, cc (C), for the driver's `offsets` (y_offset, z_offset plus the
    tool's, the rotation point's x, y, z): floats, or arrays of many poses."""
    dy, dz, xr, yr, zr = offsets
    vx, vy, vz = x - xr, y - yr, z - zr
    jx = cc * vx + CON * sc * vy + xr
    jy = -CON * sc * ca * vx + cc * ca * vy + CON * sa * vz - ca * dy - CON * sa * dz + dy + yr
    jz = sc * sa * vx - CON * cc * sa * vy + ca * vz + CON * sa * dy - ca * dz + dz + zr
    return jx, jy, jz


def branch(
    a_pos: float, c_raw: float, singular: bool, seed_a_deg: float, seed_c_deg: float, lo: float, hi: float
) -> tuple[bool, float, float]:
    """(found, A, C) in degrees for A = +-a_pos and C = c_raw (c_raw + 180 on the negative branch;
    `singular`: C undetermined, the seed's): of the branches within joint a's limits [lo, hi] the
    nearest the seed, C on the turn nearest the seed's; not found when no branch is within them."""
    c_pos = seed_c_deg if singular else nearest_turn_deg(c_raw, seed_c_deg)
    c_neg = seed_c_deg if singular else nearest_turn_deg(c_pos + 180.0, seed_c_deg)
    pos_ok, neg_ok = lo <= a_pos <= hi, lo <= -a_pos <= hi
    if pos_ok and neg_ok:
        # the nearer to the seed, the positive branch on a tie
        d_pos = abs(a_pos - seed_a_deg) + abs(c_pos - seed_c_deg)
        d_neg = abs(-a_pos - seed_a_deg) + abs(c_neg - seed_c_deg)
        return (True, -a_pos, c_neg) if d_neg < d_pos else (True, a_pos, c_pos)
    if pos_ok:
        return True, a_pos, c_pos
    return (True, -a_pos, c_neg) if neg_ok else (False, 0.0, 0.0)


class XyzacDriver(Driver):
    kind = "xyzac"
    orientation = "axis"

    def __init__(self, printer: PrinterConfig):
        super().__init__(printer)
        self.y_offset_d = self._take_float("y_offset", 0.0)
        self.z_offset_d = self._take_float("z_offset", 0.0)
        self.x_rot_point_d = self._take_float("x_rot_point", 0.0)
        self.y_rot_point_d = self._take_float("y_rot_point", 0.0)
        self.z_rot_point_d = self._take_float("z_rot_point", 0.0)
        self.tool_offset_d = self._take_float("tool_offset", 0.0)
        self._finish_config(5, (False, False, False, True, True))
        a = printer.joints[3]
        self.a_lower_deg = a.lower if a.lower is not None else -math.inf
        self.a_upper_deg = a.upper if a.upper is not None else math.inf
        self._offsets = (
            self.y_offset_d,
            self.z_offset_d + self.tool_offset_d,
            self.x_rot_point_d,
            self.y_rot_point_d,
            self.z_rot_point_d,
        )
        self._pose_inverse: Callable[..., bool] | None = None  # the compiled inverse, once loaded

    def load_kernels(self) -> None:
        # Loading the kernel takes a step some 25 ms (numba itself, where nothing else imported it,
        # 1.4 s): the worker loads it before its real-time loop.
        from .xyzac_kernel import pose_inverse

        self._pose_inverse = pose_inverse

    def forward(self, q: Sequence[float] | np.ndarray) -> Pose:
        jx, jy, jz, a_deg, c_deg = self._joints(q)
        a, c = math.radians(a_deg), math.radians(c_deg)
        sa, ca, sc, cc = math.sin(a), math.cos(a), math.sin(c), math.cos(c)
        dy = self.y_offset_d
        dz = self.z_offset_d + self.tool_offset_d
        xr, yr, zr = self.x_rot_point_d, self.y_rot_point_d, self.z_rot_point_d
        ux, uy, uz = jx - xr, jy - dy - yr, jz - dz - zr
        x = cc * ux - CON * sc * ca * uy + sc * sa * uz - CON * sc * dy + xr
        y = CON * sc * ux + cc * ca * uy - CON * cc * sa * uz + cc * dy + yr
        z = CON * sa * uy + ca * uz + dz + zr
        return Pose(np.array([x, y, z]), axis=np.array([sa * sc, sa * cc, ca]))

    def _angles(self, pose: Pose, seed_a_deg: float, seed_c_deg: float) -> tuple[float, float]:
        axis = pose.axis
        assert axis is not None  # the caller keeps the seed's angles for a pose without one
        i, j, k = (
            axis.tolist() if isinstance(axis, np.ndarray) and axis.dtype == np.float64 else (float(v) for v in axis)
        )
        n = math.sqrt(i * i + j * j + k * k)
        if not math.isfinite(n) or n < 1e-12:
            raise UnreachableError(f"xyzac: pose {fmt_pose(pose)}: the tool axis must be a finite non-zero vector")
        i, j, k = i / n, j / n, k / n
        a_pos = math.degrees(math.acos(max(-1.0, min(1.0, k))))
        singular = math.hypot(i, j) < SINGULAR_SIN_A
        c_raw = 0.0 if singular else math.degrees(math.atan2(i, j))
        found, a_deg, c_deg = branch(a_pos, c_raw, singular, seed_a_deg, seed_c_deg, self.a_lower_deg, self.a_upper_deg)
        if not found:
            raise UnreachableError(
                f"xyzac: pose {fmt_pose(pose)}: the machine cannot point this tool axis: it needs "
                f"A = +-{a_pos:.4f} deg, outside joint a's limits [{self.a_lower_deg}, {self.a_upper_deg}]"
            )
        return a_deg, c_deg

    def inverse(self, pose: Pose, seed: np.ndarray) -> np.ndarray:
        if pose.axis is not None:
            if self._pose_inverse is None:
                self.load_kernels()
            out = np.empty(5)
            try:
                if self._pose_inverse(
                    pose.xyz, pose.axis, seed, out, self.a_lower_deg, self.a_upper_deg, self._offsets
                ):
                    return out
            except TypeError:
                pass  # not float64 vectors (lists, ints): taken and converted as below
        return self._checked_inverse(pose, seed)

    def _checked_inverse(self, pose: Pose, seed: np.ndarray) -> np.ndarray:
        """`inverse` of any input it takes, or the error that says why it has no solution."""
        x, y, z = self._position(pose)
        seed_a_deg, seed_c_deg = float(seed[3]), float(seed[4])
        a_deg, c_deg = (seed_a_deg, seed_c_deg) if pose.axis is None else self._angles(pose, seed_a_deg, seed_c_deg)
        a, c = math.radians(a_deg), math.radians(c_deg)
        jx, jy, jz = joints_xyz(x, y, z, math.sin(a), math.cos(a), math.sin(c), math.cos(c), self._offsets)
        return np.array([jx, jy, jz, a_deg, c_deg])

    def inverse_many(self, poses: Pose, seed: np.ndarray) -> np.ndarray:
        # The seed-free part at once, the branch (which follows the seed) pose by pose.
        xyz = np.asarray(poses.xyz, dtype=float)
        n = len(xyz)
        ok = np.isfinite(xyz).all(axis=1)
        a_deg, c_deg = np.full(n, float(seed[3])), np.full(n, float(seed[4]))
        if poses.axis is not None:
            ax = np.asarray(poses.axis, dtype=float)
            norm = np.sqrt(ax[:, 0] * ax[:, 0] + ax[:, 1] * ax[:, 1] + ax[:, 2] * ax[:, 2])
            ok &= np.isfinite(norm) & (norm >= 1e-12)
            with np.errstate(divide="ignore", invalid="ignore"):
                i, j, k = (ax[:, m] / norm for m in range(3))
                a_pos = np.degrees(np.arccos(np.clip(k, -1.0, 1.0)))
                c_raw = np.degrees(np.arctan2(i, j))
                singular = np.hypot(i, j) < SINGULAR_SIN_A
            seed_a, seed_c = float(seed[3]), float(seed[4])
            lo, hi = self.a_lower_deg, self.a_upper_deg
            rows = zip(ok.tolist(), a_pos.tolist(), c_raw.tolist(), singular.tolist())
            for r, (fine, a_r, c_r, sing) in enumerate(rows):
                found, a_b, c_b = branch(a_r, c_r, sing, seed_a, seed_c, lo, hi) if fine else (False, 0.0, 0.0)
                if not found:
                    ok[r] = False
                    break
                a_deg[r], c_deg[r] = seed_a, seed_c = a_b, c_b
        m = n if ok.all() else int(np.argmin(ok))
        a, c = np.radians(a_deg[:m]), np.radians(c_deg[:m])
        x, y, z = xyz[:m].T
        jx, jy, jz = joints_xyz(x, y, z, np.sin(a), np.cos(a), np.sin(c), np.cos(c), self._offsets)
        return np.column_stack([jx, jy, jz, a_deg[:m], c_deg[:m]])
