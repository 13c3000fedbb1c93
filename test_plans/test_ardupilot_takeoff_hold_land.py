"""Real ArduCopter (BiCopter frame) flies the DoubleBee model: take-off from the stand, ALT_HOLD
at 1 m for 15 s, LAND back onto the stand (docs/sitl.md). Run with `--fc ardupilot-sitl`.

ArduPilot's own firmware, built for SITL, runs its own estimator on the bench's IMU and pose
over its JSON backend; the plan drives it as a pilot does, with MANUAL_CONTROL sticks on its
own MAVLink port. Everything is measured from the sim's ground truth, with the aerial plan's
limits (test_aerial_takeoff_hover_land.py): hover within 0.2 m, attitude excursions within 15
deg, stick tracking within 3 deg. The landing must end in ArduPilot's land detector disarming
it, not its crash check.
"""
import pytest

from hil import CopterMode, StandConfig, arm_when_ready, roll_pitch_deg, time_s, truth

pytestmark = [pytest.mark.hil, pytest.mark.firmware("ardupilot")]

HOVER_M = 1.0
HOLD_S = 15.0
ALTITUDE_LIMIT_M = 0.2
EXCURSION_LIMIT_DEG = 15.0
HOLD_ATTITUDE_LIMIT_DEG = 3.0
SERVO_SPREAD_LIMIT_DEG = 10.0   # a yaw oscillation through the tilts swings them by tens of degrees
CLIMB_STICK = 0.7               # throttle stick above centre: ALT_HOLD climbs
CENTRE_STICK = 0.5              # centred: ALT_HOLD holds the altitude it has


def test_ardupilot_takeoff_hold_land(bench, vehicle, measure):
    bench.stand(0.0, StandConfig(catch_within_m=0.05))   # upright, held until the thrust lifts it
    armed_s = arm_when_ready(bench, vehicle, CopterMode.ALT_HOLD)
    measure("armed_after_boot_s", armed_s, "s", high=60.0)
    attitude = lambda b: max(abs(a) for a in roll_pitch_deg(truth(b)))

    # --- take-off: stick up until 1 m, then centred -----------------------------------------
    vehicle.set_sticks(throttle=CLIMB_STICK)
    with bench.trace(attitude) as climb:
        bench.run_until(lambda: truth(bench).position_m[2] >= HOVER_M - 0.15, 20.0, "climb to 1 m")  # it brakes after
    assert not bench.on_stand
    measure("takeoff_max_attitude_deg", max(a for _, a in climb), "deg", high=EXCURSION_LIMIT_DEG)

    # --- ALT_HOLD for 15 s ---------------------------------------------------------------------
    vehicle.set_sticks(throttle=CENTRE_STICK)
    bench.run_for(2.0)  # ALT_HOLD brakes the climb and settles
    hold = bench.run_for(HOLD_S, lambda b: (truth(b).position_m[2], roll_pitch_deg(truth(b)), truth(b).tilt_rad))
    heights = [z for _, (z, _, _) in hold]
    measure("hold_altitude_error_m", max(abs(z - HOVER_M) for z in heights), "m", high=ALTITUDE_LIMIT_M)
    measure("hold_max_roll_pitch_deg", max(max(abs(a) for a in rp) for _, (_, rp, _) in hold), "deg",
            high=HOLD_ATTITUDE_LIMIT_DEG)
    for i, side in enumerate(("left", "right")):
        tilts = [t[i] for _, (_, _, t) in hold]
        measure(f"hold_tilt_{side}_spread_deg", (max(tilts) - min(tilts)) * 57.29577951308232, "deg",
                high=SERVO_SPREAD_LIMIT_DEG)
    assert vehicle.custom_mode == CopterMode.ALT_HOLD and vehicle.armed

    # --- LAND onto the stand ----------------------------------------------------------------------
    vehicle.set_mode(CopterMode.LAND)
    t0 = time_s(bench)
    with bench.trace(attitude) as landing:
        bench.run_until(lambda: not vehicle.armed, 40.0, "ArduPilot disarms after landing")
    measure("land_to_disarm_s", time_s(bench) - t0, "s", high=30.0)
    measure("landing_max_attitude_deg", max(a for _, a in landing), "deg", high=EXCURSION_LIMIT_DEG)
    crashes = [t for t in vehicle.status_texts if t.startswith("Crash")]
    measure("crash_check_disarms", len(crashes), "count", high=0)
    measure("on_stand_after_landing", 1.0 if bench.on_stand else 0.0, "1", low=1.0)
