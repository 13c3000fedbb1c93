"""Real ArduCopter on DroneCAN loses bench nodes in an ALT_HOLD hover, and does what its
source says it does (docs/can.md, "Faults on ArduPilot's bus"). Run with `--fc ardupilot-sitl`
(the plan adds `can=dronecan`).

1. The GNSS node goes quiet for 8 s. ArduPilot's GPS driver drops the fix after its 4 s
   timeout (AP_GPS GPS_TIMEOUT_MS: GPS_RAW_INT fix_type falls to NO_FIX). SYS_STATUS need not
   mark the GPS unhealthy: its health bit asks only for NO_FIX or better (GCS::min_gps_state),
   and in one fresh-clone run it stayed set throughout, so the plan judges GPS_RAW_INT alone.
   ALT_HOLD needs no position, so it holds its altitude on the CAN
   barometer. When the node is back, the driver finds it again and the fix returns.
2. The nodes' side of the bus goes bus-off for 0.1 s: nobody hears ArduPilot's commands, but the
   ESCs keep their last one for their command timeout (0.2 s, the vehicle file's [can]) and
   ArduPilot's sensors drop out for less than its timeouts: the hover rides through.
3. The left tilt servo's node goes quiet for good. ArduPilot has no feedback check on a
   DroneCAN servo in flight (AP_DroneCAN acts on no actuator.Status): the servo holds its last
   angle and ArduPilot flies on with the other, still in ALT_HOLD, and lands without its crash
   check (the landing swings more than on two servos). Landed, it even arms again:
   a node gone quiet fails none of its pre-arm checks.
4. The right tilt servo's node reports health ERROR in its NodeStatus: that, ArduPilot's
   DroneCAN pre-arm check refuses ("DroneCAN: Node 23 unhealthy!").

"""
import pytest

from hil import (CanBusFault, CanNodeFault, CopterMode, MavCmd, MavResult, ardupilot_land, ardupilot_stream,
                 ardupilot_take_off, attitude_deg, can_node_names, time_s, truth)

pytestmark = [pytest.mark.hil, pytest.mark.firmware("ardupilot"), pytest.mark.fc_options(can="dronecan")]

HOVER_M = 1.0
ALTITUDE_LIMIT_M = 0.2          # the takeoff_hold_land plan's hold limit
ATTITUDE_LIMIT_DEG = 3.0
GPS_TIMEOUT_S = 4.0             # AP_GPS GPS_TIMEOUT_MS
GPS_LOST_S = 8.0
NO_3D_FIX = 3
STREAMS_HZ = {"GPS_RAW_INT": 10.0}
CRASH_ANGLE_DEG = 30.0          # landing on one servo: within its crash check's angle (16 deg seen), and no crash


def _hold_row(bench, vehicle):
    g = vehicle.last.get("GPS_RAW_INT")
    return (truth(bench).position_m[2], attitude_deg(bench),
            g.fix_type if g else None, vehicle.custom_mode, vehicle.armed)


def _hover_limits(measure, name, rows):
    measure(f"{name}_altitude_error_m", max(abs(z - HOVER_M) for _, (z, *_) in rows), "m", high=ALTITUDE_LIMIT_M)
    measure(f"{name}_max_roll_pitch_deg", max(a for _, (_, a, *_) in rows), "deg", high=ATTITUDE_LIMIT_DEG)
    measure(f"{name}_left_alt_hold", sum(m != CopterMode.ALT_HOLD or not armed for _, (*_, m, armed) in rows),
            "periods", high=0)


def test_ardupilot_dronecan_node_lost(bench, vehicle, measure):
    ardupilot_take_off(bench, vehicle, measure)
    ardupilot_stream(vehicle, STREAMS_HZ)
    bench.run_for(2.0)
    row = lambda b: _hold_row(b, vehicle)

    # --- 1. the GNSS node lost for 8 s --------------------------------------------------------
    t0 = time_s(bench)
    bench.inject(CanNodeFault("gnss", "reset", down_s=GPS_LOST_S))
    lost = bench.run_for(GPS_LOST_S + 4.0, row)
    fixes = [(t, fix) for t, (_, _, fix, *_) in lost if fix is not None]
    lost_at = next((t for t, fix in fixes if fix < NO_3D_FIX), None)
    assert lost_at is not None, "GPS_RAW_INT kept a 3-D fix with the GNSS node quiet"
    back_at = next((t for t, fix in fixes if t > lost_at and fix >= NO_3D_FIX), None)
    assert back_at is not None, "no 3-D fix within 4 s of the GNSS node's return"
    measure("gps_fix_lost_after_s", lost_at - t0, "s", low=GPS_TIMEOUT_S - 0.5, high=GPS_TIMEOUT_S + 1.0)
    measure("gps_fix_back_after_node_s", back_at - (t0 + GPS_LOST_S), "s", low=0.0, high=3.0)
    _hover_limits(measure, "gps_lost", lost)

    # --- 2. bus-off, shorter than the ESCs' command timeout ----------------------------------
    bench.inject(CanBusFault("bus_off", down_s=0.1))
    _hover_limits(measure, "bus_off", bench.run_for(3.0, row))

    # --- 3. the left tilt servo lost in flight ---------------------------------------------------
    bench.inject(CanNodeFault("tilt_left", "silent"))
    texts = len(vehicle.status_texts)
    _hover_limits(measure, "servo_lost", bench.run_for(6.0, row))
    servo_node = next(i for i, n in can_node_names(bench).items() if n == "doublebee.tilt_left")
    measure("servo_lost_reports_in_flight", sum(str(servo_node) in t for t in vehicle.status_texts[texts:]), "count",
            high=0)
    ardupilot_land(bench, vehicle, measure, excursion_limit_deg=CRASH_ANGLE_DEG)
    bench.run_for(6.0)  # its DNA server asks each node's GetNodeInfo again every 5 s
    vehicle.set_sticks(throttle=0.0)       # as a pilot arms: throttle down,
    vehicle.set_mode(CopterMode.ALT_HOLD)  # in a mode it arms in (LAND is not)
    bench.run_for(0.5)
    # a node gone quiet is no pre-arm failure to ArduPilot: it arms without its left tilt servo
    measure("rearm_with_servo_lost", 1.0 if vehicle.try_command(MavCmd.COMPONENT_ARM_DISARM, 1) == MavResult.ACCEPTED
            else 0.0, "1", low=1.0)
    vehicle.disarm()

    # --- 4. a node that reports itself unhealthy: that one ArduPilot's pre-arm check refuses ----
    bench.inject(CanNodeFault("tilt_right", "error"))
    bench.run_for(3.0)  # NodeStatus at 1 Hz carries the health
    unhealthy = next(i for i, n in can_node_names(bench).items() if n == "doublebee.tilt_right")
    texts = len(vehicle.status_texts)
    measure("rearm_with_unhealthy_node", 1.0 if vehicle.try_command(MavCmd.COMPONENT_ARM_DISARM, 1) == MavResult.ACCEPTED
            else 0.0, "1", high=0.0)
    bench.run_for(0.5)
    refusals = [t for t in vehicle.status_texts[texts:] if "DroneCAN" in t and str(unhealthy) in t]
    measure("refusal_names_unhealthy_node", 1.0 if refusals else 0.0, "1", low=1.0)
