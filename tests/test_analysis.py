import math
import pytest

from hil.plans.analysis import overshoot, rms, settle_time_s, window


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


def test_hf_rms_keeps_the_buzz_and_drops_the_slow_motion():
    from hil import hf_rms
    t = [i * 0.0025 for i in range(4000)]  # 10 s at 400 Hz
    slow = [0.3 * math.sin(2 * math.pi * 0.5 * ti) for ti in t]
    buzz = [0.02 * math.sin(2 * math.pi * 60.0 * ti) for ti in t]
    assert hf_rms(t, slow, 5.0) < 0.3 / 50  # a balance at 0.5 Hz is not a buzz: under 2 % of it leaks
    assert hf_rms(t, [a + b for a, b in zip(slow, buzz)], 5.0) == pytest.approx(0.02 / math.sqrt(2), rel=0.05)
    assert math.isnan(hf_rms(t[:10], buzz[:10], 5.0))  # shorter than its window
