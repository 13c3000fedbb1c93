import math
import pytest

from hil.analysis import overshoot, rms, settle_time_s, window


def test_settle_time_is_when_it_enters_the_band_for_good():
    t = [i * 0.1 for i in range(30)]
    x = [10, 8, 5, 2, -1, -4, -2, 1, 0.5, 0.2] + [0.1] * 20
    assert settle_time_s(t, x, band=3.0) == pytest.approx(0.6)
    assert settle_time_s(t, x, band=3.0, t0=0.2) == pytest.approx(0.4)
    assert settle_time_s(t, [5.0] * 30, band=3.0) == math.inf
    assert settle_time_s(t, [0.0] * 30, band=3.0) == 0.0


def test_overshoot_and_rms():
    assert overshoot([-20, -5, 2, 4, 1, 0], initial=-20) == 4
    assert overshoot([-20, -10, -1], initial=-20) == 0.0
    assert overshoot([20, 3, -2.5, 0], initial=20) == 2.5
    assert rms([3, -3, 3, -3]) == 3 and math.isnan(rms([]))
    assert window([0, 1, 2, 3], [9, 8, 7, 6], 2) == [7, 6]
