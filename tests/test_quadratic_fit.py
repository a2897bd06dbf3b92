import math

import numpy as np
import pytest

from printserver.motion.quadratic_fit import first_crossing, fit_points, fit_uniform


def test_eqs_8_to_10_recover_an_exact_quadratic_forward_in_time():
    ts = 0.001
    f = lambda t: 3.0 * t * t - 2.0 * t + 5.0  # noqa: E731
    a, b, c = fit_uniform(f(0.0), f(-ts), f(-2 * ts), ts)
    assert (a, b, c) == pytest.approx((3.0, -2.0, 5.0), rel=1e-6)


def test_fit_points_generalises_eqs_8_to_10():
    rng = np.random.default_rng(7)
    for _ in range(200):
        p = rng.normal(size=3) * 10
        ts = rng.uniform(1e-4, 1e-2)
        u = fit_uniform(p[0], p[1], p[2], ts)
        (ga,), (gb,) = fit_points(0.0, [p[0]], -ts, [p[1]], -2 * ts, [p[2]])
        assert (ga, gb) == pytest.approx(u[:2], rel=1e-9, abs=1e-6)


def test_fit_points_nonuniform_spacing_one_row_per_joint():
    rng = np.random.default_rng(11)
    for _ in range(200):
        a, b, c = rng.normal(size=(3, 4))
        x0 = rng.uniform(0, 100)
        x1 = x0 - rng.uniform(0.1, 5)
        x2 = x1 - rng.uniform(0.1, 5)
        y = lambda x: a * (x - x0) ** 2 + b * (x - x0) + c  # noqa: E731
        fa, fb = fit_points(x0, y(x0).tolist(), x1, y(x1).tolist(), x2, y(x2).tolist())
        assert len(fa) == len(fb) == 4
        np.testing.assert_allclose(fa, a, atol=1e-8)
        np.testing.assert_allclose(fb, b, atol=1e-8)


def test_fit_points_refuses_coincident_samples():
    with pytest.raises(ValueError, match="distinct"):
        fit_points(1.0, [0.0], 1.0, [0.0], 0.5, [0.0])


def test_first_crossing_is_the_smallest_positive_root():
    # (u - 1)(u - 3) = u^2 - 4u + 3 crosses 0 at 1 and 3.
    assert first_crossing(1.0, -4.0, 3.0, 0.0) == pytest.approx(1.0)
    assert first_crossing(1.0, -4.0, 3.0, -2.0) == math.inf  # never reaches -2 (minimum -1)
    assert first_crossing(0.0, 2.0, 1.0, 5.0) == pytest.approx(2.0)
    assert first_crossing(0.0, 2.0, 1.0, 0.0) == math.inf  # only in the past
    assert first_crossing(0.0, 0.0, 1.0, 5.0) == math.inf
    # Tiny curvature is handled without cancellation.
    assert first_crossing(1e-15, 1.0, 0.0, 1e-3) == pytest.approx(1e-3, rel=1e-9)


def test_first_crossing_randomized_against_numpy_roots():
    rng = np.random.default_rng(3)
    for _ in range(500):
        a, b, c, lim = rng.normal(size=4)
        r = np.roots([a, b, c - lim])
        pos = [x.real for x in r if abs(x.imag) < 1e-12 and x.real > 0]
        expect = min(pos) if pos else math.inf
        got = first_crossing(a, b, c, lim)
        if expect == math.inf:
            assert got == math.inf
        else:
            assert got == pytest.approx(expect, rel=1e-7)
