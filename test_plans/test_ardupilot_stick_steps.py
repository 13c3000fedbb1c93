"""Real ArduCopter follows +-10 deg roll and pitch stick steps in ALT_HOLD on the DoubleBee model
(docs/sitl.md). Run with `--fc ardupilot-sitl`.

ArduCopter maps full stick to ANGLE_MAX (30 deg in its defaults, read from the FC), so a third
of the stick asks for 10 deg. Each step is held 2 s; the error is the mean absolute difference
between the true angle (sim ground truth) and the step over its last second, with the aerial
plan's limit of 3 deg (test_aerial_takeoff_hover_land.py). Forward stick pitches the nose
down, toward +x: in the bench's paper sign that is a positive pitch (hil/plans/pilot.py).
"""
import pytest

from hil import CopterMode, StandConfig, arm_when_ready, roll_pitch_deg, time_s, truth

pytestmark = [pytest.mark.hil, pytest.mark.firmware("ardupilot")]

HOVER_M = 1.0
STEP_DEG = 10.0
STEP_S = 2.0
TRACKING_LIMIT_DEG = 3.0
ALTITUDE_LIMIT_M = 0.3


def test_ardupilot_stick_steps(bench, vehicle, measure):
    bench.stand(0.0, StandConfig(catch_within_m=0.05))
    arm_when_ready(bench, vehicle, CopterMode.ALT_HOLD)
    angle_max_deg = vehicle.get_param("ANGLE_MAX") / 100.0  # centidegrees
    vehicle.set_sticks(throttle=0.7)
    bench.run_until(lambda: truth(bench).position_m[2] >= HOVER_M - 0.15, 20.0, "climb to 1 m")
    vehicle.set_sticks(throttle=0.5)
    bench.run_for(3.0)

    stick = STEP_DEG / angle_max_deg
    lowest = highest = truth(bench).position_m[2]
    for axis, sign in (("roll", 1), ("roll", -1), ("pitch", 1), ("pitch", -1)):
        with bench.trace(lambda b: (roll_pitch_deg(truth(b)), truth(b).position_m[2])) as tr:
            t0 = time_s(bench)
            vehicle.set_sticks(throttle=0.5, **{axis: sign * stick})
            bench.run_for(STEP_S)
            vehicle.set_sticks(throttle=0.5)
            bench.run_for(STEP_S)  # back to level, and the drift it built up braked
        i = 0 if axis == "roll" else 1
        settled = [v[i] for t, (v, _) in tr if t0 + STEP_S - 1.0 <= t < t0 + STEP_S]
        err = sum(abs(v - sign * STEP_DEG) for v in settled) / len(settled)
        measure(f"{axis}_{'+' if sign > 0 else '-'}10_tracking_error_deg", err, "deg", high=TRACKING_LIMIT_DEG)
        lowest = min(lowest, *(z for _, (_, z) in tr))
        highest = max(highest, *(z for _, (_, z) in tr))
    measure("altitude_lowest_m", lowest, "m", low=HOVER_M - ALTITUDE_LIMIT_M)
    measure("altitude_highest_m", highest, "m", high=HOVER_M + ALTITUDE_LIMIT_M)
    vehicle.set_mode(CopterMode.LAND)
    bench.run_until(lambda: not vehicle.armed, 40.0, "ArduPilot disarms after landing")
