"""Time-to-stop: reference table, hand-worked cases, ruckig over 100 000 random states, and a
brute-force bang-bang integration."""

import math

import numpy as np
import pytest
import ruckig

from printserver.motion.time_to_stop import EntryPhase, distance_to_stop, stop_profile, time_to_stop

# paper-notes.md, ruckig 0.19.4: v0, a0, a_max, j_max, time (s), distance (mm)
REFERENCE = [
    (800, 0, 3000, 40000, 0.341666667, 136.666667),
    (800, 2000, 3000, 40000, 0.408333333, 193.958333),
    (800, -2000, 3000, 40000, 0.308333333, 110.625000),
    (50, 0, 3000, 40000, 0.070710678, 1.767767),
    (800, 3000, 3000, 40000, 0.454166667, 238.619792),
    (800, -3000, 3000, 40000, 0.304166667, 107.369792),
    (100, 2000, 3000, 40000, 0.172474487, 15.852253),
    (30, -2000, 3000, 40000, 0.094721360, -0.613880),
    (1, -2000, 3000, 40000, 0.120000000, -3.331667),
    (0, 2000, 3000, 40000, 0.120710678, 3.434434),
    (225, 0, 3000, 40000, 0.150000000, 16.875000),
    (300, 0, 3000, 30000, 0.200000000, 30.000000),
    (280, -1500, 3000, 30000, 0.155833333, 17.426042),
    (10, 100, 100, 3000, 0.183333333, 1.245370),
]


@pytest.mark.parametrize("v0,a0,a_max,j_max,t_ref,d_ref", REFERENCE)
def test_reference_table(v0, a0, a_max, j_max, t_ref, d_ref):
    # The table is printed to 9 and 6 decimals; 1e-6 covers its rounding.
    assert time_to_stop(v0, a0, a_max, j_max) == pytest.approx(t_ref, abs=1e-6)
    assert distance_to_stop(v0, a0, a_max, j_max) == pytest.approx(d_ref, abs=1e-6)


def test_hand_worked_rising_entry():
    # (800, 2000), A = 3000, J = 40000. W = 800 + 2000^2/80000 = 850 mm/s > A^2/J = 225,
    # so a plateau: t1 = (2000 + 3000)/40000 = 0.125, t3 = 3000/40000 = 0.075,
    # t2 = (850 - 225)/3000 = 0.208333..., total 0.408333...
    p = stop_profile(800.0, 2000.0, 3000.0, 40000.0)
    assert p.entry is EntryPhase.RISING
    assert p.t1_t == pytest.approx(0.125, abs=1e-12)
    assert p.t2_t == pytest.approx(625.0 / 3000.0, abs=1e-12)
    assert p.t3_t == pytest.approx(0.075, abs=1e-12)
    assert p.total_t == pytest.approx(0.125 + 625.0 / 3000.0 + 0.075, abs=1e-12)
    assert not p.reverses


def test_hand_worked_convex_entry_uses_plus_a0_squared():
    # (800, -2000): W = 800 + 2000^2/80000 = 850 (not 750 as eq. 2's sign would give).
    # T = a0/J + W/A + A/J = -0.05 + 0.283333... + 0.075 = 0.308333...
    # Distance: t1 = 0.025 from (800, -2000) with -J: 800*0.025 - 2000*0.025^2/2 - 40000*0.025^3/6
    # = 19.270833...; then v = 737.5 at -3000, plateau t2 = (737.5 - 112.5)/3000 = 0.208333...,
    # 737.5*t2 - 1500*t2^2 = 88.541666...; release from 112.5: 112.5*0.075 - 1500*0.075^2
    # + 40000*0.075^3/6 = 2.8125. Sum 110.625.
    p = stop_profile(800.0, -2000.0, 3000.0, 40000.0)
    assert p.entry is EntryPhase.CONVEX_FALL
    assert p.total_t == pytest.approx(-0.05 + 850.0 / 3000.0 + 0.075, abs=1e-12)
    assert p.distance_d == pytest.approx(110.625, abs=1e-9)


def test_hand_worked_linear_and_concave_entries():
    # On the plateau at a0 = -A: T = v0/A + A/(2J) = 800/3000 + 3000/80000 = 0.3041666...
    p = stop_profile(800.0, -3000.0, 3000.0, 40000.0)
    assert p.entry is EntryPhase.LINEAR_FALL
    assert p.t1_t == 0.0
    assert p.total_t == pytest.approx(800.0 / 3000.0 + 3000.0 / 80000.0, abs=1e-12)
    # On the release curve v0 = a0^2/(2J) = 1000^2/80000 = 12.5: only t3 = 1000/40000 = 0.025,
    # distance a^3/(6 J^2) = 1e9/(6*1.6e9) = 0.1041666...
    p = stop_profile(12.5, -1000.0, 3000.0, 40000.0)
    assert p.entry is EntryPhase.CONCAVE_FALL
    assert p.t1_t == 0.0 and p.t2_t == 0.0
    assert p.total_t == pytest.approx(0.025, abs=1e-12)
    assert p.distance_d == pytest.approx(1e9 / 9.6e9, abs=1e-12)


def test_hand_worked_reversal_and_rest():
    # (1, -2000): V_r = 1 - 50 < 0, mirrored: v = -1, a = 2000, W = -1 + 50 = 49,
    # a_p = sqrt(40000*49) = 1400 < A: T = (2000 + 2*1400)/40000 = 0.12 s.
    p = stop_profile(1.0, -2000.0, 3000.0, 40000.0)
    assert p.reverses and p.direction == -1.0
    assert p.total_t == pytest.approx(0.12, abs=1e-12)
    assert p.distance_d < 0.0
    p = stop_profile(0.0, 0.0, 3000.0, 40000.0)
    assert p.entry is EntryPhase.REST and p.total_t == 0.0 and p.distance_d == 0.0


def test_bad_input_is_a_clear_error():
    for args in [(1.0, 0.0, 0.0, 1.0), (1.0, 0.0, 1.0, -1.0), (math.nan, 0.0, 1.0, 1.0), (0.0, 2.0, 1.0, 1.0)]:
        with pytest.raises(ValueError, match="time-to-stop"):
            time_to_stop(*args)


def _random_states(n: int, seed: int):
    """Seeded states covering every region: rising, a0 = 0, convex, linear (a0 = -A), concave
    (exactly on the release curve), reversal (v0 < a0^2/(2J)), negative v0."""
    rng = np.random.default_rng(seed)
    a_max = rng.uniform(100.0, 5000.0, n)
    j_max = 10.0 ** rng.uniform(3.0, 5.5, n)
    a0 = rng.uniform(-1.0, 1.0, n) * a_max
    v0 = 10.0 ** rng.uniform(-3.0, 3.5, n)
    region = rng.integers(0, 8, n)
    a0 = np.where(region == 1, 0.0, a0)
    a0 = np.where(region == 2, -a_max, a0)
    a0 = np.where(region == 3, a_max, a0)
    a0 = np.where(region == 4, -np.abs(a0), a0)
    v0 = np.where(region == 4, a0 * a0 / (2.0 * j_max), v0)  # concave entry
    rel = rng.uniform(0.0, 1.0, n)
    a0 = np.where(region == 5, -np.abs(a0), a0)
    v0 = np.where(region == 5, rel * a0 * a0 / (2.0 * j_max), v0)  # reversal
    v0 = np.where(region == 6, -v0, v0)
    return v0, a0, a_max, j_max, region


def test_against_ruckig_100k_random_states():
    n = 100_000
    v0, a0, a_max, j_max, region = _random_states(n, seed=402)
    assert set(np.unique(region)) == set(range(8))
    otg = ruckig.Ruckig(1)
    inp = ruckig.InputParameter(1)
    inp.control_interface = ruckig.ControlInterface.Velocity
    inp.current_position = [0.0]
    inp.target_velocity = [0.0]
    inp.target_acceleration = [0.0]
    traj = ruckig.Trajectory(1)
    phases = set()
    ruckig_failed = []
    for i in range(n):
        v, a, amax, jmax = float(v0[i]), float(a0[i]), float(a_max[i]), float(j_max[i])
        p = stop_profile(v, a, amax, jmax)
        phases.add(p.entry)
        inp.current_velocity = [v]
        inp.current_acceleration = [a]
        inp.max_acceleration = [amax]
        inp.max_jerk = [jmax]
        try:
            otg.calculate(inp, traj)
        except ruckig.RuckigError:
            ruckig_failed.append((v, a, amax, jmax))
            continue
        if region[i] == 4:
            # Exactly on the release curve the stop is the release alone, |a0|/J. Ruckig 0.19.4 is
            # only good to ~1e-7 s there (its root finding at a degenerate boundary); we are exact.
            assert p.total_t == pytest.approx(abs(a) / jmax, rel=1e-12, abs=1e-15)
            t_tol = 1e-7
        else:
            t_tol = 1e-9
        assert abs(p.total_t - traj.duration) <= t_tol, (v, a, amax, jmax, p.total_t, traj.duration)
        # 1e-9 s worth of the largest speed on the stop
        d_tol = 1e-9 * (abs(v) + amax * amax / jmax)
        assert abs(p.distance_d - traj.at_time(traj.duration)[0][0]) <= d_tol, (v, a, amax, jmax)
    assert phases == set(EntryPhase) - {EntryPhase.REST}
    # Builds of ruckig differ in which states they throw on ("error in step 1" on some ordinary
    # states in 0.19.4, others elsewhere). Whatever this build refuses is checked against the brute
    # force instead, which covers every region; ruckig must still have judged nearly all of them.
    assert len(ruckig_failed) <= n // 100, f"ruckig refused {len(ruckig_failed)} of {n} states"
    for v, a, amax, jmax in ruckig_failed:
        _assert_matches_brute_force(v, a, amax, jmax)


def _bang_bang(v: float, a: float, a_max: float, j_max: float, steps: int = 10_000):
    """Brute force for any state: the stop runs against the direction the state is heading in,
    W = v + a|a|/(2J) (what v becomes if a is released at once), so a state heading negative is
    mirrored first and its distance mirrored back. Then jerk -J until a = -A or the release curve
    v = a^2/(2J) is reached, then +J, integrated exactly in small steps. The step is sized from a
    loose bound on the stop's length that does not use the closed form under test."""
    direction = 1.0 if v + a * abs(a) / (2.0 * j_max) >= 0.0 else -1.0
    v, a = direction * v, direction * a
    dt = (abs(v) / a_max + 2.0 * a_max / j_max + abs(a) / j_max) / steps
    t = d = 0.0
    while True:
        if a < 0.0 and v <= a * a / (2.0 * j_max) + 1e-12:
            j = j_max
        elif a <= -a_max:
            j = 0.0
        else:
            j = -j_max
        if j > 0.0 and a + j * dt >= 0.0:
            return t + dt, direction * (d + v * dt), dt  # the last step, where the release ends
        d += v * dt + a * dt * dt / 2.0 + j * dt**3 / 6.0
        v += a * dt + j * dt * dt / 2.0
        a = max(a + j * dt, -a_max)
        t += dt


def _assert_matches_brute_force(v: float, a: float, amax: float, jmax: float) -> None:
    t, d, dt = _bang_bang(v, a, amax, jmax)
    assert t == pytest.approx(time_to_stop(v, a, amax, jmax), abs=3 * dt), (v, a, amax, jmax)
    # a few steps worth: the switches land on the step grid
    speed = abs(v) + a * a / jmax + amax * amax / jmax
    assert d == pytest.approx(distance_to_stop(v, a, amax, jmax), abs=3 * dt * speed + 1e-9), (v, a, amax, jmax)


def test_the_brute_force_mirrors_a_state_heading_negative():
    # A state another ruckig build throws on: heading negative and accelerating that way. The
    # closed form's 0.535 s is right; the unmirrored brute force had given 0.062 s.
    v, a, amax, jmax = -1242.33, -1437.33, 4996.63, 23199.44
    t, d, dt = _bang_bang(v, a, amax, jmax)
    assert time_to_stop(v, a, amax, jmax) == pytest.approx(0.535, abs=1e-3)
    assert t == pytest.approx(time_to_stop(v, a, amax, jmax), abs=3 * dt)
    assert d < 0.0


def test_against_brute_force_bang_bang():
    # Every region, negative and reversing states included, against the brute force alone.
    v0, a0, a_max, j_max, region = _random_states(240, seed=7)
    for v, a, amax, jmax in zip(v0, a0, a_max, j_max):
        _assert_matches_brute_force(float(v), float(a), float(amax), float(jmax))
    assert set(np.unique(region)) == set(range(8))


def test_against_the_profile_generator_run_to_rest():
    # The S-curve generator, fed v_set = 0 from the same state with a fine step, comes to rest in
    # time_to_stop to within a step and covers distance_to_stop to within a step's travel.
    from printserver.motion.scurve import PathState, SCurveProfile

    v0, a0, a_max, j_max, region = _random_states(400, seed=31)
    step_t = 1e-4
    checked = 0
    for v, a, amax, jmax in zip(v0, a0, a_max, j_max):
        v, a, amax, jmax = float(v), float(a), float(amax), float(jmax)
        # On a path the speed never goes negative: only states whose stop does not reverse.
        if v < 0.0 or (a < 0.0 and v < a * a / (2 * jmax)) or time_to_stop(v, a, amax, jmax) > 1.0:
            continue
        gen = SCurveProfile(1e9, amax, jmax, step_t, state=PathState(0.0, v, a))
        n = 0
        while not (gen.state.v == 0.0 and gen.state.a == 0.0):
            gen.step(0.0)
            n += 1
        t = time_to_stop(v, a, amax, jmax)
        assert t <= n * step_t + 1e-12 <= t + step_t + 1e-9
        assert gen.state.s == pytest.approx(distance_to_stop(v, a, amax, jmax), abs=step_t * (v + a * a / jmax) + 1e-9)
        checked += 1
    assert checked > 100
