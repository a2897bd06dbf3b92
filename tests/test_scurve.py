"""S-curve profile generator: invariants over random set-speed sequences and zone lists,
rest-to-rest time against ruckig's position interface, pulsed set speed against ruckig's
velocity interface, stop points, feed hold, bad input."""

import math
import random

import numpy as np
import pytest
import ruckig

from printserver.motion.scurve import PathState, SCurveProfile, SpeedZone
from printserver.motion.time_to_stop import distance_to_stop, time_to_stop


def ruckig_rest_to_rest(length, v_max, a_max, j_max):
    otg = ruckig.Ruckig(1)
    inp = ruckig.InputParameter(1)
    inp.current_position = [0.0]
    inp.target_position = [length]
    inp.max_velocity = [v_max]
    inp.max_acceleration = [a_max]
    inp.max_jerk = [j_max]
    traj = ruckig.Trajectory(1)
    otg.calculate(inp, traj)
    return traj.duration


def ruckig_velocity_time(v0, a0, v_target, a_max, j_max):
    otg = ruckig.Ruckig(1)
    inp = ruckig.InputParameter(1)
    inp.control_interface = ruckig.ControlInterface.Velocity
    inp.current_velocity = [v0]
    inp.current_acceleration = [a0]
    inp.target_velocity = [v_target]
    inp.max_acceleration = [a_max]
    inp.max_jerk = [j_max]
    traj = ruckig.Trajectory(1)
    otg.calculate(inp, traj)
    return traj.duration


def run_to_end(gen, v_set, max_steps=10**6):
    n = 0
    while not gen.done:
        gen.step(v_set)
        n += 1
        assert n < max_steps, gen.state
    return n


@pytest.mark.parametrize(
    "length,v_max,a_max,j_max,step_t",
    [
        (100.0, 800.0, 3000.0, 40000.0, 1e-3),  # reaches full speed
        (20.0, 800.0, 3000.0, 40000.0, 1e-3),  # reaches full acceleration, not full speed
        (1.0, 800.0, 3000.0, 40000.0, 1e-3),  # never reaches full acceleration
        (0.01, 800.0, 3000.0, 40000.0, 1e-3),  # a few steps long
        (300.0, 300.0, 3000.0, 30000.0, 1e-3),  # Table III axes
        (5.0, 50.0, 100.0, 3000.0, 4e-3),  # slow rotary-like limits, coarse step
    ],
)
def test_rest_to_rest_time_within_a_step_of_the_optimum(length, v_max, a_max, j_max, step_t):
    gen = SCurveProfile(length, a_max, j_max, step_t)
    n = run_to_end(gen, v_max)
    t_opt = ruckig_rest_to_rest(length, v_max, a_max, j_max)
    assert t_opt - 1e-9 <= n * step_t <= t_opt + 1.0 * step_t + 1e-9
    assert gen.state.s == length and gen.state.v == 0.0 and gen.state.a == 0.0


def test_random_rest_to_rest_times():
    rng = random.Random(11)
    for _ in range(200):
        length = 10 ** rng.uniform(-2, 2.5)
        v_max, a_max, j_max = rng.uniform(10, 1500), rng.uniform(100, 5000), 10 ** rng.uniform(3, 5.3)
        step_t = rng.choice([2.5e-4, 1e-3, 4e-3])
        gen = SCurveProfile(length, a_max, j_max, step_t)
        n = run_to_end(gen, v_max)
        t_opt = ruckig_rest_to_rest(length, v_max, a_max, j_max)
        assert t_opt - 1e-9 <= n * step_t <= t_opt + step_t + 1e-9, (length, v_max, a_max, j_max, step_t)


def test_full_speed_stop_at_the_end_is_the_ideal_s_curve_stop():
    # Cruise at 800 mm/s, then the stop before the end takes time_to_stop(800, 0) to within a step.
    gen = SCurveProfile(400.0, 3000.0, 40000.0, 1e-3)
    k = 0
    while not gen.done:
        st = gen.step(800.0)
        k += 1
        if st.v == 800.0:
            cruise_end = k
    steps_braking = k - cruise_end
    assert abs(steps_braking * 1e-3 - time_to_stop(800.0, 0.0, 3000.0, 40000.0)) <= 1e-3 + 1e-12


def _random_zones(rng, length):
    zones = []
    for _ in range(rng.randint(0, 12)):
        kind = rng.random()
        b = rng.uniform(0.0, length)
        if kind < 0.3:
            zones.append(SpeedZone(b, b, 0.0))  # stop point
        elif kind < 0.5:
            zones.append(SpeedZone(b, b, rng.uniform(1.0, 400.0)))  # corner cap
        else:
            e = min(length, b + rng.uniform(0.0, length / 3))
            zones.append(SpeedZone(b, e, rng.uniform(1.0, 600.0)))
    return zones


def _cap_at(zones, s):
    """The cap of the interval zones at a sample; point caps are checked where they are crossed."""
    return min((z.v_max for z in zones if z.s_begin < z.s_end and z.s_begin <= s <= z.s_end), default=math.inf)


@pytest.mark.slow
def test_invariants_over_random_set_speeds_and_zones():
    rng = random.Random(2024)
    runs = 1500
    stops_seen = 0
    for run in range(runs):
        length = 10 ** rng.uniform(0.0, 2.7)
        a_max, j_max = rng.uniform(500, 5000), 10 ** rng.uniform(3.7, 5.3)
        step_t = rng.choice([1e-3, 2e-3, 4e-3])
        zones = _random_zones(rng, length)
        gen = SCurveProfile(length, a_max, j_max, step_t, zones)
        stop_points = sorted(z.s_begin for z in zones if z.v_max == 0.0)
        corner_caps = [z for z in zones if z.s_begin == z.s_end and z.v_max > 0.0]
        visited = 0  # stop points rested on so far
        v_prev = v_release = a_prev = 0.0
        v_set = rng.uniform(0.0, 1200.0)
        s_prev = 0.0
        for k in range(400 if run % 10 else 4000):
            if rng.random() < 0.03:
                v_set = rng.choice([0.0, rng.uniform(0.0, 1200.0)])
            st = gen.step(v_set)
            assert abs(st.a) <= a_max * (1 + 1e-9)
            assert abs(st.j) <= j_max * (1 + 1e-9)
            assert st.v >= -1e-9
            assert s_prev - 1e-12 <= st.s <= length + 1e-9
            # never rises above the set speed, except for the release of an acceleration it had
            assert st.v <= max(v_release, v_set) + 1e-9
            assert st.v <= _cap_at(zones, st.s) + 1e-6, (run, k, st)
            for z in corner_caps:
                if s_prev < z.s_begin <= st.s:
                    assert min(v_prev, st.v) <= z.v_max + 1e-6, (run, k, st, z)
            # never past a stop point it has not rested on
            assert visited == len(stop_points) or st.s <= stop_points[visited] + 1e-6, (run, k, st)
            if gen.resting_at_point is not None:
                p = gen.resting_at_point.s_begin
                assert p in stop_points
                assert abs(st.s - p) <= 1e-6 and st.v == 0.0 and st.a == 0.0
                if visited < len(stop_points) and stop_points[visited] <= p:
                    stops_seen += 1
                while visited < len(stop_points) and stop_points[visited] <= p:
                    visited += 1
            if st.v == v_set and st.v == min(v_set, _cap_at(zones, st.s)) and v_prev == v_set and a_prev == 0.0:
                assert st.a == 0.0 and st.j == 0.0  # steady: no chatter
            v_prev, s_prev, a_prev = st.v, st.s, st.a
            v_release = st.v + max(st.a, 0.0) ** 2 / (2.0 * j_max)
            if gen.done:
                break
        n = 0
        while not gen.done:
            gen.step(500.0)
            n += 1
            assert n < 200_000, (run, gen.state, zones, length, a_max, j_max, step_t)
        assert gen.state.s == length
    assert stops_seen > 100


def test_stop_point_rest_hold_and_resume():
    p = SpeedZone(37.5, 37.5, 0.0)
    gen = SCurveProfile(100.0, 3000.0, 40000.0, 1e-3, [p])
    n = 0
    while gen.resting_at_point is None:
        gen.step(800.0)
        n += 1
        assert n < 10_000
    assert gen.resting_at_point is p
    assert gen.state.s == 37.5 and gen.state.v == 0.0 and gen.state.a == 0.0
    t_opt = ruckig_rest_to_rest(37.5, 800.0, 3000.0, 40000.0)
    assert n * 1e-3 <= t_opt + 1e-3 + 1e-9
    for _ in range(50):  # dwell
        gen.step(0.0)
        assert gen.resting_at_point is p and gen.state.s == 37.5
    st = gen.step(800.0)
    assert st.s > 37.5 and gen.resting_at_point is None
    run_to_end(gen, 800.0)


def test_zone_is_entered_at_its_cap_in_minimum_time():
    zone = SpeedZone(50.0, 80.0, 200.0)
    gen = SCurveProfile(200.0, 3000.0, 40000.0, 1e-3, [zone])
    in_zone = []
    k = 0
    while not gen.done:
        st = gen.step(800.0)
        k += 1
        if st.s < 50.0:
            k_before = k
        elif st.s <= 80.0:
            in_zone.append(st.v)
    assert max(in_zone) <= 200.0 + 1e-9
    assert in_zone[0] == pytest.approx(200.0, abs=1e-9)  # braked just in time, not long before
    # the fastest way to arrive at s = 50 with v = 200, a = 0 (ruckig's position interface)
    otg = ruckig.Ruckig(1)
    inp = ruckig.InputParameter(1)
    inp.current_position = [0.0]
    inp.target_position = [50.0]
    inp.target_velocity = [200.0]
    inp.max_velocity = [800.0]
    inp.max_acceleration = [3000.0]
    inp.max_jerk = [40000.0]
    traj = ruckig.Trajectory(1)
    otg.calculate(inp, traj)
    assert k_before * 1e-3 <= traj.duration + 1e-9
    assert (k_before + 1) * 1e-3 >= traj.duration - 1e-9


def test_pulsed_set_speed_reaches_each_new_speed_in_minimum_time():
    # Fig. 1: the set speed pulses; after each change the generator reaches it as fast as ruckig's
    # velocity interface from the same state, within a step, and then holds it with a = j = 0.
    rng = random.Random(5)
    a_max, j_max, step_t = 3000.0, 40000.0, 1e-3
    gen = SCurveProfile(1e6, a_max, j_max, step_t)
    changes = 0
    for _ in range(60):
        v_set = rng.uniform(0.0, 900.0)
        hold = rng.randint(20, 400)
        st = gen.state
        t_ref = ruckig_velocity_time(st.v, st.a, v_set, a_max, j_max)
        reached = None
        for k in range(1, hold + 1):
            st = gen.step(v_set)
            assert st.v <= max(v_set, st.v) + 1e-9
            if reached is None and st.v == v_set and st.a == 0.0:
                reached = k
            if reached is not None and k > reached:
                assert st.v == v_set and st.a == 0.0 and st.j == 0.0
        if reached is not None:
            assert reached * step_t <= t_ref + step_t + 1e-9
            changes += 1
        else:
            assert t_ref > (hold - 1) * step_t  # not reached only when it could not be
    assert changes > 20


def test_feed_hold_is_the_ideal_stop_and_resumes():
    rng = random.Random(9)
    for _ in range(40):
        gen = SCurveProfile(5000.0, 3000.0, 40000.0, 1e-4)
        for _ in range(rng.randint(10, 3000)):
            gen.step(rng.choice([300.0, 800.0, 1000.0]))
        st0 = PathState(gen.state.s, gen.state.v, gen.state.a)
        n = 0
        while not (gen.state.v == 0.0 and gen.state.a == 0.0):
            gen.step(0.0)
            n += 1
        assert n * 1e-4 == pytest.approx(time_to_stop(st0.v, st0.a, 3000.0, 40000.0), abs=1e-4 + 1e-12)
        assert gen.state.s - st0.s == pytest.approx(distance_to_stop(st0.v, st0.a, 3000.0, 40000.0), abs=1e-9)
        assert gen.resting_at_point is None
        s_hold = gen.state.s
        gen.step(0.0)
        assert gen.state.s == s_hold
        assert gen.step(500.0).s > s_hold


def test_initial_state_is_honoured():
    gen = SCurveProfile(1000.0, 3000.0, 40000.0, 1e-3, state=PathState(10.0, 400.0, 1000.0))
    st = gen.step(400.0)
    assert st.v > 400.0 - 1e-9  # it was still accelerating; the overshoot is the release
    run_to_end(gen, 400.0)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(length_d=0.0), "length_d"),
        (dict(accel_a=-1.0), "accel_a"),
        (dict(jerk_j=math.nan), "jerk_j"),
        (dict(step_t=0.0), "step_t"),
        (dict(zones=[SpeedZone(5.0, 200.0, 10.0)]), "zone 0"),
        (dict(zones=[SpeedZone(5.0, 6.0, 0.0)]), "must be a point"),
        (dict(zones=[SpeedZone(5.0, 6.0, -1.0)]), "v_max"),
        (dict(state=PathState(50.0, 900.0, 0.0)), "cannot come down"),
        (dict(state=PathState(5.0, 10.0, -3000.0)), "below zero"),
        (dict(state=PathState(5.0, 10.0, 5000.0)), "initial state"),
    ],
)
def test_bad_input_is_a_clear_error(kwargs, match):
    args = dict(length_d=100.0, accel_a=3000.0, jerk_j=40000.0, step_t=1e-3) | kwargs
    with pytest.raises(ValueError, match=match):
        SCurveProfile(**args)


def test_bad_set_speed_is_a_clear_error():
    gen = SCurveProfile(100.0, 3000.0, 40000.0, 1e-3)
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="v_set"):
            gen.step(bad)


def _cruise(prof, steps=3000):
    sv = [(st.s, st.v) for st in (prof.step(1e9) for _ in range(steps))]
    return max(v for _, v in sv), sv


def test_feed_scale_moves_feed_zones_only():
    zones = [SpeedZone(0.0, 400.0, 100.0, feed=True), SpeedZone(200.0, 400.0, 120.0)]
    prof = SCurveProfile(400.0, 3000.0, 40000.0, 0.001, zones)
    prof.set_feed_scale(1.5)
    top, sv = _cruise(prof, 4000)
    # 150 on the feed zone, then the safety cap of 120 is braked for and never exceeded.
    assert top == pytest.approx(150.0)
    assert max(v for s, v in sv if s >= 200.0) <= 120.0 * (1 + 1e-9)
    assert prof.done and prof.feed_scale == 1.5
    for bad in (0.0, -1.0, math.inf, "2"):
        with pytest.raises(ValueError, match="scale"):
            prof.set_feed_scale(bad)


def test_lowering_the_feed_scale_brakes_within_accel_and_jerk():
    A, J, ts = 3000.0, 40000.0, 0.001
    prof = SCurveProfile(300.0, A, J, ts, [SpeedZone(0.0, 300.0, 200.0, feed=True)])
    a_prev = 0.0
    vs = []
    for k in range(2500):
        if k == 300:
            prof.set_feed_scale(0.25)
        st = prof.step(1e9)
        assert abs(st.a) <= A * (1 + 1e-9) and abs(st.a - a_prev) <= J * ts * (1 + 1e-6)
        a_prev = st.a
        vs.append(st.v)
    assert vs[299] == pytest.approx(200.0)
    assert vs[300] < vs[299] and vs[600] == pytest.approx(50.0)


def test_a_sweep_from_mid_path_gives_the_pieces_a_sweep_from_the_start_gives():
    """An override rescales the zones from where the profile is, not from the path's start (on a
    big job that would be a second's work in a cycle): the pieces that end past the point it
    starts from are those of the whole sweep, but for where the first of them begins."""
    from printserver.motion.scurve import _Sweep, zone_rows

    rng = np.random.default_rng(5)
    for _ in range(40):
        zones = []
        for _ in range(int(rng.integers(1, 60))):
            b = float(rng.uniform(0.0, 100.0))
            if rng.random() < 0.25:
                zones.append(
                    SpeedZone(b, b, 0.0 if rng.random() < 0.5 else float(rng.uniform(1, 50)), rng.random() < 0.5)
                )
            else:
                e = min(100.0, b + float(rng.exponential(10.0)))
                zones.append(
                    SpeedZone(b, e, float(rng.choice([5.0, 10.0, 20.0, rng.uniform(1, 80)])), rng.random() < 0.5)
                )
        sweep = _Sweep(zone_rows(zones), 100.0, zones)
        for scale in (1.0, 0.5, 1.7):
            whole = list(sweep.entries(scale))
            for s_from in rng.uniform(-1.0, 101.0, 8):
                p0 = max([p for p in sweep.points.tolist() if p <= s_from], default=sweep.points[0])
                # what ends at the point the sweep starts from is passed: the profile drops it
                part = [en for en in sweep.entries(scale, float(s_from)) if en.e > p0]
                ahead = [en for en in whole if en.e > p0]
                assert [(en.e, en.c, en.stop) for en in part] == [(en.e, en.c, en.stop) for en in ahead]
                assert [en.b for en in part[1:]] == [en.b for en in ahead[1:]]
                assert not part or part[0].b >= ahead[0].b
