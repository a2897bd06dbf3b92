"""One job through the whole motion pipeline, one call per trajectory step.

A feed plan (printserver.motion.feed_plan: the path, the reachability scan, the time-optimal speed
along s) -> S-curve following the plan's speed zones (s, v, a) -> driver inverse kinematics
(joints) -> predictive limiter, the runtime guard (set speed of the next step), with the report of
the contract's simulate command accumulated as it goes. The same object runs the dry run (as fast
as it can) and the real-time worker (one `step()` per Ts): it is pure, with no I/O and no clock of
its own, and it only steps: the plan is made once, before, and handed in with the driver.

- The plan ends the motion early where the path cannot be followed (an unreachable pose, a
  singular stretch, a joint leaving its range): a smooth S-curve stop there, and the job stops
  with the plan's typed reason.
- Stop points (sharp corners, dwells, pauses, junctions the joints would pass only at a crawl)
  bring the S-curve to rest; a dwell then waits its seconds, a pause (a program stop) holds the
  run as the operator's pause does, `pause_reason` its message. At every standstill the limiter
  forgets its history: the path may leave in a new direction.
- Feed hold (`pause`), `cancel` and `halt` bring the S-curve to rest with set speed 0; the
  operator override scales the set speed, so the S-curve applies it with its jerk limit too.
- Reorientation at rest: where the path leaves a pole of the mechanism (a pose that does not
  depend on one joint, as the xyzac table's C when the tool axis is along it) the inverse
  kinematics make that joint jump to the path's new value between two close probes. The plan puts
  a stop point there; at rest on it the joint turns from its old to its new value along its own
  jerk-limited rest-to-rest profile (an `SCurveProfile` in joint units) while the tool stands
  still, the other joints following from the inverse kinematics, slowed until they keep their
  velocity and acceleration limits; then the path goes on.
- A position stop: when the limiter holds the motion at rest before a position limit the path
  would cross, the job ends STOPPED with the joint's position limit as its reason.
- Violations are judged as the contract says, from the commanded joint positions at every step
  (finite differences), with the machine at rest before the first step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numba
import numpy as np

from printserver.drivers.base import Driver
from printserver.motion.feed_plan import FeedPlan, Pole
from printserver.motion.pose import Pose
from printserver.motion.predictive_limiter import JointLimits, LimiterMode, PredictiveLimiter
from printserver.motion.run_state import RunOutcome, RunState, StopKind, StopReason
from printserver.motion.scurve import SCurveProfile, SpeedZone

VELOCITY_TOL = 1.02  # contract: more than 2 % over a velocity limit is a violation
ACCEL_TOL = 1.05  # contract: more than 5 % over an acceleration limit
STALL_T = 5.0  # s without progress (not paused, not dwelling) ends the job as stopped
TURN_JERK = 10.0  # the reorientation's jerk: this many times the joint's acceleration limit, per s
TURN_SLOWDOWN = 0.8  # time scale per attempt while the other joints exceed their limits
TURN_TRIES = 40
# the rows of JobRun._tally, a column per joint: the last commanded joints, their finite-difference
# velocity, their extremes and peaks, and the limits they are checked against
_Q, _QV, _MIN, _MAX, _PEAK_V, _PEAK_A, _LO, _HI, _V_TOL, _A_TOL = range(10)
_F64 = np.dtype(np.float64)  # a dtype compares with a dtype at half the cost of with a scalar type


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


@dataclass(slots=True)
class _Turn:
    """A reorientation at rest in progress: joint `joint` from `start` along `profile`."""

    pole: Pole
    pose: Pose
    start: float
    sign: float
    v_max: float
    profile: SCurveProfile


_CANCELED = StopReason(StopKind.CANCELED, "canceled")


class _Request(str, Enum):
    NONE = "none"
    PAUSE = "pause"
    CANCEL = "cancel"
    HALT = "halt"


class JobRun:
    """A job on a printer, advanced one Ts per `step()`; see the module docstring."""

    def __init__(self, plan: FeedPlan, driver: Driver):
        printer = plan.printer
        self.plan = plan
        self.printer = printer
        self.driver = driver
        self.path = plan.path
        self.step_t = printer.step_t
        joints_cfg = printer.joints
        n = len(joints_cfg)
        cart = printer.cartesian
        self._feeds = plan.feeds
        self._job_feed = plan.job_feed
        self._feed_max = float(cart.feed_max)
        self._names = [j.name for j in joints_cfg]
        self._end_reason = plan.end_reason
        self._poles = {p.s: p for p in plan.poles}
        # Dwells and pauses at one point add up: G4 then M0 waits, then holds; two M0s hold twice.
        self._dwell_at: dict[float, float] = {}
        for d, sec in self.path.dwells:
            self._dwell_at[d] = self._dwell_at.get(d, 0.0) + sec
        self._pause_at: dict[float, list[str | None]] = {}
        for d, message in self.path.pauses:
            self._pause_at.setdefault(d, []).append(message)
        self.pause_reason: str | None = None  # why the run holds: a program stop's message
        self._zones = plan.zones
        self._end_d = end_d = plan.end_d
        # With nothing usable (end_d = 0) the profile is never stepped: it only reports s = 0.
        self.profile = SCurveProfile(max(end_d, 1e-6), cart.accel, cart.jerk, self.step_t, self._zones)
        self.limiter: PredictiveLimiter | None = None
        if plan.limiter:
            buf = printer.limiter.soft_buffer
            self.limiter = PredictiveLimiter(
                [JointLimits.from_config(j, buf) for j in joints_cfg],
                cart,
                self.step_t,
                LimiterMode(printer.limiter.mode),
            )
        # A plan with pieces keeps every joint by itself; without, the limiter guards the run (and
        # only then needs the caps and the scan ahead: a big job's are seconds to take in).
        self._guarding = not plan.pieces and self.limiter is not None
        if self._guarding and self.limiter is not None:
            self._limiter_caps(1.0)
            if self.limiter.mode is LimiterMode.PREDICTIVE:
                # Where it guards, the limiter sees the scan ahead: a narrow feature of q(s) (the
                # tool axis passing a pole) cannot be extrapolated from past samples in time.
                self.limiter.set_preview(plan.scan_s, plan.scan_q, plan.junctions)
        self._rises: list[tuple[float, float]] = []
        self._enter(0.0)
        q0 = list(plan.start_joints)
        self.start_joints = plan.start_joints
        self._seed = np.array(q0)  # the last commanded joints, as the driver takes its seed
        # Per joint, the rows of `_tally` (see there); the contract's thresholds of a violation.
        lo = [j.lower if j.lower is not None else -math.inf for j in joints_cfg]
        hi = [j.upper if j.upper is not None else math.inf for j in joints_cfg]
        v_tol = [j.velocity * VELOCITY_TOL for j in joints_cfg]
        a_tol = [j.acceleration * ACCEL_TOL for j in joints_cfg]
        self._tally = np.array([q0, [0.0] * n, q0, q0, [0.0] * n, [0.0] * n, lo, hi, v_tol, a_tol], dtype=float)
        self._viol = np.zeros(3, dtype=np.int64)  # position, velocity, acceleration
        self._inv_t = 1.0 / self.step_t
        self._allowed = math.inf  # the first step knows nothing yet: the desired speed
        self._operator = 1.0
        self._request = _Request.NONE
        self._halt_reason: StopReason | None = None
        self._dwell_left: float | None = None
        self._served: set[float] = set()
        self._turned: set[float] = set()
        self._turn: _Turn | None = None
        self._still_t = 0.0
        self.outcome = RunOutcome.RUNNING
        self.stop: StopReason | None = None
        self.t = 0.0
        self.steps = 0
        self.last: StepSample | None = None

    @property
    def stop_reason(self) -> str | None:
        """The stop's reason as the report says it."""
        return None if self.stop is None else str(self.stop)

    def _plan_turn(self, pole: Pole) -> _Turn | StopReason:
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
            q_prev = self._tally[_Q].copy()
            qv_prev = self._tally[_QV].copy()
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
                        return StopReason(
                            StopKind.REORIENTATION,
                            f"reorientation at s = {pole.s:.1f} mm: turning {self._names[j]} to "
                            f"{start + pole.delta:.4f} takes {jc.name} beyond its position limits",
                            jc.name,
                        )
                    if abs(qv[i]) > jc.velocity or abs(qa[i]) > jc.acceleration:
                        fast = True
                if fast:
                    break
                q_prev, qv_prev = q, qv
            if not fast:
                return _Turn(
                    pole,
                    pose,
                    start,
                    sign,
                    v,
                    SCurveProfile(length, acc, TURN_JERK * acc, self.step_t, [SpeedZone(0.0, length, v)]),
                )
            v, acc = v * TURN_SLOWDOWN, acc * TURN_SLOWDOWN**2
        return StopReason(
            StopKind.REORIENTATION,
            f"reorientation at s = {pole.s:.1f} mm: the other joints "
            f"cannot follow {self._names[j]} within their limits",
            self._names[j],
        )

    def _turn_step(self, holding: bool) -> StepSample:
        """One Ts of the reorientation at rest (a hold brakes the turning joint to rest)."""
        tr = self._turn
        assert tr is not None
        st = tr.profile.step(0.0 if holding else tr.v_max)
        seed = np.array(self._seed, dtype=float)
        seed[tr.pole.joint] = tr.start + tr.sign * st.s
        q_arr = self._inverse(tr.pose, seed)
        self._seed = q_arr
        self.t += self.step_t
        self.steps += 1
        _account(q_arr, self._tally, self._viol, self._inv_t)
        self._still_t = 0.0
        at_rest = st.v == 0.0 and st.a == 0.0
        if tr.profile.done:
            self._turned.add(tr.pole.s)
            self._turn = None
            s = self.profile.state.s
            self._leave_rest(s, q_arr.tolist(), self._desired(s))
        elif at_rest and self._request is _Request.CANCEL:
            self._finish(RunOutcome.CANCELED, _CANCELED)
        elif at_rest and self._request is _Request.HALT:
            self._finish(RunOutcome.STOPPED, self._halt_reason)
        lim = self.limiter if self._guarding else None
        override = lim.override if lim is not None else 1.0
        return self._standing(override, q_arr, tr.pose.xyz, self._run_state(holding, at_rest))

    def _limiter_caps(self, scale: float) -> None:
        """The S-curve's caps as they are at this override, for the limiter to plan with."""
        caps = [(z.s_begin, z.v_max * scale if z.feed else z.v_max) for z in self._zones]
        if self.limiter is not None:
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

    def halt(self, reason: StopReason) -> None:
        """Bring the motion to rest and end it stopped, for `reason`."""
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
            if self._guarding:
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
        lim = self.limiter if self._guarding else None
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
        if rest is not None and not dwelling and not holding and rest.s_begin in self._pause_at:
            # A program stop: once there, the run holds as for the operator's pause, until resumed.
            self.pause()
            waiting = self._pause_at[rest.s_begin]
            self.pause_reason = waiting.pop(0)
            if not waiting:
                del self._pause_at[rest.s_begin]
            holding = True
        if rest is not None and not dwelling and self._turn is None and not holding:
            pole = self._poles.get(rest.s_begin)
            if pole is not None and pole.s not in self._turned:
                turn = self._plan_turn(pole)
                if isinstance(turn, StopReason):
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
        while self._rises and st.s >= self._rises[-1][0]:
            prof.raise_accel(self._rises.pop()[1])
        self.t += dt
        self.steps += 1
        pose = self.path.pose(st.s)
        # The driver's fresh array is the sample's and the next seed; the limiter takes a list
        # (plain floats are cheaper than numpy for its per-joint arithmetic).
        q_arr = self._inverse(pose, self._seed)
        self._seed = q_arr
        if lim is not None:
            self._allowed = lim.update(st.s, st.v, st.a, q_arr.tolist(), v_des)
        _account(q_arr, self._tally, self._viol, self._inv_t)
        at_rest = st.v == 0.0 and st.a == 0.0
        if at_rest:
            if lim is not None and lim.position_hold and not prof.done:
                joint = self._names[lim.binding.joint]
                self._finish(
                    RunOutcome.STOPPED,
                    StopReason(StopKind.POSITION_LIMIT, lim.reason or f"position limit {joint}", joint),
                )
            elif self._request is _Request.CANCEL:
                self._finish(RunOutcome.CANCELED, _CANCELED)
            elif self._request is _Request.HALT:
                self._finish(RunOutcome.STOPPED, self._halt_reason)
            elif prof.done:
                if self._end_reason is None:
                    self._finish(RunOutcome.COMPLETED, None)
                else:
                    self._finish(RunOutcome.STOPPED, self._end_reason)
            self._leave_rest(st.s, q_arr.tolist(), v_des)
        if st.s > s_before or holding or dwelling or self._operator == 0.0:
            self._still_t = 0.0
        else:
            self._still_t += dt
            if self._still_t >= STALL_T and self.outcome is RunOutcome.RUNNING:
                why = lim.reason if lim is not None else None
                who = self._names[lim.binding.joint] if lim is not None and why else None
                self._finish(RunOutcome.STOPPED, StopReason(StopKind.STALLED, f"stalled: {why or 'no progress'}", who))
        self.last = StepSample(
            self.t,
            st.s,
            st.v,
            st.a,
            v_set,
            self._operator,
            lim.override if lim is not None else 1.0,
            q_arr,
            pose.xyz,
            self._run_state(holding, at_rest),
        )
        return self.last

    def _leave_rest(self, s: float, q: list[float], v_des: float) -> None:
        """At rest the path may leave in a new direction, on steeper joints (a corner, the way out
        of a turn at a pole): the plan says whether the stretch ahead needs the guard, and its set
        speed for leaving comes from the limiter after it forgot the way in."""
        self._enter(s)
        self._allowed = math.inf
        lim = self.limiter
        if self._guarding and lim is not None:
            lim.forget()
            if self.outcome is RunOutcome.RUNNING:
                self._allowed = lim.update(s, 0.0, 0.0, q, v_des)

    def _enter(self, s: float) -> None:
        """At rest on s: the plan's acceleration for the stretch ahead, and where it rises on it."""
        piece = self.plan.piece_at(s)
        accel = piece.accel_at(s)
        if self.profile.accel_a != accel and not self.profile.done:
            self.profile.set_accel(accel)
        self._rises = [r for r in piece.rises if r[0] > s]
        self._rises.reverse()  # the next one last, popped as the run passes it

    def _inverse(self, pose: Pose, seed: np.ndarray) -> np.ndarray:
        q = self.driver.inverse(pose, seed)
        if type(q) is not np.ndarray or q.dtype != _F64:
            q = np.asarray(q, dtype=float)  # a third-party driver's list, or ints: the tally takes floats
        return q

    def _run_state(self, holding: bool, at_rest: bool) -> RunState:
        if not holding:  # no request: the common case, every step of a run in motion
            return RunState.PROCESSING
        return RunState.PAUSED if self._request is _Request.PAUSE and at_rest else RunState.STOPPING

    def _rest_sample(self) -> StepSample:
        """The sample of a job that ends before its first step: the machine where it stands."""
        return self._standing(1.0, np.array(self._seed), self.driver.forward(self._seed).xyz, RunState.PROCESSING)

    def _standing(self, override: float, q: np.ndarray, xyz: np.ndarray, state: RunState) -> StepSample:
        """The sample of a step on which the path stands still at s (the machine at q, the tool at
        xyz): a turn at a pole, or the end before any motion."""
        self.last = StepSample(self.t, self.profile.state.s, 0.0, 0.0, 0.0, self._operator, override, q, xyz, state)
        return self.last

    def _finish(self, outcome: RunOutcome, reason: StopReason | None) -> None:
        self.outcome = outcome
        self.stop = reason

    # -- the report ----------------------------------------------------------------------------------

    def report(self) -> dict:
        joints = []
        for i, j in enumerate(self.printer.joints):
            joints.append(
                {
                    "name": j.name,
                    "min": round(float(self._tally[_MIN, i]), 6),
                    "max": round(float(self._tally[_MAX, i]), 6),
                    "peak_velocity": round(float(self._tally[_PEAK_V, i]), 6),
                    "peak_acceleration": round(float(self._tally[_PEAK_A, i]), 6),
                    "lower": j.lower,
                    "upper": j.upper,
                    "velocity": j.velocity,
                    "acceleration": j.acceleration,
                }
            )
        lim = self.limiter
        return {
            "completed": self.outcome is RunOutcome.COMPLETED,
            "stop_reason": self.stop_reason,
            "duration_s": round(self.t, 6),
            "distance_mm": round(self.profile.state.s, 6),
            "violations": dict(zip(("position", "velocity", "acceleration"), self._viol.tolist())),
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


@numba.njit("void(float64[:], float64[:, ::1], int64[::1], float64)", cache=True)
def _account(q: np.ndarray, tally: np.ndarray, viol: np.ndarray, inv_t: float) -> None:
    """One step's joints into the tally and the violation counts: compiled, as it runs every Ts
    on every joint (about 3.5 us a step as interpreted Python on six)."""
    for i in range(q.shape[0]):
        x = q[i]
        v = (x - tally[_Q, i]) * inv_t
        acc = (v - tally[_QV, i]) * inv_t
        tally[_Q, i] = x
        tally[_QV, i] = v
        tally[_MIN, i] = min(tally[_MIN, i], x)
        tally[_MAX, i] = max(tally[_MAX, i], x)
        if x < tally[_LO, i] or x > tally[_HI, i]:
            viol[0] += 1
        v, acc = abs(v), abs(acc)
        tally[_PEAK_V, i] = max(tally[_PEAK_V, i], v)
        tally[_PEAK_A, i] = max(tally[_PEAK_A, i], acc)
        if v > tally[_V_TOL, i]:
            viol[1] += 1
        if acc > tally[_A_TOL, i]:
            viol[2] += 1
