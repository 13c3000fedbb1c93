"""Decoupled mode: drive forward at -60 deg, then stop (paper section IV-D, driving).

Paper: it holds -60 deg while driving forward; the pitch drops 2.5 deg when the wheels start,
returns within 2.5 s and stays within 3 deg while moving; after stopping it oscillates +-3 deg
and settles in under 2 s. The pilot holds the pitch with the throttle stick (set-point) and
drives with the pitch stick (speed). Measured from sim ground truth.
"""
import pytest

from hil import Mode, pitch_deg, settle_time_s, stand_up_and_arm, time_s, truth

pytestmark = pytest.mark.hil

HOLD_DEG = -60.0
DRIVE_STICK = 0.5        # half stick: v_d = 0.5 m/s (PILOT_SPEED_MAX = 1 m/s)
DRIVE_S = 6.0
AFTER_S = 4.0
RETURN_BAND_DEG = 1.0    # "returns": back within 1 deg of the set-point
SETTLE_BAND_DEG = 1.0


def test_decoupled_drive_at_minus60(bench, vehicle, measure):
    throttle = (HOLD_DEG / 90.0 + 1.0) / 2.0
    # lying still on its back while the FC calibrates its gyro; throttle stick at -90 deg, armed
    stand_up_and_arm(bench, vehicle, Mode.DECOUPLED, pitch_deg=-90.0, held=False, throttle=0.0)
    vehicle.set_sticks(throttle=throttle)
    pitch_err = lambda: pitch_deg(bench) - HOLD_DEG
    bench.wait_and_maintain(pitch_err, 0.0, 1.0, 2.0, 8.0, "holding -60 deg before driving")
    x0 = truth(bench).position_m[0]

    vehicle.set_sticks(throttle=throttle, pitch=DRIVE_STICK)
    t_start = time_s(bench)
    drive = bench.run_for(DRIVE_S, probe=lambda b: (pitch_err(), truth(b).velocity_m_s[0]))
    vehicle.set_sticks(throttle=throttle, pitch=0.0)
    t_stop = time_s(bench)
    after = bench.run_for(AFTER_S, probe=lambda b: pitch_err())

    t = [ti for ti, _ in drive]
    err = [e for _, (e, _) in drive]
    first_s = [abs(e) for ti, e in zip(t, err) if ti - t_start <= 1.0]
    measure("pitch_drop_at_start_deg", max(first_s), "deg", high=2.5)
    ret = settle_time_s(t, err, RETURN_BAND_DEG, t0=t_start)
    measure("return_time_s", ret, "s", high=2.5)
    # after it returned (a run that never returned: over the whole drive, which fails above anyway)
    moving = [abs(e) for ti, e in zip(t, err) if ti - t_start >= ret] or [abs(e) for e in err]
    measure("pitch_error_while_moving_deg", max(moving), "deg", high=3.0)
    measure("distance_driven_m", truth(bench).position_m[0] - x0, "m", low=0.5)
    measure("speed_while_moving_m_s", sum(v for _, (_, v) in drive[len(drive) // 2:]) / (len(drive) - len(drive) // 2),
            "m/s", low=0.1)
    ta = [ti for ti, _ in after]
    ea = [e for _, e in after]
    measure("oscillation_after_stop_deg", max(abs(e) for e in ea), "deg", high=3.0)
    measure("settle_after_stop_s", settle_time_s(ta, ea, SETTLE_BAND_DEG, t0=t_stop), "s", high=2.0)
