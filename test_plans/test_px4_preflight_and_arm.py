"""Real PX4's preflight checks and arming on the DoubleBee bench: with HIL_GPS its home is set
where the vehicle file puts the world, its preflight checks pass (SYS_STATUS's pre-arm bit),
and it arms in Stabilized and in Position, then disarms by itself, landed, once
COM_DISARM_PRFLT has passed without a take-off. Run with `--fc px4-sitl` (docs/wire.md).

The robot stands upright on a take-off stand, so PX4 sees a vehicle at rest on the ground; at
idle thrust the propellers never lift it off the stand (airframe fixtures/px4/doublebee_bicopter).

What this plan found: the barometer read sea-level pressure while HIL_GPS put the world at
488 m, so EKF2's baro innovations were 25 m after 20 s, PX4 refused Position with "height
estimate not stable", and Stabilized armed anyway. The barometer now sits at the GPS's home
altitude (sim_server/plant.py).

PX4 reports modes and arming in its 1 Hz HEARTBEAT, so times read from it are good to 1 s.
"""
import math

import pytest

from hil import Px4Mode, arm_when_ready, truth

pytestmark = [pytest.mark.hil, pytest.mark.firmware("px4")]

EARTH_RADIUS_M = 6_378_137.0
PREARM_CHECK = 0x10000000   # SYS_STATUS sensor bit MAV_SYS_STATUS_PREARM_CHECK: healthy = checks pass
ON_GROUND = 1               # EXTENDED_SYS_STATE.landed_state MAV_LANDED_STATE_ON_GROUND
HEARTBEAT_S = 1.0           # the quantum of a time read from HEARTBEAT
HOME_LIMIT_M = 2.0          # HIL_GPS's noise: 0.3 m horizontal, 0.5 m vertical per fix


def _armed_then_auto_disarmed(bench, vehicle, mode) -> tuple[float, float]:
    """Arm in `mode` on the stand; (sim time it took to be ready, time armed until PX4 disarmed it)."""
    ready_s = arm_when_ready(bench, vehicle, mode, timeout_s=60.0)
    bench.run_until(lambda: vehicle.armed and vehicle.custom_mode == mode, 3.0, f"armed in {mode.name} (HEARTBEAT)")
    armed_at = bench.time_s
    bench.run_until(lambda: not vehicle.armed, 30.0, f"PX4's own disarm after arming in {mode.name}")
    return ready_s, bench.time_s - armed_at


def test_px4_preflight_and_arm(bench, vehicle, measure):
    bench.stand(0.0)
    t0 = bench.time_s
    bench.run_until(lambda: "HOME_POSITION" in vehicle.last, 60.0, "PX4's HOME_POSITION")
    bench.run_for(5.0)  # EKF2 settles; home is where the vehicle stood when it was set
    gps = bench.params.sensors.gps
    home = vehicle.last["HOME_POSITION"]
    north = math.radians(home.latitude * 1e-7 - gps.home_lat_deg) * EARTH_RADIUS_M
    east = math.radians(home.longitude * 1e-7 - gps.home_lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(gps.home_lat_deg))
    measure("home_horizontal_error_m", math.hypot(north, east), "m", high=HOME_LIMIT_M)
    up = gps.home_alt_m + truth(bench).position_m[2]
    measure("home_altitude_error_m", abs(home.altitude * 1e-3 - up), "m", high=HOME_LIMIT_M)

    prflt_s = vehicle.get_param("COM_DISARM_PRFLT")
    bench.run_until(lambda: vehicle.last["SYS_STATUS"].onboard_control_sensors_health & PREARM_CHECK, 60.0,
                    "PX4's pre-arm checks passing (SYS_STATUS)")
    measure("preflight_ok_after_s", bench.time_s - t0, "s", high=60.0)

    for mode in (Px4Mode.STABILIZED, Px4Mode.POSCTL):
        _, armed_s = _armed_then_auto_disarmed(bench, vehicle, mode)
        measure(f"{mode.name.lower()}_auto_disarm_s", armed_s, "s", low=prflt_s - HEARTBEAT_S,
                high=prflt_s + 2 * HEARTBEAT_S)
        measure(f"{mode.name.lower()}_landed_state", vehicle.landed_state, "", low=ON_GROUND, high=ON_GROUND)
    measure("left_the_stand", 0.0 if bench.on_stand else 1.0, "", high=0.0)
