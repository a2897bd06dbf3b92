"""One job through the whole motion pipeline, one call per trajectory step.

path (s -> pose) -> S-curve (s, v, a) -> driver inverse kinematics (joints) -> predictive limiter
(set speed of the next step), with the report of the contract's simulate command accumulated as it
goes. The same object runs the dry run (as fast as it can) and the real-time worker (one `step()`
per Ts): it is pure, with no I/O and no clock of its own.

- Start pose: the forward kinematics of the job's start joints, else of the given ones, else of
  `home`. The job is refused (JobError naming the move) when a move's end cannot be reached. The
  path is scanned for reachability before it runs: when a pose between targets cannot be reached,
  the motion ends with a smooth S-curve stop at the last reachable scan point and the job stops with
  a reason naming the move. Where a joint is steep (a short move turning the tool a lot, the tool
  axis passing close to the table's axis) the scan refines its probes, following the inverse
  kinematics from the left as the run does step by step, so that the limiter's preview sees the
  real slopes, and a true jump of a joint is told from a steep but continuous one.
- Singular poses are judged by time: a stretch the joints let through no faster than SINGULAR_T
  s, or a jump that is not a pole (below), ends the path 10 mm before it with a reason naming
  the move and joint; slow but legitimate stretches just run slowly.
- Stop points (sharp corners, dwells, junctions where the joints' slope steps so much that they
  would pass it only at a crawl) bring the S-curve to rest; a dwell then waits its seconds, a
  pause (a program stop) holds the run as the operator's pause does, `pause_reason` its message.
  At every standstill the limiter forgets its history: the path may leave in a new direction.
- Feed hold (`pause`), `cancel` and `halt` bring the S-curve to rest with set speed 0; the
  operator override scales the set speed, so the S-curve applies it with its jerk limit too.
- Reorientation at rest: where the path leaves a pole of the mechanism (a pose that does not
  depend on one joint, as the xyzac table's C when the tool axis is along it) the inverse
  kinematics make that joint jump to the path's new value between two close probes. A stop point
  is put there; at rest on it the joint turns from its old to its new value along its own
  jerk-limited rest-to-rest profile (an `SCurveProfile` in joint units) while the tool stands
  still, the other joints following from the inverse kinematics, slowed until they keep their
  velocity and acceleration limits; then the path goes on. A jump where the pose does depend on
  the joint stays a singular pose.
- A position stop: when the limiter holds the motion at rest before a position limit the path
  would cross, the job ends STOPPED with "position limit <joint>".
- Violations are judged as the contract says, from the commanded joint positions at every step
  (finite differences), with the machine at rest before the first step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

from printserver.config import PrinterConfig
from printserver.jobdoc import JobDoc, JobError
from printserver.motion.path import build_path
from printserver.motion.predictive_limiter import JointLimits, LimiterMode, PredictiveLimiter
from printserver.motion.scurve import SCurveProfile, SpeedZone
from printserver.worker.protocol import RunState

SCAN_D = 0.5            # mm between probes of the path (reachability, and the limiter's preview)
SINGULAR_T = 30.0       # s: a stretch the joints let through no faster than this counts as singular
REFINE_V = 1.0          # mm/s: probes a joint cannot follow at this path speed are refined ...
REFINE_T = 0.05         # s: ... until it moves no more than this long at its full speed between two
JUMP_D = 1e-6           # mm: a joint that still moves over a step's worth within this has a jump there
UNREACHABLE_BACKOFF_D = 10.0  # mm kept before the last reachable probe
VELOCITY_TOL = 1.02     # contract: more than 2 % over a velocity limit is a violation
ACCEL_TOL = 1.05        # contract: more than 5 % over an acceleration limit
STALL_T = 5.0           # s without progress (not paused, not dwelling) ends the job as stopped
POLE_LEAVE_D = 1e-4     # mm past a pole where the joint's new value is taken (the path's limit there)
POLE_XYZ_D = 1e-6       # mm: turning the joint must leave the tool point within this ...
POLE_AXIS = 1e-9        # ... and the tool axis / orientation within this, for a pole
KINK_STOP_V = 0.1       # mm/s: a junction whose kink of the joints allows less than this is a stop point
TURN_JERK = 10.0        # the reorientation's jerk: this many times the joint's acceleration limit, per s
TURN_SLOWDOWN = 0.8     # time scale per attempt while the other joints exceed their limits
TURN_TRIES = 40


def _upto(scan_s: list[float], scan_q: list[np.ndarray], end_d: float) -> tuple[list[float], list[np.ndarray]]:
    """The scan's probes up to end_d."""
    n = 0
    while n < len(scan_s) and scan_s[n] <= end_d + 1e-9:
        n += 1
    return scan_s[:n], scan_q[:n]


class RunOutcome(str, Enum):
    RUNNING = "running"
    COMPLETED = "completed"
    STOPPED = "stopped"
    CANCELED = "canceled"


@dataclass(slots=True)
class StepSample:
    """What one step commanded (deg / mm, mm/s, s)."""

    t: float
    s: float
    speed: float
    accel: float
    set_speed: float
    override_operator: float
    override_limiter: float
    joints: np.ndarray
    position: np.ndarray
    state: RunState


@dataclass(frozen=True, slots=True)
class _Pole:
    """At s mm the pose does not depend on joint `joint`, which must turn by delta there."""

    s: float
    joint: int
    delta: float


@dataclass(slots=True)
class _Turn:
    """A reorientation at rest in progress: joint `joint` from `start` along `profile`."""

    pole: _Pole
    pose: object
    start: float
    sign: float
    v_max: float
    profile: SCurveProfile


class _Request(str, Enum):
    NONE = "none"
    PAUSE = "pause"
    CANCEL = "cancel"
    HALT = "halt"


class JobRun:
    """A job on a printer, advanced one Ts per `step()`; see the module docstring."""

    def __init__(self, printer: PrinterConfig, job: JobDoc, *, driver=None, limiter: bool | None = None,
                 start_joints: Sequence[float] | None = None):
        if driver is None:
            from printserver.drivers.registry import make_driver

            driver = make_driver(printer)
        self.printer = printer
        self.job = job
        self.driver = driver
        self.step_t = printer.step_t
        joints_cfg = printer.joints
        n = len(joints_cfg)
        if job.start is not None:
            q0, where = job.start.joints, "start.joints"
        elif start_joints is not None:
            q0, where = start_joints, "start joints"
        else:
            q0, where = printer.printer.home, "printer.home"
        q0 = [float(x) for x in q0]
        if len(q0) != n:
            raise JobError.at(where, f"has {len(q0)} values for the {n} joints of printer {printer.name}")
        if not all(math.isfinite(x) for x in q0):
            raise JobError.at(where, "values must be finite numbers")
        start = driver.forward(q0)
        cart = printer.cartesian
        # The path's own zones are built at feed_max: they are the safety caps (curvature, corners,
        # dwells). The programmed feeds are feed zones of their own, which the override scales.
        unfed = job.model_copy(update={"feed": cart.feed_max,
                                       "moves": [m.model_copy(update={"feed": None}) for m in job.moves]})
        self.path = build_path(unfed, start, cart, planar=bool(getattr(driver, "planar", False)))
        self._feeds = [min(m.feed if m.feed is not None else job.feed, cart.feed_max) for m in job.moves]
        self._job_feed = min(job.feed, cart.feed_max)
        self._feed_max = float(cart.feed_max)
        self._names = [j.name for j in joints_cfg]
        end_d, self._end_reason, scan_s, scan_q = self._scan(np.array(q0, dtype=float))
        poles = self._find_poles(end_d)
        self._poles = {p.s: p for p in poles}
        self._pole_stops = [SpeedZone(p.s, p.s, 0.0) for p in poles]
        self._kink_stops: list[SpeedZone] = []
        if poles:
            # The preview must not difference across the jump: a pole probe belongs to neither side.
            keep = [i for i, s in enumerate(scan_s) if s not in self._poles]
            scan_s, scan_q = [scan_s[i] for i in keep], [scan_q[i] for i in keep]
        # The door reads the scan's joints for the position-limit rule (printserver.position_limits).
        self.scan_s, self.scan_q = scan_s, scan_q
        # Where one move meets the next, the joints' slope dq/ds may step (the limiter caps it).
        self._junctions = sorted({e for _, _, e in self.path.move_bounds()})
        self._dwell_at = {d: sec for d, sec in self.path.dwells}
        self._pause_at = dict(self.path.pauses)
        self.pause_reason: str | None = None       # why the run holds: a program stop's message
        enabled = printer.limiter.enabled if limiter is None else bool(limiter)
        self.limiter = None
        preview = False
        if enabled:
            buf = printer.limiter.soft_buffer
            self.limiter = PredictiveLimiter(
                [JointLimits.from_config(j, buf) for j in joints_cfg], cart, self.step_t,
                LimiterMode(printer.limiter.mode))
            preview = self.limiter.mode is LimiterMode.PREDICTIVE
            if preview:
                end_d = self._singular_end(end_d, scan_s, scan_q)
        # An unreachable or singular stretch ends the path early: zones beyond that end are cut off.
        feed_zones = [SpeedZone(b, e, self._feeds[i] if i >= 0 else self._job_feed, True)
                      for i, b, e in self.path.move_bounds()]
        zones = [SpeedZone(z.s_begin, min(z.s_end, end_d), z.v_max, z.feed)
                 for z in [*self.path.zones(), *self._pole_stops, *self._kink_stops, *feed_zones]
                 if z.s_begin <= end_d]
        self._zones = zones
        self._end_d = end_d
        # With nothing usable (end_d = 0) the profile is never stepped: it only reports s = 0.
        self.profile = SCurveProfile(max(end_d, 1e-6), cart.accel, cart.jerk, self.step_t, zones)
        if self.limiter is not None:
            self._limiter_caps(1.0)
            if preview:
                self.limiter.set_preview(*_upto(scan_s, scan_q, end_d), self._junctions)
        self._lo = [j.lower if j.lower is not None else -math.inf for j in joints_cfg]
        self._hi = [j.upper if j.upper is not None else math.inf for j in joints_cfg]
        # The contract's thresholds of a violation.
        self._v_tol = [j.velocity * VELOCITY_TOL for j in joints_cfg]
        self._a_tol = [j.acceleration * ACCEL_TOL for j in joints_cfg]
        self._inv_t = 1.0 / self.step_t
        self.start_joints = tuple(q0)
        self._q = q0
        self._seed = np.array(q0)      # the last commanded joints, as the driver takes its seed
        self._qv = [0.0] * n           # finite-difference velocity of the last step
        self._min = list(q0)
        self._max = list(q0)
        self._peak_v = [0.0] * n
        self._peak_a = [0.0] * n
        self._viol = {"position": 0, "velocity": 0, "acceleration": 0}
        self._allowed = math.inf  # the first step knows nothing yet: the desired speed
        self._operator = 1.0
        self._request = _Request.NONE
        self._halt_reason: str | None = None
        self._dwell_left: float | None = None
        self._served: set[float] = set()
        self._turned: set[float] = set()
        self._turn: _Turn | None = None
        self._still_t = 0.0
        self.outcome = RunOutcome.RUNNING
        self.stop_reason: str | None = None
        self.t = 0.0
        self.steps = 0
        self.last: StepSample | None = None

    # -- construction helpers --------------------------------------------------------------------

    def _scan(self, q0: np.ndarray) -> tuple[float, str | None, list[float], list[np.ndarray]]:
        """Probe the inverse kinematics along the path; where it fails, the run must end before.

        Returns the usable length, the stop reason (None when the whole path is reachable) and the
        probes (s and joints) up to the last reachable one. A move's end that cannot be reached
        refuses the job.
        """
        from printserver.drivers.base import UnreachableError

        path = self.path
        length = path.length_d
        ends = sorted({e for _, _, e in path.move_bounds()})
        # Move ends and stop points are probed exactly (the preview is not differenced across a
        # stop); grid probes next to them would make finite differences of rounding errors.
        must = np.unique([*ends, *(z.s_begin for z in path.zones() if z.v_max == 0.0)])
        grid = np.arange(0.0, length, SCAN_D)
        k = np.clip(np.searchsorted(must, grid), 1, len(must) - 1) if len(must) > 1 else np.zeros(len(grid), int)
        near = np.minimum(np.abs(grid - must[k]), np.abs(grid - must[k - 1] if len(must) > 1 else np.inf))
        probes = np.unique(np.concatenate([grid[near > 1e-3], must]))
        q = q0
        last_ok = 0.0
        seen_s: list[float] = []
        seen_q: list[np.ndarray] = []
        v_lim = np.array([j.velocity for j in self.printer.joints])
        self._jumps = []
        for s in probes:
            s = float(s)
            try:
                q_new = np.asarray(self.driver.inverse(path.pose(s), q), dtype=float)
                if seen_s and self._steep(seen_q[-1], q_new, s - seen_s[-1], v_lim) >= 0:
                    pts: list[tuple[float, np.ndarray]] = []
                    self._refine(seen_s[-1], seen_q[-1], s, q_new, v_lim, pts)
                    for s_r, q_r in self._coarsen(seen_s[-1], seen_q[-1], pts, v_lim):
                        seen_s.append(s_r)
                        seen_q.append(q_r)
                else:
                    seen_s.append(s)
                    seen_q.append(q_new)
                q = seen_q[-1]
            except UnreachableError as e:
                idx = path.move_index(min(s, length))
                move_end = next((e2 for i, _, e2 in path.move_bounds() if i == idx and e2 >= s), None)
                name = "the approach move" if idx < 0 else f"moves[{idx}]"
                if move_end is not None and math.isclose(move_end, s, abs_tol=1e-9):
                    raise JobError.at(f"moves[{idx}].to" if idx >= 0 else "start",
                                      f"the mechanism cannot reach this target: {e}") from None
                # The target itself may still be reachable: probe it to tell the two cases apart.
                if move_end is not None:
                    try:
                        self.driver.inverse(path.pose(move_end), q)
                    except UnreachableError as e2:
                        raise JobError.at(f"moves[{idx}].to" if idx >= 0 else "start",
                                          f"the mechanism cannot reach this target: {e2}") from None
                # Next to the edge of the workspace the mechanism is near a singularity, where
                # joint rates blow up: the stop comes a few probes earlier.
                # (None of it usable: the job ends where it starts, without a step.)
                return (max(0.0, last_ok - UNREACHABLE_BACKOFF_D),
                        f"unreachable pose in {name} at s = {s:.1f} mm: {e}", seen_s, seen_q)
            last_ok = s
        return length, None, seen_s, seen_q

    @staticmethod
    def _steep(qa: np.ndarray, qb: np.ndarray, ds: float, v_lim: np.ndarray) -> int:
        """The joint that moves between two probes ds apart more than REFINE_T at its full speed
        and faster than a path speed of REFINE_V lets it (the most such), or -1."""
        t = np.abs(qb - qa) / v_lim
        j = int(np.argmax(t))
        return j if t[j] > REFINE_T and t[j] * REFINE_V > ds else -1

    def _refine(self, a: float, qa: np.ndarray, b: float, qb: np.ndarray, v_lim: np.ndarray,
                out: list[tuple[float, np.ndarray]]) -> None:
        """Probes in (a, b] where the joints are steep, appended to out, the inverse kinematics
        followed from the left (seeded by the last probe) as the run follows them step by step.

        A steep but continuous q(s) moves less and less as the interval halves; a jump does not:
        where a joint still moves more than a step at its full speed within JUMP_D it is recorded
        in `_jumps` (the run cannot follow it at any speed unless the path leaves a pole there).
        """
        from printserver.drivers.base import UnreachableError

        j = self._steep(qa, qb, b - a, v_lim)
        if j < 0:
            out.append((b, qb))
            return
        if b - a <= JUMP_D:
            if abs(qb[j] - qa[j]) > v_lim[j] * self.step_t:
                self._jumps.append((a, b, j, qa))
            out.append((b, qb))
            return
        m = 0.5 * (a + b)
        try:
            qm = np.asarray(self.driver.inverse(self.path.pose(m), qa), dtype=float)
        except UnreachableError:
            # Between two reachable probes: the mechanism cannot follow the path there.
            self._jumps.append((a, b, j, qa))
            out.append((b, qb))
            return
        self._refine(a, qa, m, qm, v_lim, out)
        qm = out[-1][1]
        try:
            qb = np.asarray(self.driver.inverse(self.path.pose(b), qm), dtype=float)
        except UnreachableError:
            pass
        self._refine(m, qm, b, qb, v_lim, out)

    def _coarsen(self, a: float, qa: np.ndarray, pts: list[tuple[float, np.ndarray]],
                 v_lim: np.ndarray) -> list[tuple[float, np.ndarray]]:
        """The refined probes that are needed: one whose neighbours would not be steep apart is
        dropped. Bisecting towards a jump leaves probes ever closer to it on its smooth side,
        where the joints' finite differences would be rounding noise (acos next to a pole)."""
        kept: list[tuple[float, np.ndarray]] = []
        s0, q0 = a, qa
        for k, (s_k, q_k) in enumerate(pts[:-1]):
            s1, q1 = pts[k + 1]
            if self._steep(q0, q1, s1 - s0, v_lim) >= 0:
                kept.append((s_k, q_k))
                s0, q0 = s_k, q_k
        kept.append(pts[-1])
        return kept

    def _find_poles(self, end_d: float) -> list[_Pole]:
        """The jumps of the scan where the path leaves a pole: the pose at the jump's first probe
        is the same with the joint at its new value, within POLE_XYZ_D and POLE_AXIS. The other
        jumps stay in `_jumps`: singular poses."""
        poles: list[_Pole] = []
        rest = []
        for jump in self._jumps:
            a, b, j, qa = jump
            pole = self._pole_at(a, b, qa, j) if a < end_d else None
            if pole is not None:
                poles.append(pole)
            else:
                rest.append(jump)
        self._jumps = rest
        return poles

    def _pole_at(self, s: float, s_next: float, q: np.ndarray, j: int) -> _Pole | None:
        from printserver.drivers.base import UnreachableError

        drv = self.driver
        try:
            target = float(drv.inverse(self.path.pose(s + min(POLE_LEAVE_D, 0.5 * (s_next - s))), q)[j])
            seed = np.array(q, dtype=float)
            seed[j] = target
            turned = drv.inverse(self.path.pose(s), seed)
        except UnreachableError:
            return None
        if abs(target - q[j]) <= 1e-9 or abs(float(turned[j]) - target) > 1e-9:
            return None
        before, after = drv.forward(q), drv.forward(turned)
        if np.linalg.norm(before.xyz - after.xyz) > POLE_XYZ_D:
            return None
        for name in ("axis", "quat"):
            a, b = getattr(before, name, None), getattr(after, name, None)
            if a is None and b is None:
                continue
            if a is None or b is None:
                return None
            a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
            # A quaternion and its negative are the same orientation.
            err = min(np.linalg.norm(a - b), np.linalg.norm(a + b)) if name == "quat" else np.linalg.norm(a - b)
            if err > POLE_AXIS:
                return None
        return _Pole(s, j, target - float(q[j]))

    def _plan_turn(self, pole: _Pole) -> _Turn | str:
        """The reorientation at the pole from the joints as commanded now, slowed in time until
        every other joint keeps its velocity and acceleration limits; or why it cannot be done."""
        cfg = self.printer.joints
        j = pole.joint
        pose = self.path.pose(pole.s)
        start = float(self._seed[j])
        sign = 1.0 if pole.delta > 0.0 else -1.0
        length = abs(pole.delta)
        v, acc = cfg[j].velocity, cfg[j].acceleration
        inv = self._inv_t
        for _ in range(TURN_TRIES):
            prof = SCurveProfile(length, acc, TURN_JERK * acc, self.step_t, [SpeedZone(0.0, length, v)])
            q_prev = np.array(self._q, dtype=float)
            qv_prev = np.array(self._qv, dtype=float)
            seed = np.array(self._seed, dtype=float)
            fast = False
            while not prof.done:
                seed[j] = start + sign * prof.step(v).s
                q = self.driver.inverse(pose, seed)
                seed = q
                qv = (q - q_prev) * inv
                qa = (qv - qv_prev) * inv
                for i, jc in enumerate(cfg):
                    if i == j:
                        continue
                    lo = jc.lower if jc.lower is not None else -math.inf
                    hi = jc.upper if jc.upper is not None else math.inf
                    if not lo <= q[i] <= hi:
                        return (f"reorientation at s = {pole.s:.1f} mm: turning {self._names[j]} to "
                                f"{start + pole.delta:.4f} takes {jc.name} beyond its position limits")
                    if abs(qv[i]) > jc.velocity or abs(qa[i]) > jc.acceleration:
                        fast = True
                if fast:
                    break
                q_prev, qv_prev = q, qv
            if not fast:
                return _Turn(pole, pose, start, sign, v,
                             SCurveProfile(length, acc, TURN_JERK * acc, self.step_t, [SpeedZone(0.0, length, v)]))
            v, acc = v * TURN_SLOWDOWN, acc * TURN_SLOWDOWN ** 2
        return (f"reorientation at s = {pole.s:.1f} mm: the other joints cannot follow "
                f"{self._names[j]} within their limits")

    def _turn_step(self, holding: bool) -> StepSample:
        """One Ts of the reorientation at rest (a hold brakes the turning joint to rest)."""
        tr = self._turn
        st = tr.profile.step(0.0 if holding else tr.v_max)
        seed = np.array(self._seed, dtype=float)
        seed[tr.pole.joint] = tr.start + tr.sign * st.s
        q_arr = self.driver.inverse(tr.pose, seed)
        self._seed = q_arr
        self.t += self.step_t
        self.steps += 1
        self._account(q_arr.tolist())
        self._still_t = 0.0
        at_rest = st.v == 0.0 and st.a == 0.0
        if tr.profile.done:
            self._turned.add(tr.pole.s)
            self._turn = None
            if self.limiter is not None:
                s = self.profile.state.s
                self._leave_rest(s, q_arr.tolist(), self._desired(s))
        elif at_rest and self._request is _Request.CANCEL:
            self._finish(RunOutcome.CANCELED, "canceled")
        elif at_rest and self._request is _Request.HALT:
            self._finish(RunOutcome.STOPPED, self._halt_reason)
        lim = self.limiter
        self.last = StepSample(self.t, self.profile.state.s, 0.0, 0.0, 0.0, self._operator,
                               lim.override if lim is not None else 1.0, q_arr, tr.pose.xyz,
                               self._run_state(holding, at_rest))
        return self.last

    def _singular_end(self, end_d: float, scan_s: list[float], scan_q: list[np.ndarray]) -> float:
        """A stretch that no reasonable speed gets through with the joints inside their limits (a
        singular pose, paper section 5) ends the path before it, with a reason naming the move and
        joint.

        What counts is time, not speed: a 0.5 mm move that turns the tool axis by 40 deg needs a
        tenth of a mm/s and four seconds, which is what the program asks for. A stretch is singular
        when it takes longer than SINGULAR_T at the speed the joints allow, or where a joint jumps
        (the scan's refinement found q(s) discontinuous there: no speed is slow enough).
        Returns the usable length.
        """
        lim = self.limiter
        lim.set_caps([(z.s_begin, z.v_max) for z in [*self.path.zones(), *self._pole_stops] if z.s_begin <= end_d]
                     + [(end_d, 0.0)])
        worst: tuple[float, int, str] | None = None
        for a, _, j, _ in self._jumps:
            if a < end_d:
                worst = (a, j, f"jumps at s = {a:.4f} mm (no speed is slow enough)")
                break
        caps = lim.set_preview(*_upto(scan_s, scan_q, end_d), self._junctions)
        # A junction the joints pass only at a crawl (their slope steps, v <= qddot Ts / |dq'|)
        # is a stop: at rest the kink costs nothing, and the S-curve's acceleration just after it
        # would add to the kink's within the same step.
        self._kink_stops = [SpeedZone(c.s_begin, c.s_begin, 0.0) for c in caps
                            if c.s_begin == c.s_end and c.v_max < KINK_STOP_V]
        for c in caps:
            # Next to a jump the preview's curvature bound makes the probes around it slow too:
            # the jump is the reason.
            if worst is not None and c.s_begin >= worst[0] - 2.0 * SCAN_D:
                break
            t_d = (c.s_end - c.s_begin) / c.v_max if c.v_max > 0.0 else math.inf
            if t_d > SINGULAR_T:
                worst = (c.s_begin, c.joint, f"exceeds its {c.kind.value} limit at any speed above {c.v_max:.3g} "
                                             f"mm/s ({t_d:.0f} s for {c.s_end - c.s_begin:.2f} mm)")
                break
        if worst is None:
            return end_d
        where, j, why = worst
        idx = self.path.move_index(where)
        name = "the approach move" if idx < 0 else f"moves[{idx}]"
        self._end_reason = f"singular pose in {name} at s = {where:.1f} mm: {self._names[j]} {why}"
        return max(0.0, where - UNREACHABLE_BACKOFF_D)

    def _limiter_caps(self, scale: float) -> None:
        """The S-curve's caps as they are at this override, for the limiter to plan with."""
        caps = [(z.s_begin, z.v_max * scale if z.feed else z.v_max) for z in self._zones]
        self.limiter.set_caps(caps + [(self._end_d, 0.0)])

    # -- commands ----------------------------------------------------------------------------------

    @property
    def progress(self) -> float:
        return min(1.0, self.profile.state.s / self.path.length_d)

    def pause(self) -> None:
        if self._request is _Request.NONE:
            self._request = _Request.PAUSE

    def resume(self) -> None:
        if self._request is _Request.PAUSE:
            self._request = _Request.NONE
            self.pause_reason = None

    def cancel(self) -> None:
        if self._request is not _Request.HALT:
            self._request = _Request.CANCEL

    def halt(self, reason: str) -> None:
        self._request = _Request.HALT
        self._halt_reason = reason

    def set_override(self, feed: float) -> None:
        """The operator's feed override (0 to 2): it scales every programmed feed, above it too, up
        to the printer's feed_max and every safety cap; 0 holds the motion (by the set speed)."""
        if not (isinstance(feed, (int, float)) and math.isfinite(feed) and 0.0 <= feed <= 2.0):
            raise ValueError(f"the operator's feed override must be a number from 0 to 2, got {feed!r}")
        self._operator = float(feed)
        if feed > 0.0 and feed != self.profile.feed_scale:
            self.profile.set_feed_scale(float(feed))
            if self.limiter is not None:
                self._limiter_caps(float(feed))

    # -- the step ------------------------------------------------------------------------------------

    def _desired(self, s: float) -> float:
        idx = self.path.move_index(s)
        feed = self._feeds[idx] if idx >= 0 else self._job_feed
        return min(feed * self._operator, self._feed_max)

    def step(self) -> StepSample:
        if self.outcome is not RunOutcome.RUNNING:
            return self.last  # type: ignore[return-value]
        if self._end_d <= 0.0:
            # An unreachable or singular stretch right at the start: any step would jump there.
            self._finish(RunOutcome.STOPPED, self._end_reason)
            return self._rest_sample()
        prof = self.profile
        st = prof.state
        dt = self.step_t
        holding = self._request is not _Request.NONE
        v_des = self._desired(st.s)
        lim = self.limiter
        # The limiter's set speed may lie above a desired speed that just dropped: it eases the
        # S-curve down at what the joints can take (a hold, an override of 0).
        v_set = self._allowed if lim is not None and self._allowed < math.inf else v_des
        dwelling = False
        rest = prof.resting_at_point
        if rest is not None and rest.s_begin in self._dwell_at and rest.s_begin not in self._served:
            if self._dwell_left is None:
                self._dwell_left = self._dwell_at[rest.s_begin]
            self._dwell_left -= dt
            dwelling = True
            if self._dwell_left <= 1e-12:
                self._served.add(rest.s_begin)
                self._dwell_left = None
        if rest is not None and not dwelling and rest.s_begin in self._pause_at:
            # A program stop: once there, the run holds as for the operator's pause, until resumed.
            self.pause()
            self.pause_reason = self._pause_at.pop(rest.s_begin)
            holding = True
        if rest is not None and not dwelling and self._turn is None and not holding:
            pole = self._poles.get(rest.s_begin)
            if pole is not None and pole.s not in self._turned:
                turn = self._plan_turn(pole)
                if isinstance(turn, str):
                    self._end_reason = turn
                    self._finish(RunOutcome.STOPPED, turn)
                    return self.last if self.last is not None else self._rest_sample()
                self._turn = turn
        if self._turn is not None:
            return self._turn_step(holding)
        if dwelling or (holding and lim is None):
            v_set = 0.0
        if holding:
            v_des = 0.0
        s_before = st.s
        st = prof.step(v_set)
        self.t += dt
        self.steps += 1
        pose = self.path.pose(st.s)
        # The driver's fresh array is the sample's and the next seed; the list is for the
        # per-joint arithmetic (plain floats are cheaper than numpy on a handful of joints).
        q_arr = self.driver.inverse(pose, self._seed)
        self._seed = q_arr
        q = q_arr.tolist()
        if lim is not None:
            self._allowed = lim.update(st.s, st.v, st.a, q, v_des)
        self._account(q)
        at_rest = st.v == 0.0 and st.a == 0.0
        if at_rest:
            if lim is not None and lim.position_hold and not prof.done:
                self._finish(RunOutcome.STOPPED, lim.reason)
            elif self._request is _Request.CANCEL:
                self._finish(RunOutcome.CANCELED, "canceled")
            elif self._request is _Request.HALT:
                self._finish(RunOutcome.STOPPED, self._halt_reason)
            elif prof.done:
                if self._end_reason is None:
                    self._finish(RunOutcome.COMPLETED, None)
                else:
                    self._finish(RunOutcome.STOPPED, self._end_reason)
            if lim is not None:
                self._leave_rest(st.s, q, v_des)
        if st.s > s_before or holding or dwelling or self._operator == 0.0:
            self._still_t = 0.0
        else:
            self._still_t += dt
            if self._still_t >= STALL_T and self.outcome is RunOutcome.RUNNING:
                why = lim.reason if lim is not None and lim.reason else "no progress"
                self._finish(RunOutcome.STOPPED, f"stalled: {why}")
        self.last = StepSample(
            self.t, st.s, st.v, st.a, v_set, self._operator,
            lim.override if lim is not None else 1.0,
            q_arr, pose.xyz, self._run_state(holding, at_rest))
        return self.last

    def _leave_rest(self, s: float, q: list[float], v_des: float) -> None:
        """At rest the path may leave in a new direction, on steeper joints (a corner, the way out
        of a turn at a pole): the set speed for leaving comes from the limiter after it forgot the
        way in."""
        self.limiter.forget()
        if self.outcome is RunOutcome.RUNNING:
            self._allowed = self.limiter.update(s, 0.0, 0.0, q, v_des)

    def _run_state(self, holding: bool, at_rest: bool) -> RunState:
        if self._request is _Request.PAUSE and at_rest:
            return RunState.PAUSED
        return RunState.STOPPING if holding else RunState.PROCESSING

    def _rest_sample(self) -> StepSample:
        """The sample of a job that ends before its first step: the machine where it stands."""
        self.last = StepSample(self.t, self.profile.state.s, 0.0, 0.0, 0.0, self._operator, 1.0,
                               np.array(self._seed), self.driver.forward(self._seed).xyz, RunState.PROCESSING)
        return self.last

    def _finish(self, outcome: RunOutcome, reason: str | None) -> None:
        self.outcome = outcome
        self.stop_reason = reason

    def _account(self, q: list[float]) -> None:
        inv = self._inv_t
        qp, qv = self._q, self._qv
        lo, hi, vmax, amax = self._lo, self._hi, self._v_tol, self._a_tol
        mn, mx, pv, pa, viol = self._min, self._max, self._peak_v, self._peak_a, self._viol
        for i, (x, x0, v0, lo_i, hi_i, v_tol, a_tol) in enumerate(zip(q, qp, qv, lo, hi, vmax, amax)):
            v = (x - x0) * inv
            acc = (v - v0) * inv
            qv[i] = v
            if x < mn[i]:
                mn[i] = x
            if x > mx[i]:
                mx[i] = x
            if x < lo_i or x > hi_i:
                viol["position"] += 1
            if v < 0.0:
                v = -v
            if acc < 0.0:
                acc = -acc
            if v > pv[i]:
                pv[i] = v
            if acc > pa[i]:
                pa[i] = acc
            if v > v_tol:
                viol["velocity"] += 1
            if acc > a_tol:
                viol["acceleration"] += 1
        self._q = q

    # -- the report ----------------------------------------------------------------------------------

    def report(self) -> dict:
        joints = []
        for i, j in enumerate(self.printer.joints):
            joints.append({
                "name": j.name, "min": round(self._min[i], 6), "max": round(self._max[i], 6),
                "peak_velocity": round(self._peak_v[i], 6), "peak_acceleration": round(self._peak_a[i], 6),
                "lower": j.lower, "upper": j.upper, "velocity": j.velocity, "acceleration": j.acceleration,
            })
        lim = self.limiter
        return {
            "completed": self.outcome is RunOutcome.COMPLETED,
            "stop_reason": self.stop_reason,
            "duration_s": round(self.t, 6),
            "distance_mm": round(self.profile.state.s, 6),
            "violations": dict(self._viol),
            "joints": joints,
            "limiter": {
                "pulses": lim.pulses if lim is not None else 0,
                "enabled": lim is not None,
                "mode": lim.mode.value if lim is not None else None,
                "soft_buffer": self.printer.limiter.soft_buffer,
            },
            "outcome": self.outcome.value,
            "printer": self.printer.name,
            "steps": self.steps,
            "path_length_mm": round(self.path.length_d, 6),
        }
