"""Aerial mode and the aerial-ground transition (paper sections III-A, III-C, IV-E).

From upright in ground mode the pilot raises the throttle through the transition, takes off
to a hover, follows roll and pitch stick steps of +-10 deg, and lands back into ground mode.
Paper: roll and pitch follow the stick; takeoff and landing show no large oscillation.
The transition scale C is read from the FC's own TRANS_C telemetry. Attitude and altitude
are measured from sim ground truth.
"""
import pytest

from hil import AltitudePilot, Mode, pitch_deg, roll_pitch_deg, stand_up_and_arm, time_s, truth

pytestmark = [pytest.mark.hil, pytest.mark.gcs_client("mavsdk")]  # MAVSDK's C++ core as the ground station

HOVER_M = 1.0
ANGLE_MAX_DEG = 30.0          # PILOT_ANGLE_MAX: full stick
STEP_DEG = 10.0
STEP_S = 2.0
EXCURSION_LIMIT_DEG = 15.0
TRACKING_LIMIT_DEG = 3.0


def test_aerial_takeoff_hover_land(bench, vehicle, measure):
    stand_up_and_arm(bench, vehicle, Mode.GROUND)  # held upright through the gyro calibration
    bench.run_for(1.0)
    hover = vehicle.get_param("TRANS_T_HOVER")
    pilot = AltitudePilot(hover_throttle=hover, angle_max_rad=vehicle.get_param("PILOT_ANGLE_MAX"))
    attitude = lambda b: max(abs(a) for a in roll_pitch_deg(truth(b)))

    # --- takeoff: throttle ramp through the transition --------------------------------------
    vehicle.set_mode(Mode.AERIAL)
    assert vehicle.mode == Mode.TRANSITION
    n_c = len(vehicle.named_values.get("TRANS_C", []))
    ramp_s, top = 3.0, 0.8
    with bench.trace(attitude) as takeoff:
        t0 = time_s(bench)
        while time_s(bench) - t0 < ramp_s:
            vehicle.set_sticks(throttle=top * (time_s(bench) - t0) / ramp_s)
            bench.step()
        c_ramp = [c for _, c in vehicle.named_values["TRANS_C"][n_c:]]
        t0 = time_s(bench)
        while time_s(bench) - t0 < 4.0:
            vehicle.set_sticks(throttle=pilot.throttle(truth(bench), HOVER_M), **pilot.stop_drift(truth(bench)))
            bench.step()
    measure("takeoff_max_attitude_deg", max(a for _, a in takeoff), "deg", high=EXCURSION_LIMIT_DEG)
    measure("trans_c_decreases_during_ramp", sum(1 for a, b in zip(c_ramp, c_ramp[1:]) if b < a - 1e-9), "count", high=0)
    measure("trans_c_start", c_ramp[0], "1", high=0.05)
    measure("trans_c_end", c_ramp[-1], "1", low=1.0)
    measure("hover_altitude_m", truth(bench).position_m[2], "m", low=HOVER_M - 0.2, high=HOVER_M + 0.2)
    assert vehicle.mode == Mode.AERIAL

    # --- stick steps: roll and pitch, +-10 deg -----------------------------------------------
    stick = STEP_DEG / ANGLE_MAX_DEG
    for axis, sign in (("roll", 1), ("roll", -1), ("pitch", 1), ("pitch", -1)):
        with bench.trace(lambda b: roll_pitch_deg(truth(b))) as tr:
            t0 = time_s(bench)
            while time_s(bench) - t0 < STEP_S:
                vehicle.set_sticks(throttle=pilot.throttle(truth(bench), HOVER_M), **{axis: sign * stick})
                bench.step()
        i = 0 if axis == "roll" else 1
        settled = [v[i] for t, v in tr if t >= t0 + STEP_S - 1.0]
        err = sum(abs(v - sign * STEP_DEG) for v in settled) / len(settled)
        measure(f"{axis}_{'+' if sign > 0 else '-'}10_tracking_error_deg", err, "deg", high=TRACKING_LIMIT_DEG)

    # --- landing: descend, then throttle to idle through the transition ------------------------
    with bench.trace(attitude) as landing:
        t0 = time_s(bench)
        throttle = hover
        while time_s(bench) - t0 < 6.0:
            target = max(0.0, HOVER_M * (1 - (time_s(bench) - t0) / 5.0))
            throttle = pilot.throttle(truth(bench), target)
            vehicle.set_sticks(throttle=throttle, **pilot.stop_drift(truth(bench)))
            bench.step()
        t0, start, ramp_s = time_s(bench), throttle, 3.0  # on the ground: throttle smoothly to idle
        while time_s(bench) - t0 < ramp_s:
            vehicle.set_sticks(throttle=start * (1 - (time_s(bench) - t0) / ramp_s))
            bench.step()
        vehicle.set_sticks(throttle=0.0)
        bench.run_for(2.0)
    measure("landing_max_attitude_deg", max(a for _, a in landing), "deg", high=EXCURSION_LIMIT_DEG)
    measure("pitch_after_landing_deg", abs(pitch_deg(bench)), "deg", high=3.0)
    assert vehicle.mode == Mode.GROUND, f"not back in ground mode: {vehicle.mode}"
    assert [m for _, m in vehicle.mode_changes][-3:] == [Mode.AERIAL, Mode.TRANSITION, Mode.GROUND]
