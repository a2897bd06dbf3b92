"""The joints' caps that count on the S-curve's jerk limit (feed_plan._relieved_caps), against a
brute-force search of the states the S-curve can be in under a cap, seeded."""

import numpy as np

from printserver.motion.feed_plan import _relieved_caps


def _worst(c: float, q2: float, q1: float, u: float, jerk_j: float) -> float:
    """The largest q2 v^2 + q1 a over v <= c, 0 <= a <= min(u, sqrt(2 J (c - v))): a dense grid
    of speeds, and the largest acceleration at each (the expression grows with a)."""
    v = np.linspace(0.0, c, 200_001)
    a = np.minimum(u, np.sqrt(2.0 * jerk_j * (c - v)))
    return float(np.max(q2 * v * v + q1 * a))


def test_the_relieved_caps_hold_every_reachable_state_and_are_never_below_the_worst_case_caps():
    rng = np.random.default_rng(7)
    gained = []
    for _ in range(400):
        a_j = float(rng.uniform(100.0, 20_000.0))
        q1 = float(rng.uniform(0.01, 3.0))
        u = float(rng.uniform(0.05, 0.98)) * a_j / q1  # within the tangential headroom
        q2 = float(10.0 ** rng.uniform(-5.0, 1.0))
        jerk_j = float(10.0 ** rng.uniform(3.5, 6.0))
        x_old = (a_j - q1 * u) / q2  # the worst-case cap: q2 x + q1 u <= a_j
        x_new = float(_relieved_caps(np.array([x_old]), np.array([q2]), np.array([q1]), np.array([u]), a_j, jerk_j)[0])
        assert x_new >= x_old
        c = np.sqrt(x_new)
        assert _worst(c, q2, q1, u, jerk_j) <= a_j * (1.0 + 1e-6), (a_j, q1, u, q2, jerk_j)
        # Braking states only take from such a joint: the cap must hold the joint cruising too.
        assert q2 * x_new <= a_j * (1.0 + 1e-9)
        gained.append(np.sqrt(x_new / x_old))
    # Not vacuous: the jerk limit lets most of these caps rise, some by far.
    assert np.median(gained) > 1.02 and max(gained) > 1.5
