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
The analytic solvers enumerate the (up to) 8 branches and return the one nearest the seed, each
joint unwrapped to the turn nearest the seed's value. At a wrist singularity (sin theta5 = 0)
joint 6 (UR) or joint 4 (spherical wrist) keeps the seed's value. The chosen solver is the
attribute `solver` ("ur" | "spherical-wrist" | "dls"); setting it to "dls" forces the numerical
solver (the benchmark compares the two that way).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from printserver.config import PrinterConfig
from printserver.motion.pose import Pose

from .base import Driver, UnreachableError, fmt_pose, nearest_turn_deg

STRUCT_TOL = 1e-9      # table entries equal to 0 or +-90 within this
REACH_TOL = 1e-9       # slack on cosines / sines computed for boundary poses
SINGULAR_SIN = 1e-9    # |sin theta5| below this: a wrist singularity
DLS_TOL_D = 1e-9       # mm
DLS_TOL_R = 1e-9       # rad
DLS_MAX_ITER = 100
DLS_MAX_STEP_R = 0.3   # rad per iteration, so a far seed cannot fling the arm to another branch


def dh_matrix(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def dh_matrix_inv(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    """The inverse of dh_matrix, Rx(-alpha) Tx(-a) Tz(-d) Rz(-theta), without a general inversion."""
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([
        [ct, st, 0.0, -a],
        [-st * ca, ct * ca, sa, -sa * d],
        [st * sa, -ct * sa, ca, -ca * d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method, stable for every rotation)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = np.array([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    elif r[0, 0] >= r[1, 1] and r[0, 0] >= r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = np.array([(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s])
    elif r[1, 1] >= r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = np.array([(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = np.array([(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return -q if q[0] < 0.0 else q


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotation_vector(r: np.ndarray) -> np.ndarray:
    """The rotation vector (axis * angle, rad) of a rotation matrix."""
    q = matrix_to_quat(r)
    n = float(np.linalg.norm(q[1:]))
    if n < 1e-300:
        return np.zeros(3)
    return q[1:] * (2.0 * math.atan2(n, q[0]) / n)


def _acos_branches(c: float) -> tuple[float, ...]:
    """Both solutions of cos(x) = c, or none when |c| > 1 beyond rounding."""
    if abs(c) > 1.0 + REACH_TOL:
        return ()
    v = math.acos(max(-1.0, min(1.0, c)))
    return (v, -v)


def _asin_branches(s: float) -> tuple[float, ...]:
    if abs(s) > 1.0 + REACH_TOL:
        return ()
    v = math.asin(max(-1.0, min(1.0, s)))
    return (v, math.pi - v)


def _ry(b: float) -> np.ndarray:
    c, s = math.cos(b), math.sin(b)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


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
        self.alpha_r = tuple(math.radians(r[2]) for r in rows)
        self.offset_r = tuple(math.radians(r[3]) for r in rows)
        self._finish_config(6, (True,) * 6)
        self._alpha_d = tuple(r[2] for r in rows)
        self._offset_arr = np.array(self.offset_r)
        self.solver = self._pick_solver()
        # weight of orientation errors against position errors in the DLS (mm per rad)
        self._w_rot_d = max(1.0, sum(abs(v) for v in self.a_d + self.d_d) / 2.0)

    # --- structure ------------------------------------------------------------------------

    def _is(self, v: float, target: float) -> bool:
        return abs(v - target) <= STRUCT_TOL

    def _pick_solver(self) -> str:
        a, d, al = self.a_d, self.d_d, self._alpha_d
        if (
            all(self._is(x, t) for x, t in zip(al, (90.0, 0.0, 0.0, 90.0, -90.0, 0.0)))
            and all(self._is(a[i], 0.0) for i in (0, 3, 4, 5))
            and self._is(d[1], 0.0) and self._is(d[2], 0.0)
            and not self._is(d[5], 0.0) and not self._is(a[1], 0.0) and not self._is(a[2], 0.0)
        ):
            return "ur"
        if (
            self._is(abs(al[0]), 90.0) and self._is(al[1], 0.0) and self._is(abs(al[2]), 90.0)
            and self._is(abs(al[3]), 90.0) and self._is(al[4], -al[3])
            and self._is(a[3], 0.0) and self._is(a[4], 0.0) and self._is(d[4], 0.0) and self._is(a[5], 0.0)
            and not self._is(a[1], 0.0) and not self._is(math.hypot(a[2], d[3]), 0.0)
        ):
            return "spherical-wrist"
        return "dls"

    # --- forward --------------------------------------------------------------------------

    def _frames(self, theta: Sequence[float]) -> list[np.ndarray]:
        """T_0_i for i = 0..6 (theta including the offsets, rad)."""
        t = np.eye(4)
        out = [t]
        for i in range(6):
            t = t @ dh_matrix(self.a_d[i], self.d_d[i], self.alpha_r[i], theta[i])
            out.append(t)
        return out

    def _theta(self, q_d: Sequence[float]) -> list[float]:
        return [math.radians(v) + o for v, o in zip(q_d, self.offset_r)]

    def flange(self, q: Sequence[float] | np.ndarray) -> np.ndarray:
        """T_0_6 (mm) for joint values in degrees."""
        return self._frames(self._theta(self._joints(q)))[-1]

    def forward(self, q: Sequence[float] | np.ndarray) -> Pose:
        t = self.flange(q)
        return Pose(t[:3, 3].copy(), quat=matrix_to_quat(t[:3, :3]))

    # --- inverse --------------------------------------------------------------------------

    def inverse(self, pose: Pose, seed: np.ndarray) -> np.ndarray:
        p = np.array(self._position(pose))
        seed_d = [float(v) for v in seed]
        seed_th = self._theta(seed_d)
        if pose.quat is None:
            r = self._frames(seed_th)[-1][:3, :3]
        else:
            q = np.asarray(pose.quat, dtype=float)
            n = float(np.linalg.norm(q))
            if q.shape != (4,) or not math.isfinite(n) or n < 1e-12:
                raise UnreachableError(f"dh-robot: pose {fmt_pose(pose)}: quat must be 4 finite numbers, not all 0")
            r = quat_to_matrix(q / n)
        if self.solver == "dls":
            return self._dls(pose, r, p, seed_th)
        cands = self._ur(r, p, seed_th) if self.solver == "ur" else self._spherical(r, p, seed_th)
        if not cands:
            raise UnreachableError(f"dh-robot: pose {fmt_pose(pose)} is out of the arm's reach")
        q_d = np.degrees(np.array(cands) - self._offset_arr)
        seed_arr = np.array(seed_d)
        q_d += 360.0 * np.round((seed_arr - q_d) / 360.0)  # each joint on the seed's turn
        return q_d[int(np.argmin(np.abs(q_d - seed_arr).sum(axis=1)))]

    def _ur(self, r: np.ndarray, p: np.ndarray, seed_th: list[float]) -> list[list[float]]:
        a2, a3 = self.a_d[1], self.a_d[2]
        d4, d6 = self.d_d[3], self.d_d[5]
        x_col, y_col = r[:, 0], r[:, 1]
        p05 = p - d6 * r[:, 2]
        rho = math.hypot(p05[0], p05[1])
        if rho < 1e-12:
            return []
        psi = math.atan2(p05[1], p05[0])
        t06 = np.eye(4)
        t06[:3, :3], t06[:3, 3] = r, p
        out = []
        for u in _asin_branches(d4 / rho):
            th1 = psi + u
            s1, c1 = math.sin(th1), math.cos(th1)
            t16 = dh_matrix_inv(self.a_d[0], self.d_d[0], self.alpha_r[0], th1) @ t06
            for th5 in _acos_branches((s1 * p[0] - c1 * p[1] - d4) / d6):
                s5 = math.sin(th5)
                if abs(s5) < SINGULAR_SIN:
                    th6 = seed_th[5]
                else:
                    th6 = math.atan2((-s1 * y_col[0] + c1 * y_col[1]) / s5, (s1 * x_col[0] - c1 * x_col[1]) / s5)
                t14 = t16 @ (
                    dh_matrix_inv(self.a_d[5], d6, self.alpha_r[5], th6)
                    @ dh_matrix_inv(self.a_d[4], self.d_d[4], self.alpha_r[4], th5)
                )
                px, py = t14[0, 3], t14[1, 3]
                for th3 in _acos_branches((px * px + py * py - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)):
                    th2 = math.atan2(py, px) - math.atan2(a3 * math.sin(th3), a2 + a3 * math.cos(th3))
                    th4 = math.atan2(t14[1, 0], t14[0, 0]) - th2 - th3
                    out.append([th1, th2, th3, th4, th5, th6])
        return out

    def _spherical(self, r: np.ndarray, p: np.ndarray, seed_th: list[float]) -> list[list[float]]:
        a, d, al = self.a_d, self.d_d, self.alpha_r
        pw = p - d[5] * (r @ np.array([0.0, math.sin(al[5]), math.cos(al[5])]))
        rho = math.hypot(pw[0], pw[1])
        s_al1 = math.copysign(1.0, al[0])
        doff = d[1] + d[2]
        if rho < 1e-12:
            return []
        psi = math.atan2(pw[1], pw[0])
        link_d = math.hypot(a[2], d[3])
        phi = math.atan2(-math.copysign(1.0, al[2]) * d[3], a[2])
        sigma = math.copysign(1.0, al[3])
        r6 = r @ _rx_t(al[5])
        out = []
        for u in _asin_branches(s_al1 * doff / rho):
            th1 = psi + u
            t01 = dh_matrix(a[0], d[0], al[0], th1)
            pw1 = dh_matrix_inv(a[0], d[0], al[0], th1) @ np.append(pw, 1.0)
            x, y = pw1[0], pw1[1]
            for gam in _acos_branches((x * x + y * y - a[1] ** 2 - link_d ** 2) / (2.0 * a[1] * link_d)):
                th3 = gam - phi
                th2 = math.atan2(y, x) - math.atan2(link_d * math.sin(gam), a[1] + link_d * math.cos(gam))
                t03 = t01 @ dh_matrix(a[1], d[1], al[1], th2) @ dh_matrix(a[2], d[2], al[2], th3)
                m = t03[:3, :3].T @ r6
                for beta in _acos_branches(m[2, 2]):
                    sb = math.sin(beta)
                    if abs(sb) < SINGULAR_SIN:
                        th4 = seed_th[3]
                        n = _ry(-beta) @ _rz(-th4) @ m
                        th6 = math.atan2(n[1, 0], n[0, 0])
                    else:
                        th4 = math.atan2(m[1, 2] / sb, m[0, 2] / sb)
                        th6 = math.atan2(m[2, 1] / sb, -m[2, 0] / sb)
                    out.append([th1, th2, th3, th4, -sigma * beta, th6])
        return out

    def _dls(self, pose: Pose, r_t: np.ndarray, p_t: np.ndarray, seed_th: list[float]) -> np.ndarray:
        th = np.array(seed_th)
        w = self._w_rot_d
        lam2 = (1e-4 * w) ** 2
        err_p = err_r = math.inf
        for _ in range(DLS_MAX_ITER):
            frames = self._frames(th)
            t = frames[-1]
            e_p = p_t - t[:3, 3]
            e_r = rotation_vector(r_t @ t[:3, :3].T)
            err_p, err_r = float(np.linalg.norm(e_p)), float(np.linalg.norm(e_r))
            if err_p < DLS_TOL_D and err_r < DLS_TOL_R:
                q_d = np.degrees(th - np.array(self.offset_r))
                seed_d = np.degrees(np.array(seed_th) - np.array(self.offset_r))
                return np.array([nearest_turn_deg(float(v), float(s)) for v, s in zip(q_d, seed_d)])
            jac = np.empty((6, 6))
            for i in range(6):
                z = frames[i][:3, 2]
                jac[:3, i] = np.cross(z, t[:3, 3] - frames[i][:3, 3])
                jac[3:, i] = w * z
            e = np.concatenate([e_p, w * e_r])
            step = np.linalg.solve(jac.T @ jac + lam2 * np.eye(6), jac.T @ e)
            biggest = float(np.max(np.abs(step)))
            if biggest > DLS_MAX_STEP_R:
                step *= DLS_MAX_STEP_R / biggest
            th = th + step
        raise UnreachableError(
            f"dh-robot: pose {fmt_pose(pose)} is out of the arm's reach (no solution near the seed: "
            f"{err_p:.3g} mm and {math.degrees(err_r):.3g} deg away after {DLS_MAX_ITER} iterations)"
        )


def _rx_t(alpha: float) -> np.ndarray:
    """Rx(alpha) transposed."""
    c, s = math.cos(alpha), math.sin(alpha)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
