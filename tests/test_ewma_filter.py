import math

import numpy as np
import pytest

from printserver.motion.ewma_filter import EwmaFilter, filter_factor, filter_points, gain, time_constant


def test_paper_section_4_8_gives_about_25_points():
    m = filter_points(3000.0, 40000.0, 0.001)
    assert m == pytest.approx(24.65, abs=0.01)
    assert round(m) == 25
    assert filter_factor(m) == pytest.approx(m / (m + 1))


def test_eq_17_gives_95_percent_gain_at_the_s_curve_frequency():
    m = filter_points(3000.0, 40000.0, 0.001)
    tau = time_constant(m, 0.001)
    omega = 40000.0 / 3000.0  # the inverse of the rise time of eq. 1
    assert gain(tau, omega) == pytest.approx(0.95, rel=1e-9)


def test_filter_matches_eq_11_and_the_first_order_step_response():
    m = 24.65
    f = EwmaFilter(filter_factor(m), 2)
    f.update([0.0, 1.0])
    out = None
    for _ in range(25):
        out = f.update([1.0, 1.0])
    # A step through the discrete lag reaches 1 - alpha^k; after k = m steps about 1 - 1/e.
    assert out[0] == pytest.approx(1.0 - filter_factor(m) ** 25, rel=1e-12)
    assert 0.6 < out[0] < 0.66
    assert out[1] == 1.0


def test_filter_attenuates_step_oscillation_but_passes_the_s_curve_band():
    ts = 0.001
    m = filter_points(3000.0, 40000.0, ts)
    t = np.arange(0, 2.0, ts)
    for freq_hz, lo, hi in ((40000.0 / 3000.0 / (2 * math.pi), 0.93, 0.97), (100.0, 0.0, 0.1)):
        f = EwmaFilter(filter_factor(m), 1)
        ys = [f.update([math.sin(2 * math.pi * freq_hz * ti)])[0] for ti in t]
        amp = max(abs(y) for y in ys[len(ys) // 2 :])
        assert lo <= amp <= hi


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError):
        filter_points(0.0, 1.0, 0.001)
    with pytest.raises(ValueError):
        EwmaFilter(1.0, 2)
