import math

import pytest

from printserver.motion.soft_limits import abort_speed, proximity_factor, soft_range


def test_eq_19_abort_speed_of_the_paper():
    assert abort_speed(3000.0, 6.6) == pytest.approx(199.0, abs=0.05)
    assert abort_speed(3000.0, 0.0) == 0.0


def test_soft_range_narrows_and_refuses_an_empty_range():
    assert soft_range(-150.0, 150.0, 6.6) == (-143.4, 143.4)
    assert soft_range(None, None, 6.6) == (-math.inf, math.inf)
    with pytest.raises(ValueError, match="x: soft buffer"):
        soft_range(-1.0, 1.0, 1.0, name="x")


def test_proximity_is_linear_towards_the_limit_and_ignores_the_other_side():
    assert proximity_factor(0.0, 1.0, -10.0, 10.0, 5.0) == 1.0
    assert proximity_factor(7.5, 1.0, -10.0, 10.0, 5.0) == pytest.approx(0.5)
    assert proximity_factor(10.0, 1.0, -10.0, 10.0, 5.0) == 0.0
    assert proximity_factor(7.5, -1.0, -10.0, 10.0, 5.0) == 1.0  # leaving the limit
    assert proximity_factor(-9.0, -1.0, -10.0, 10.0, 5.0) == pytest.approx(0.2)
    assert proximity_factor(12.0, 1.0, -10.0, 10.0, 5.0) == 0.0
    assert proximity_factor(9.9, 0.0, -10.0, 10.0, 5.0) == 1.0
