"""A 6-joint revolute arm from a standard Denavit-Hartenberg table.

`[driver] dh = [[a_mm, d_mm, alpha_deg, offset_deg], ...]`, one row per joint, and
T_i = Rz(theta_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i), T_0_6 = T_1 ... T_6. The pose is the
flange frame: Pose(xyz in mm, quat = (w, x, y, z)), w >= 0.

The inverse stays on the seed's configuration branch. Three solvers, chosen from the table:
- "ur": the closed form for Universal-Robots-type arms (alpha = 90, 0, 0, 90, -90, 0;
  a1 = a4 = a5 = a6 = 0; d2 = d3 = 0), after Hawkins, "Analytic inverse kinematics for the Universal
  Robots UR-5/UR-10 arms" (2013), re-derived for these frames: theta1 from the wrist point's distance
  d4 to the shoulder plane, theta5 from the flange's, theta6 from z1 seen in the flange frame,
  theta2..4 from a planar two-link problem.
- "spherical-wrist": PUMA-like arms (alpha1 = +-90, alpha2 = 0, alpha3 = +-90, a4 = a5 = d5 = 0,
  alpha5 = -alpha4 = -+90, a6 = 0): wrist centre from joints 1-3 in closed form, then joints 4-6 as
  Z-Y-Z Euler angles.
- "dls": any other table: damped least squares started at the seed, to 1e-9 mm and 1e-9 rad.
The analytic solvers return, of the (up to) 8 branches (shoulder x wrist x elbow for "ur",
shoulder x elbow x wrist for "spherical-wrist"), the one nearest the seed (sum of the joints'
distances in degrees), each joint unwrapped to the turn nearest the seed's value. They walk the
branch tree seed-nearest side first and drop a subtree as soon as the joints it has already fixed
are farther from the seed than the best complete solution: off a singularity only the seed's
branch is solved to the end, near one (where two branches come close) the others are compared too.
The pruning never changes the answer; `prune = False` solves and compares all branches (the
reference the tests and the benchmark compare against). At a wrist singularity (sin theta5 = 0)
joint 6 (UR) or joint 4 (spherical wrist) keeps the seed's value. The chosen solver is the
attribute `solver` ("ur" | "spherical-wrist" | "dls"); setting it to "dls" forces the numerical
solver (the benchmark compares the two that way).

The forward kinematics is plain floats (math module): a frame is a 3x4 row-major tuple
(r00, r01, r02, px, r10, r11, r12, py, r20, r21, r22, pz). The two closed forms, which such an arm
runs every step, are compiled with numba (`printserver.drivers.dh_closed_forms`), with the
structural zeros and +-90 degree twists folded into their formulas.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from math import atan2, cos, sin

import numpy as np

from printserver.config import PrinterConfig
from printserver.motion.pose import Pose

from .base import Driver, Num, UnreachableError, fmt_pose, nearest_turn_deg

STRUCT_TOL = 1e-9  # table entries equal to 0 or +-90 within this
REACH_TOL = 1e-9  # slack on cosines / sines computed for boundary poses
SINGULAR_SIN = 1e-9  # |sin theta5| below this: a wrist singularity
_CLOSED_FORM_TOLS = (REACH_TOL, SINGULAR_SIN)
DLS_TOL_D = 1e-9  # mm
DLS_TOL_RAD = 1e-9  # rad
DLS_MAX_ITER = 100
DLS_MAX_STEP_RAD = 0.3  # rad per iteration, so a far seed cannot fling the arm to another branch

Frame = tuple[float, float, float, float, float, float, float, float, float, float, float, float]
IDENTITY: Frame = (1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def _quat(
    r00: float, r01: float, r02: float, r10: float, r11: float, r12: float, r20: float, r21: float, r22: float
) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method, stable for every rotation)."""
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 >= r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    n = math.copysign(math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), q[0])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 of a 3x3 rotation matrix."""
    return np.array(_quat(*np.asarray(r, dtype=float)[:3, :3].ravel().tolist()))


def quat_rotation(w: Num, x: Num, y: Num, z: Num) -> tuple[Num, ...]:
    """The rotation matrix of a unit quaternion, row-major (9 floats, or 9 arrays of many). numba
    compiles this source too, for the closed forms' inverse of one pose (`dh_closed_forms`)."""
    return (
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    )


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    return np.array(quat_rotation(*(float(v) for v in q))).reshape(3, 3)


def rotation_vector(r: np.ndarray) -> np.ndarray:
    """The rotation vector (axis * angle, rad) of a rotation matrix."""
    q = matrix_to_quat(r)
    n = float(np.linalg.norm(q[1:]))
    if n < 1e-300:
        return np.zeros(3)
    return q[1:] * (2.0 * atan2(n, q[0]) / n)


class DhRobotDriver(Driver):
    kind = "dh-robot"
    orientation = "quat"

    def __init__(self, printer: PrinterConfig):
        super().__init__(printer)
        rows = self._take_rows("dh", 4)
        if len(rows) != 6:
            raise self._config_error("dh", f"needs 6 rows (one per joint), got {len(rows)}")
        self.a_d = tuple(r[0] for r in rows)
        self.d_d = tuple(r[1] for r in rows)
        self.alpha_rad = tuple(math.radians(r[2]) for r in rows)
        self.offset_rad = tuple(math.radians(r[3]) for r in rows)
        self._finish_config(6, (True,) * 6)
        self._alpha_deg = tuple(r[2] for r in rows)
        self._links = tuple((a, d, cos(al), sin(al)) for a, d, al in zip(self.a_d, self.d_d, self.alpha_rad))
        self.solver = self._pick_solver()
        self.prune = True
        self._arm: np.ndarray | None = None  # the closed forms' constants, once loaded
        # weight of orientation errors against position errors in the DLS (mm per rad)
        self._w_rot_d = max(1.0, sum(abs(v) for v in self.a_d + self.d_d) / 2.0)

    # --- structure ------------------------------------------------------------------------

    def _is(self, v: float, target: float) -> bool:
        return abs(v - target) <= STRUCT_TOL

    def _pick_solver(self) -> str:
        a, d, al = self.a_d, self.d_d, self._alpha_deg
        if (
            all(self._is(x, t) for x, t in zip(al, (90.0, 0.0, 0.0, 90.0, -90.0, 0.0)))
            and all(self._is(a[i], 0.0) for i in (0, 3, 4, 5))
            and self._is(d[1], 0.0)
            and self._is(d[2], 0.0)
            and not self._is(d[5], 0.0)
            and not self._is(a[1], 0.0)
            and not self._is(a[2], 0.0)
        ):
            return "ur"
        if (
            self._is(abs(al[0]), 90.0)
            and self._is(al[1], 0.0)
            and self._is(abs(al[2]), 90.0)
            and self._is(abs(al[3]), 90.0)
            and self._is(al[4], -al[3])
            and self._is(a[3], 0.0)
            and self._is(a[4], 0.0)
            and self._is(d[4], 0.0)
            and self._is(a[5], 0.0)
            and not self._is(a[1], 0.0)
            and not self._is(math.hypot(a[2], d[3]), 0.0)
        ):
            return "spherical-wrist"
        return "dls"

    # --- forward --------------------------------------------------------------------------

    def _frames(self, theta: Sequence[float]) -> list[Frame]:
        """T_0_i for i = 0..6 (theta including the offsets, rad)."""
        f = IDENTITY
        out = [f]
        for (a, d, ca, sa), th in zip(self._links, theta):
            ct, st = cos(th), sin(th)
            r00, r01, r02, px, r10, r11, r12, py, r20, r21, r22, pz = f
            # T_0_i-1 T_i, row by row: u = row . (ct, st, 0), w = row . (-st, ct, 0)
            u0, w0 = r00 * ct + r01 * st, r01 * ct - r00 * st
            u1, w1 = r10 * ct + r11 * st, r11 * ct - r10 * st
            u2, w2 = r20 * ct + r21 * st, r21 * ct - r20 * st
            f = (
                u0,
                ca * w0 + sa * r02,
                ca * r02 - sa * w0,
                px + a * u0 + d * r02,
                u1,
                ca * w1 + sa * r12,
                ca * r12 - sa * w1,
                py + a * u1 + d * r12,
                u2,
                ca * w2 + sa * r22,
                ca * r22 - sa * w2,
                pz + a * u2 + d * r22,
            )
            out.append(f)
        return out

    def _theta(self, q_deg: Sequence[float]) -> list[float]:
        return [math.radians(v) + o for v, o in zip(q_deg, self.offset_rad)]

    def flange(self, q: Sequence[float] | np.ndarray) -> np.ndarray:
        """T_0_6 (mm) for joint values in degrees."""
        t = np.eye(4)
        t[:3] = np.array(self._frames(self._theta(self._joints(q)))[-1]).reshape(3, 4)
        return t

    def forward(self, q: Sequence[float] | np.ndarray) -> Pose:
        f = self._frames(self._theta(self._joints(q)))[-1]
        return Pose(np.array((f[3], f[7], f[11])), quat=np.array(_quat(*f[0:3], *f[4:7], *f[8:11])))

    # --- inverse --------------------------------------------------------------------------

    def load_kernels(self) -> None:
        if self.solver == "dls" or self._arm is not None:
            return
        from .dh_closed_forms import closed_form, closed_form_many, pose_inverse, ur_arm, wrist_arm

        self._closed_form_kernel, self._closed_form_many = closed_form, closed_form_many
        self._pose_inverse = pose_inverse
        self._arm = (
            ur_arm(self.a_d, self.d_d, self.offset_rad)
            if self.solver == "ur"
            else wrist_arm(self.a_d, self.d_d, self.alpha_rad, self.offset_rad)
        )

    def inverse(self, pose: Pose, seed: np.ndarray) -> np.ndarray:
        if self.solver != "dls" and pose.quat is not None:
            if self._arm is None:
                self.load_kernels()
            out = np.empty(6)
            try:
                if self._pose_inverse(pose.xyz, pose.quat, seed, out, *self._kernel_args()):
                    return out
            except TypeError:
                pass  # not float64 vectors (lists, ints): taken and converted as below
        return self._checked_inverse(pose, seed)

    def _checked_inverse(self, pose: Pose, seed: np.ndarray) -> np.ndarray:
        """`inverse` of any input it takes, or the error that says why it has no solution."""
        p = self._position(pose)
        seed_deg = self._joints(seed)
        if pose.quat is None:
            f = self._frames(self._theta(seed_deg))[-1]
            r = (*f[0:3], *f[4:7], *f[8:11])
        else:
            q = np.asarray(pose.quat, dtype=float)
            w, x, y, z = q.tolist() if q.shape == (4,) else (0.0,) * 4
            n = math.sqrt(w * w + x * x + y * y + z * z)
            if not math.isfinite(n) or n < 1e-12:
                raise UnreachableError(f"dh-robot: pose {fmt_pose(pose)}: quat must be 4 finite numbers, not all 0")
            r = quat_rotation(w / n, x / n, y / n, z / n)
        if self.solver == "dls":
            return self._dls(pose, np.array(r).reshape(3, 3), np.array(p), self._theta(seed_deg))
        self.load_kernels()
        found, best = self._closed_form_kernel(r, p, tuple(seed_deg), *self._kernel_args())
        if not found:
            raise UnreachableError(f"dh-robot: pose {fmt_pose(pose)} is out of the arm's reach")
        return np.array(best)

    def inverse_many(self, poses: Pose, seed: np.ndarray) -> np.ndarray:
        # The closed forms pose by pose as `inverse`, their inputs checked and converted at once.
        if self.solver == "dls" or poses.quat is None:
            return super().inverse_many(poses, seed)
        xyz = np.asarray(poses.xyz, dtype=float)
        q = np.asarray(poses.quat, dtype=float)
        w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        norm = np.sqrt(w * w + x * x + y * y + z * z)
        ok = np.isfinite(xyz).all(axis=1) & np.isfinite(norm) & (norm >= 1e-12)
        with np.errstate(divide="ignore", invalid="ignore"):
            rot = quat_rotation(w / norm, x / norm, y / norm, z / norm)
        self.load_kernels()
        return self._closed_form_many(
            np.stack(rot, axis=1),
            np.ascontiguousarray(xyz),
            ok,
            tuple(self._joints(seed)),
            *self._kernel_args(),
        )

    def _kernel_args(self) -> tuple[np.ndarray | None, tuple[float, float], bool, bool]:
        """The closed-form kernels' arguments after the pose and the seed (None for the arm before
        they are loaded)."""
        return self._arm, _CLOSED_FORM_TOLS, self.prune, self.solver == "spherical-wrist"

    def _dls(self, pose: Pose, r_target: np.ndarray, p_target: np.ndarray, seed_th: list[float]) -> np.ndarray:
        th = np.array(seed_th)
        w = self._w_rot_d
        lam2 = (1e-4 * w) ** 2
        err_p = err_rad = math.inf
        for _ in range(DLS_MAX_ITER):
            frames = np.array(self._frames(th.tolist())).reshape(7, 3, 4)
            p, r = frames[6, :, 3], frames[6, :, :3]
            e_p = p_target - p
            e_rad = rotation_vector(r_target @ r.T)
            err_p, err_rad = float(np.linalg.norm(e_p)), float(np.linalg.norm(e_rad))
            if err_p < DLS_TOL_D and err_rad < DLS_TOL_RAD:
                q_deg = np.degrees(th - np.array(self.offset_rad))
                seed_deg = np.degrees(np.array(seed_th) - np.array(self.offset_rad))
                return np.array([nearest_turn_deg(float(v), float(s)) for v, s in zip(q_deg, seed_deg)])
            z, o = frames[:6, :, 2], frames[:6, :, 3]  # joint axes and origins
            jac = np.concatenate([np.cross(z, p - o).T, w * z.T])
            e = np.concatenate([e_p, w * e_rad])
            step = np.linalg.solve(jac.T @ jac + lam2 * np.eye(6), jac.T @ e)
            biggest = float(np.max(np.abs(step)))
            if biggest > DLS_MAX_STEP_RAD:
                step *= DLS_MAX_STEP_RAD / biggest
            th = th + step
        raise UnreachableError(
            f"dh-robot: pose {fmt_pose(pose)} is out of the arm's reach (no solution near the seed: "
            f"{err_p:.3g} mm and {math.degrees(err_rad):.3g} deg away after {DLS_MAX_ITER} iterations)"
        )
