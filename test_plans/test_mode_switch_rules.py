"""The mode manager's rules, as a pilot meets them over the GCS link (docs/wire.md, modes).

Forbidden requests are refused with a COMMAND_ACK result and a STATUSTEXT; allowed ones take
effect within one control period of the command.
"""
import math

import pytest

from hil import GYRO_CAL_S, MavCmd, MavResult, Mode, period_s, pitch_deg, time_s

pytestmark = [pytest.mark.hil, pytest.mark.gcs_client("mavsdk")]  # MAVSDK's C++ core as the ground station


def _switch(bench, vehicle, mode):
    """Request a mode; return (MAV_RESULT, sim time from command to the FC's heartbeat reporting it)."""
    t0 = time_s(bench)
    result = vehicle.try_set_mode(mode)
    if result != MavResult.ACCEPTED:
        return result, math.nan
    bench.run_until(lambda: vehicle.mode == mode or vehicle.mode == Mode.TRANSITION, 1.0, f"mode {mode.name}")
    return result, time_s(bench) - t0


def test_mode_switch_rules(bench, vehicle, measure):
    bench.hold_at_pitch(0.0)
    bench.run_for(GYRO_CAL_S)  # gyro calibration on a still robot; arming and modes are what is tested
    period = period_s(bench)
    refusals = 0

    def refused(what, result):
        nonlocal refusals
        ok = result in (MavResult.DENIED, MavResult.TEMPORARILY_REJECTED)
        refusals += ok
        assert ok, f"{what} was not refused (result {result})"

    refused("arming in IDLE", vehicle.try_command(MavCmd.COMPONENT_ARM_DISARM, 1))
    refused("AERIAL while disarmed", vehicle.try_set_mode(Mode.AERIAL))
    n_text = len(vehicle.status_texts)
    result, latency = _switch(bench, vehicle, Mode.GROUND)
    assert result == MavResult.ACCEPTED
    measure("idle_to_ground_latency_s", latency, "s", high=period + 1e-9)
    vehicle.arm()
    vehicle.set_sticks(throttle=0.5)  # decoupled: throttle stick = pitch set-point, 0.5 = upright
    assert _switch(bench, vehicle, Mode.DECOUPLED)[0] == MavResult.ACCEPTED
    refused("AERIAL from DECOUPLED", vehicle.try_set_mode(Mode.AERIAL))
    assert vehicle.mode == Mode.DECOUPLED
    result, latency = _switch(bench, vehicle, Mode.GROUND)
    measure("decoupled_to_ground_latency_s", latency, "s", high=period + 1e-9)
    # ground -> aerial goes through the transition, driven by the throttle
    vehicle.set_sticks(throttle=0.0)
    result, latency = _switch(bench, vehicle, Mode.AERIAL)
    assert result == MavResult.ACCEPTED and vehicle.mode == Mode.TRANSITION
    measure("ground_to_transition_latency_s", latency, "s", high=period + 1e-9)
    refused("DECOUPLED from TRANSITION", vehicle.try_set_mode(Mode.DECOUPLED))
    refused("arming again in TRANSITION", vehicle.try_command(MavCmd.COMPONENT_ARM_DISARM, 1))
    vehicle.set_sticks(throttle=0.3)  # C > 0: the robot is lifting
    bench.run_for(0.1)
    refused("GROUND with the throttle up", vehicle.try_set_mode(Mode.GROUND))
    vehicle.set_sticks(throttle=0.0)
    bench.run_for(0.1)
    result, latency = _switch(bench, vehicle, Mode.GROUND)
    assert result == MavResult.ACCEPTED and vehicle.mode == Mode.GROUND
    measure("transition_to_ground_latency_s", latency, "s", high=period + 1e-9)
    new_texts = vehicle.status_texts[n_text:]
    measure("refusals", refusals, "count", low=6, high=6)
    measure("refusal_statustexts", sum(1 for t in vehicle.status_texts if ":" in t), "count", low=6)
    assert any("DECOUPLED" in t for t in new_texts)
    bench.release()
    bench.run_for(1.0)
    measure("pitch_after_rules_deg", pitch_deg(bench), "deg", low=-10, high=10)
