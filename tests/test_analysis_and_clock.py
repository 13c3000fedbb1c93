import math
import time

import pytest

from hil.analysis import overshoot, rms, settle_time_s, window
from hil.clock import LockstepClock, RealtimeClock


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


def test_realtime_clock_paces_and_lockstep_does_not():
    rt = RealtimeClock()
    t0 = time.perf_counter()
    for k in range(6):
        rt.wait_until(k * 0.01)
    assert time.perf_counter() - t0 >= 0.045
    t0 = time.perf_counter()
    ls = LockstepClock()
    for k in range(1000):
        ls.wait_until(k * 1.0)
    assert time.perf_counter() - t0 < 0.5
