"""The limiter against synthetic joint signals q(s) fed at known Cartesian states."""

import math

import numpy as np
import pytest

from printserver.config import CartesianLimits
from printserver.motion.paper_limiter import PaperRule
from printserver.motion.predictive_limiter import (
    Binding,
    JointLimits,
    LimiterMode,
    LimiterSettings,
    LimitKind,
    PredictiveLimiter,
    _brake_speed,
    _lead,
    _stop_after_step,
)
from printserver.motion.scurve import PathState, SCurveProfile
from printserver.motion.time_to_stop import distance_to_stop

CART = CartesianLimits(feed_max=1000.0, accel=3000.0, jerk=40000.0)
TS = 0.001


def feed(lim, q_of_s, v, a=0.0, s_end=50.0, v_desired=800.0, s0=0.0, follow=False):
    """Drive the limiter along q(s); return (s, v, allowed) triples.

    At a fixed speed v, or with `follow` tracking the speed the limiter allowed on the step before
    as fast as the Cartesian acceleration lets it (a follower without jerk limit).
    """
    out = []
    s = s0
    for _ in range(100_000):
        if s >= s_end:
            break
        allowed = lim.update(s, v, a, q_of_s(s), v_desired)
        out.append((s, v, allowed))
        s += v * TS
        if follow:
            if v == 0.0 and allowed == 0.0:
                break
            dv = CART.accel * TS
            v = min(max(allowed, v - dv), v + dv)
    return out


def test_speed_limit_of_a_linear_joint_is_qdot_max_over_dq_ds():
    lim = PredictiveLimiter([JointLimits("x", -math.inf, math.inf, 100.0, 1e6)], CART, TS)
    res = feed(lim, lambda s: [2.0 * s], v=300.0, follow=True)
    assert res[-1][2] == pytest.approx(0.99 * 100.0 / 2.0, rel=1e-6)
    # Coming down from 300 mm/s the set speed moves at most by what a joint-safe S-curve can follow.
    steps = np.diff([out for _, _, out in res])
    assert steps.min() >= -_lead(3000.0, CART.jerk, TS) - 1e-9
    assert lim.binding.kind is LimitKind.VELOCITY and lim.reason == "velocity limit x"
    assert lim.pulses == 1


def test_curvature_acceleration_cap():
    # q = 0.01 s^2 has q'' = 0.02 per mm: v <= sqrt(qdd_max * margins / q'').
    cfg = LimiterSettings()
    lim = PredictiveLimiter([JointLimits("j", -math.inf, math.inf, 1e9, 1000.0)], CART, TS)
    res = feed(lim, lambda s: [0.01 * s * s], v=10.0, s_end=40.0, v_desired=2000.0, follow=True)
    expect = math.sqrt(1000.0 * cfg.accel_margin * cfg.curvature_share / 0.02)
    assert res[-1][2] == pytest.approx(expect, rel=1e-6)
    assert lim.binding.kind is LimitKind.ACCELERATION


def test_speed_limit_ahead_is_anticipated_by_the_braking_distance():
    # dq/ds grows linearly: the joint hits its speed limit at s = 100 when v = 500.
    qd_max = 500.0 * 0.02 * 100.0
    lim = PredictiveLimiter([JointLimits("j", -math.inf, math.inf, qd_max, 1e9)], CART, TS)
    res = feed(lim, lambda s: [0.01 * s * s], v=500.0, s_end=100.0, v_desired=500.0, follow=True)
    first_cut = next(s for s, _, out in res if out < 499.0)
    # The allowed speed falls as 1/s past s = 100, faster than the planned braking: cut before.
    assert 0.0 < first_cut < 99.0
    # Close to the point the allowed speed is what the joint allows there, never above.
    for s, _, out in res:
        slope = 0.02 * s
        if slope > 0:
            assert out <= max(qd_max / slope, 0.0) * 1.0000001 or s > 99.0


def test_position_limit_ahead_stops_before_the_crossing():
    cfg = LimiterSettings()
    lim = PredictiveLimiter([JointLimits("j1", -90.0, 90.0, 1e9, 1e9)], CART, TS)
    # q = 0.5 s + 60 crosses 90 at s = 60.
    res = feed(lim, lambda s: [0.5 * s + 60.0], v=100.0, s_end=60.0, v_desired=800.0, follow=True)
    assert res[-1][0] < 60.0 - 0.5 * cfg.stop_margin_d  # came to rest before the crossing
    assert res[-1][2] == 0.0
    for s, v, _ in res:
        # The follower always keeps the room to stop before the crossing.
        d = 60.0 - s
        assert v <= math.sqrt(2 * CART.accel * max(d, 0.0)) + CART.accel * TS
    assert lim.position_hold and lim.reason == "position limit j1"


def test_the_papers_rule_alone_pulses_to_zero_when_a_limit_comes_before_the_stop():
    """PaperRule by itself (section 4.3): with the joint 100 deg/s from its limit within the
    Cartesian time-to-stop (0.1 s from 100 mm/s here) the set speed is pulsed to zero; far from
    it, the desired speed is passed on."""
    for q0, want in ((85.0, 0.0), (0.0, 800.0)):
        binding = Binding()
        rule = PaperRule([JointLimits("j1", -90.0, 90.0, 200.0, 2000.0)], CART, TS, LimiterSettings(), binding)
        outs = [rule.decide(0.1 * k, 100.0, 0.0, [q0 + 0.1 * k], 800.0) for k in range(3)]
        assert outs[:2] == [800.0, 800.0]  # three samples are needed for the fit
        assert outs[2] == want
        assert (binding.kind, binding.joint) == ((LimitKind.POSITION, 0) if want == 0.0 else (None, -1))
        assert not rule.position_hold  # still moving: a pulse, not a hold


def test_joint_leaving_a_limit_is_not_held():
    lim = PredictiveLimiter([JointLimits("j1", -90.0, 90.0, 1e9, 1e9)], CART, TS)
    res = feed(lim, lambda s: [90.0 - 0.5 * s], v=100.0, s_end=20.0, v_desired=800.0)
    assert not lim.position_hold
    assert res[-1][2] > 100.0


def test_randomised_allowed_speed_never_exceeds_the_local_rate_limits():
    rng = np.random.default_rng(5)
    for _ in range(25):
        n = int(rng.integers(1, 5))
        amp = rng.uniform(1.0, 60.0, n)
        wl = rng.uniform(40.0, 300.0, n)
        ph = rng.uniform(0, 2 * np.pi, n)
        qd_max = rng.uniform(20.0, 400.0, n)
        qdd_max = rng.uniform(200.0, 5000.0, n)
        joints = [JointLimits(f"j{i}", -math.inf, math.inf, qd_max[i], qdd_max[i]) for i in range(n)]
        lim = PredictiveLimiter(joints, CART, TS)
        k = 2 * np.pi / wl
        q = lambda s: [float(x) for x in amp * np.sin(k * s + ph)]  # noqa: E731
        for s, v, _ in feed(lim, q, v=0.0, s_end=150.0, v_desired=1000.0, follow=True)[::2]:
            slope = np.abs(amp * k * np.cos(k * s + ph))
            curv = np.abs(amp * k * k * np.sin(k * s + ph))
            # Speed: the local limit (a small fit error allowed).
            assert np.all(slope * v <= qd_max * 1.01)
            # Acceleration, curvature part: planned at 74 % of the limit; with the fit error and
            # the follower's lag it stays within the contract's 5 % tolerance.
            assert np.all(curv * v * v <= qdd_max * 1.05)


def test_brake_speed_is_conservative_against_an_exact_s_curve_stop():
    # Exact distance of a rest-to-rest-acceleration S-curve deceleration from v0 to vt.
    def dist(v0, vt, A, J):
        dv = v0 - vt
        if dv <= A * A / J:
            t = 2 * math.sqrt(dv / J)
        else:
            t = dv / A + A / J
        return (v0 + vt) / 2 * t

    rng = np.random.default_rng(2)
    for _ in range(500):
        vt = rng.uniform(0, 500)
        d = rng.uniform(0.01, 300)
        A = rng.uniform(500, 5000)
        J = rng.uniform(5000, 100000)
        v0 = _brake_speed(vt, d, A, J, 0.002)
        if v0 > vt:
            assert dist(v0, vt, A, J) + v0 * 0.002 <= d * (1 + 1e-9)


def test_stop_after_step_bounds_the_stop_the_next_decision_can_still_make():
    # Whatever set speed the S-curve is stepped towards, the stop begun from the state it reaches
    # (plus that step's travel) is never longer than the bound the position latch plans with.
    rng = np.random.default_rng(16)
    for _ in range(2000):
        A = rng.uniform(500.0, 5000.0)
        J = rng.uniform(5000.0, 100000.0)
        a = rng.uniform(-A, A)
        v = (a * a / (2.0 * J) if a < 0.0 else 0.0) + rng.uniform(0.0, 800.0)
        prof = SCurveProfile(1e6, A, J, TS, state=PathState(0.0, v, a))
        st = prof.step(rng.uniform(0.0, 1000.0))
        a_stop = rng.uniform(abs(a), A)
        real = st.s + distance_to_stop(st.v, st.a, max(a_stop, abs(st.a)), J)
        assert real <= _stop_after_step(v, a, a_stop, A, J, TS) + 1e-9


def test_pulses_count_engagements_with_hysteresis():
    lim = PredictiveLimiter([JointLimits("x", -math.inf, math.inf, 100.0, 1e6)], CART, TS)
    lim._count(99.0, 100.0)  # within the hysteresis band: not a pulse
    assert lim.pulses == 0
    lim._count(90.0, 100.0)
    lim._count(99.0, 100.0)  # still engaged
    lim._count(100.0, 100.0)  # released
    lim._count(90.0, 100.0)
    assert lim.pulses == 2


def test_bad_construction_is_refused():
    with pytest.raises(ValueError):
        PredictiveLimiter([], CART, TS)
    with pytest.raises(ValueError):
        PredictiveLimiter([JointLimits("x", -1, 1, 1, 1)], CART, 0.0)
    assert LimiterMode("paper") is LimiterMode.PAPER


def test_a_step_of_the_joint_slope_at_a_junction_is_capped_by_one_step_of_acceleration():
    """q' steps from 1 to 1 + jump at s = 5 (two moves meeting): within one step the joint's speed
    jumps by jump * v, so the junction, a point, allows v <= qddot_max Ts / jump; a junction that
    is not listed, or where q' goes on smoothly, gets no such cap."""
    cfg = LimiterSettings()
    rng = np.random.default_rng(11)
    for _ in range(20):
        jump = rng.uniform(0.01, 2.0)
        qdd = rng.uniform(10.0, 1000.0)
        s = np.linspace(0.0, 10.0, 21)
        q = np.where(s <= 5.0, s, 5.0 + (1.0 + jump) * (s - 5.0))[:, None]
        lim = PredictiveLimiter([JointLimits("j", -math.inf, math.inf, 1e9, qdd)], CART, TS)
        caps = lim.set_preview(s, q, junctions=[0.0, 5.0, 10.0])
        expect = qdd * cfg.accel_margin * TS / jump
        assert min(c.v_max for c in caps) == pytest.approx(expect, rel=1e-9)
        at = [c for c in caps if c.v_max == pytest.approx(expect, rel=1e-9)]
        assert len(at) == 1 and at[0].s_begin == at[0].s_end == pytest.approx(5.0)
        assert at[0].kind is LimitKind.ACCELERATION
        # Without the junction only the (sampled) curvature caps it: far higher.
        assert min(c.v_max for c in lim.set_preview(s, q)) > 2.0 * expect
        # A straight joint through a junction: nothing to cap.
        assert lim.set_preview(s, s[:, None], junctions=[5.0]) == []


@pytest.mark.parametrize(
    "accel, jerk, step_t",
    [(3000.0, 30000.0, 0.001), (2500.0, 100000.0, 0.001), (3000.0, 30000.0, 0.004), (500.0, 2000.0, 0.001)],
)
def test_a_set_speed_kept_its_lead_ahead_never_accelerates_the_s_curve_past_the_target(accel, jerk, step_t):
    """The limiter holds the set speed _lead(a) above (or below) the speed to let the S-curve
    accelerate at a: over every step (the finite differences a drive sees) it stays under a, and
    near it (within 30 %) from a hundredth of a mm/s^2 up to nine tenths of the Cartesian limit."""
    for target in [0.01, 0.5, 1.0, 3.0, 5.0, 10.0, 20.0, 30.0, 54.0, 100.0, 300.0, 0.9 * accel]:
        for sign in (1.0, -1.0):
            prof = SCurveProfile(1e9, accel, jerk, step_t, [])
            for _ in range(int((5000.0 / accel + 1.0) / step_t)):
                st = prof.step(5000.0)
            lead = _lead(target, jerk, step_t)
            settle = int(3.0 * target / jerk / step_t) + 20
            vs = []
            for _ in range(settle + 100):
                st = prof.step(st.v + sign * lead)
                vs.append(st.v)
            assert vs[-1] > 0.0
            fd = np.abs(np.diff(vs[settle:])) / step_t
            assert fd.max() <= target, (target, sign)
            assert fd.min() >= 0.7 * target, (target, sign)
