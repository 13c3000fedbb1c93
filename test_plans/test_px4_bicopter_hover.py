"""Real PX4 flies DoubleBee's aerial mode: take-off from the stand in Position mode, a 15 s hover
at 1 m, PX4's LAND back onto the stand, disarmed by its land detector. Run with `--fc px4-sitl`
(docs/wire.md).

The airframe is fixtures/px4/doublebee_bicopter.params: PX4's control allocation for a
multirotor with tilting rotors (CA_AIRFRAME 8), two rotors on the axle's line, each on a tilt
servo that pitches and yaws (CA_SV_TLn_CT 3): a bicopter, as the paper's aerial mode flies it.
Roll is differential thrust, pitch common tilt, yaw differential tilt. Its outputs drive the
model through fixtures/px4/doublebee_bicopter_outputs.toml. Measured from the sim's ground truth
with the aerial plan's limits (test_aerial_takeoff_hover_land.py, as the ArduPilot plan):
altitude within 0.2 m, attitude within 15 deg while moving and 3 deg in the hover. In Position
mode PX4 holds where its GPS says it is, and a receiver's error wanders (0.3 m std, 30 s
correlation, the vehicle file's), so the hover stays within 5 of its std (1.5 m) of where it took
off: a working position loop wandered 0.37-0.78 m over seeds 1-6; without one (Altitude mode) it drifted 10 m
in 20 s.
"""
import math

import pytest

from hil import Px4Mode, StandConfig, arm_when_ready, roll_pitch_deg, time_s, truth

pytestmark = [pytest.mark.hil, pytest.mark.firmware("px4")]

HOVER_M = 1.0
HOLD_S = 15.0
ALTITUDE_LIMIT_M = 0.2
POSITION_LIMIT_STDS = 5.0  # of the GPS's position error
EXCURSION_LIMIT_DEG = 15.0
HOLD_ATTITUDE_LIMIT_DEG = 3.0
CLIMB_STICK = 0.8    # throttle stick above centre: Position mode climbs
CENTRE_STICK = 0.5   # centred: it holds its altitude and position
PREARM_CHECK = 0x10000000  # SYS_STATUS: MAV_SYS_STATUS_PREARM_CHECK


def test_px4_bicopter_hover(bench, vehicle, measure):
    bench.stand(0.0, StandConfig(catch_within_m=0.05))
    bench.run_until(lambda: "SYS_STATUS" in vehicle.last
                    and vehicle.last["SYS_STATUS"].onboard_control_sensors_health & PREARM_CHECK, 60.0,
                    "PX4's pre-arm checks passing (SYS_STATUS)")
    arm_when_ready(bench, vehicle, Px4Mode.POSCTL, timeout_s=30.0)
    bench.run_until(lambda: vehicle.armed, 3.0, "armed (HEARTBEAT)")
    x0, y0, _ = truth(bench).position_m
    attitude = lambda b: max(abs(a) for a in roll_pitch_deg(truth(b)))

    vehicle.set_sticks(throttle=CLIMB_STICK)
    with bench.trace(attitude) as climb:
        bench.run_until(lambda: truth(bench).position_m[2] >= HOVER_M, 20.0, "climb to 1 m")
    assert not bench.on_stand
    measure("takeoff_max_attitude_deg", max(a for _, a in climb), "deg", high=EXCURSION_LIMIT_DEG)

    vehicle.set_sticks(throttle=CENTRE_STICK)
    bench.run_for(2.0)  # it brakes the climb
    hold = bench.run_for(HOLD_S, lambda b: (truth(b).position_m, roll_pitch_deg(truth(b))))
    measure("hold_altitude_error_m", max(abs(p[2] - HOVER_M) for _, (p, _) in hold), "m", high=ALTITUDE_LIMIT_M)
    measure("hold_position_error_m", max(math.hypot(p[0] - x0, p[1] - y0) for _, (p, _) in hold), "m",
            high=POSITION_LIMIT_STDS * bench.params.sensors.gps.noise_m)
    measure("hold_max_roll_pitch_deg", max(max(abs(a) for a in rp) for _, (_, rp) in hold), "deg",
            high=HOLD_ATTITUDE_LIMIT_DEG)
    assert vehicle.custom_mode == Px4Mode.POSCTL and vehicle.armed

    vehicle.set_mode(Px4Mode.AUTO_LAND)
    t0 = time_s(bench)
    with bench.trace(attitude) as landing:
        bench.run_until(lambda: not vehicle.armed, 40.0, "PX4 disarms after landing")
    measure("land_to_disarm_s", time_s(bench) - t0, "s", high=30.0)
    measure("landing_max_attitude_deg", max(a for _, a in landing), "deg", high=EXCURSION_LIMIT_DEG)
    measure("on_stand_after_landing", 1.0 if bench.on_stand else 0.0, "1", low=1.0)
