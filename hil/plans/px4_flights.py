"""PX4's flights on the DoubleBee bench, one procedure each, flown the same over any PX4 target:
SITL in lockstep (`--fc px4-sitl`) or HITL on a serial port in real time (`--fc px4-hitl`)."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable

from bridges.mavlink_hil import Px4Mode
from sim_server.stand import StandConfig

from hil.plans.pilot import arm_when_ready, attitude_deg, land_on_stand, roll_pitch_deg

if TYPE_CHECKING:
    from hil.bench.bench import Bench
    from hil.gcs.vehicle import GroundStation

HOVER_M = 1.0
HOLD_S = 15.0
ALTITUDE_LIMIT_M = 0.2
POSITION_LIMIT_STDS = 5.0  # of the GPS's position error
EXCURSION_LIMIT_DEG = 15.0
HOLD_ATTITUDE_LIMIT_DEG = 3.0
CLIMB_STICK = 0.8    # throttle stick above centre: Position mode climbs
CENTRE_STICK = 0.5   # centred: it holds its altitude and position
PREARM_CHECK = 0x10000000  # SYS_STATUS: MAV_SYS_STATUS_PREARM_CHECK


def px4_prearm_ok(bench: "Bench", vehicle: "GroundStation", timeout_s: float = 60.0) -> float:
    """Sim time until PX4's pre-arm checks pass (SYS_STATUS's pre-arm bit healthy)."""
    return bench.run_until(lambda: "SYS_STATUS" in vehicle.last
                           and vehicle.last["SYS_STATUS"].onboard_control_sensors_health & PREARM_CHECK, timeout_s,
                           "PX4's pre-arm checks passing (SYS_STATUS)")


def px4_take_off(bench: "Bench", vehicle: "GroundStation", measure: Callable) -> tuple[float, float]:
    """From the stand in Position mode to 1 m, braked; where it took off (x, y, m, world NWU)."""
    truth = bench.plant.ground_truth
    bench.stand(0.0, StandConfig(catch_within_m=0.05))
    px4_prearm_ok(bench, vehicle)
    arm_when_ready(bench, vehicle, Px4Mode.POSCTL, timeout_s=30.0)
    bench.run_until(lambda: vehicle.armed, 3.0, "armed (HEARTBEAT)")
    x0, y0, _ = truth().position_m
    vehicle.set_sticks(throttle=CLIMB_STICK)
    with bench.trace(attitude_deg) as climb:
        bench.run_until(lambda: truth().position_m[2] >= HOVER_M, 20.0, "climb to 1 m")
    assert not bench.on_stand
    measure("takeoff_max_attitude_deg", max(a for _, a in climb), "deg", high=EXCURSION_LIMIT_DEG)
    vehicle.set_sticks(throttle=CENTRE_STICK)
    bench.run_for(2.0)  # it brakes the climb
    return x0, y0


def px4_hold(bench: "Bench", vehicle: "GroundStation", measure: Callable, x0: float, y0: float,
             hold_s: float = HOLD_S, altitude_limit_m: float = ALTITUDE_LIMIT_M,
             attitude_limit_deg: float = HOLD_ATTITUDE_LIMIT_DEG) -> None:
    """Hover `hold_s` in Position mode at 1 m over where it took off, measured from the truth."""
    truth = bench.plant.ground_truth
    hold = bench.run_for(hold_s, lambda b: (truth().position_m, roll_pitch_deg(truth())))
    measure("hold_altitude_error_m", max(abs(p[2] - HOVER_M) for _, (p, _) in hold), "m", high=altitude_limit_m)
    measure("hold_position_error_m", max(math.hypot(p[0] - x0, p[1] - y0) for _, (p, _) in hold), "m",
            high=POSITION_LIMIT_STDS * bench.params.sensors.gps.noise_m)
    measure("hold_max_roll_pitch_deg", max(max(abs(a) for a in rp) for _, (_, rp) in hold), "deg",
            high=attitude_limit_deg)
    assert vehicle.custom_mode == Px4Mode.POSCTL and vehicle.armed


def px4_land(bench: "Bench", vehicle: "GroundStation", measure: Callable,
             excursion_limit_deg: float = EXCURSION_LIMIT_DEG) -> None:
    """PX4's LAND onto the stand, disarmed by its land detector."""
    land_s, worst_deg = land_on_stand(bench, vehicle, Px4Mode.AUTO_LAND, "PX4")
    measure("land_to_disarm_s", land_s, "s", high=30.0)
    measure("landing_max_attitude_deg", worst_deg, "deg", high=excursion_limit_deg)
    measure("on_stand_after_landing", 1.0 if bench.on_stand else 0.0, "1", low=1.0)


def px4_hover_from_stand(bench: "Bench", vehicle: "GroundStation", measure: Callable, hold_s: float = HOLD_S,
                         altitude_limit_m: float = ALTITUDE_LIMIT_M, attitude_limit_deg: float = HOLD_ATTITUDE_LIMIT_DEG,
                         excursion_limit_deg: float = EXCURSION_LIMIT_DEG) -> None:
    """Take off from the stand in Position mode, hover `hold_s` at 1 m, PX4's LAND back onto the
    stand, disarmed by its land detector; measured from the sim's ground truth, with the aerial
    plan's limits unless a plan gives others."""
    x0, y0 = px4_take_off(bench, vehicle, measure)
    px4_hold(bench, vehicle, measure, x0, y0, hold_s, altitude_limit_m, attitude_limit_deg)
    px4_land(bench, vehicle, measure, excursion_limit_deg)
