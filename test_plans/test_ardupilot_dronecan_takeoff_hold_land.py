"""Real ArduCopter on DroneCAN: its own CAN driver (AP_DroneCAN) drives the bench's propeller
ESC and tilt servo nodes, and its own drivers read the bench's GNSS, compass, barometer and
rangefinder nodes (docs/can.md). Only the IMU still comes over SITL's JSON backend: ArduPilot
has no DroneCAN IMU. Run with `--fc ardupilot-sitl` (the plan adds `can=dronecan`).

The flight and its limits are test_ardupilot_takeoff_hold_land.py's. In the hold, what
ArduPilot reports over its own MAVLink is held against what the bench's nodes sent:
- GPS_RAW_INT: a 3-D fix with the GNSS node's satellites, at the node's position (SITL's own
  GPS is off, and its home is on another continent);
- SCALED_PRESSURE: the barometer node's pressure, within its noise;
- DISTANCE_SENSOR: the rangefinder node's range;
- ESC_TELEMETRY_1_TO_4: the ESC nodes' rpm (SITL's own ESC telemetry is off);
- the compass: the parameters hold the compass node's DroneCAN device id, as a calibration on it
  leaves them (fixtures/ardupilot/doublebee_dronecan.parm), and ArduPilot arms, which it
  refuses ("Compass not calibrated") unless the compass it detects has that id;
- its own log's node list (CAND): every bench node, by the name it gave in GetNodeInfo.
"""
import math

import pytest

from hil import (ardupilot_hold, ardupilot_land, ardupilot_log_nodes, ardupilot_stream, ardupilot_take_off,
                 can_fix, can_node_names, can_sensors, esc_rpm)

pytestmark = [pytest.mark.hil, pytest.mark.firmware("ardupilot"), pytest.mark.fc_options(can="dronecan")]

STREAMS_HZ = {"GPS_RAW_INT": 5.0, "SCALED_PRESSURE": 10.0, "DISTANCE_SENSOR": 10.0, "ESC_TELEMETRY_1_TO_4": 10.0}
EARTH_RADIUS_M = 6_378_137.0
WINDOW_S = 1.0           # how far back a report is matched to what the node sent: ArduPilot's CAN thread
                         # waits on the wall clock, so under load it reads a message later in sim time
GPS_MATCH_M = 0.02       # GPS_RAW_INT's 1e-7 deg is 1.1 cm
BARO_MATCH_HPA = 0.05    # 4 sigma of the barometer's noise (0.012 hPa): ArduPilot averages samples between reads
RANGE_MATCH_M = 0.03     # DISTANCE_SENSOR is in whole cm (truncated); 1.9 cm seen
RPM_MATCH = 0.01         # of the rpm
UAVCAN_BUS_TYPE = 3      # AP_HAL::Device::BUS_TYPE_UAVCAN, the low 3 bits of a device id


def _horizontal_m(a, b):
    north = math.radians(b[0] - a[0]) * EARTH_RADIUS_M
    east = math.radians(b[1] - a[1]) * EARTH_RADIUS_M * math.cos(math.radians(a[0]))
    return math.hypot(north, east)


def _reported(bench, vehicle):
    """ArduPilot's last report of each sensor, and what the bench's nodes last sent."""
    fix, sensors = can_fix(bench), can_sensors(bench)
    return ({k: vehicle.last.get(k) for k in STREAMS_HZ},
            {"GPS_RAW_INT": (fix.lat_deg, fix.lon_deg, fix.satellites) if fix else None,
             "SCALED_PRESSURE": sensors.abs_pressure_hpa if sensors else None,
             "DISTANCE_SENSOR": sensors.range_m if sensors else None,
             "ESC_TELEMETRY_1_TO_4": esc_rpm(bench)})


def _off_node(hold, name, reported, diff):
    """Each new report of ArduPilot's `name`: its smallest difference to what the node sent in
    the WINDOW_S before it was heard (ArduPilot reports at its own rate, a little after). Reports
    in the first WINDOW_S of the hold are not held against anything: their message may have been
    sent before the trace began."""
    sent, out, last, start = [], [], None, hold[0][0]
    for t, (msgs, nodes) in hold:
        if nodes[name] is not None and (not sent or sent[-1][1] != nodes[name]):
            sent.append((t, nodes[name]))
        m = msgs[name]
        if m is not None and m is not last:
            last = m
            recent = [v for ts, v in sent if t - ts <= WINDOW_S]
            if recent and t - start >= WINDOW_S:
                out.append(min(diff(reported(m), v) for v in recent))
    assert len(out) > 30, f"{name}: {len(out)} reports held against the node's in {len(hold)} samples"
    return out


def test_ardupilot_dronecan_takeoff_hold_land(bench, vehicle, measure):
    ardupilot_take_off(bench, vehicle, measure)
    ardupilot_stream(vehicle, STREAMS_HZ)
    bench.run_for(1.0)
    hold = ardupilot_hold(bench, vehicle, measure, probe=lambda b: _reported(b, vehicle))

    gps = [m["GPS_RAW_INT"] for _, (m, _) in hold if m["GPS_RAW_INT"]]
    measure("gps_fix_type_min", min(g.fix_type for g in gps), "", low=3)
    measure("gps_position_off_node_m", max(_off_node(hold, "GPS_RAW_INT", lambda g: (g.lat * 1e-7, g.lon * 1e-7),
                                                     _horizontal_m)), "m", high=GPS_MATCH_M)
    measure("gps_satellites_off_node", max(_off_node(hold, "GPS_RAW_INT", lambda g: g.satellites_visible,
                                                     lambda a, b: abs(a - b[2]))), "", high=0)
    measure("baro_off_node_hpa", max(_off_node(hold, "SCALED_PRESSURE", lambda m: m.press_abs,
                                               lambda a, b: abs(a - b))), "hPa", high=BARO_MATCH_HPA)
    measure("range_off_node_m", max(_off_node(hold, "DISTANCE_SENSOR", lambda m: m.current_distance / 100.0,
                                              lambda a, b: abs(a - b) if b is not None else math.inf)),
            "m", high=RANGE_MATCH_M)
    rpm = _off_node(hold, "ESC_TELEMETRY_1_TO_4", lambda m: m.rpm[:2],
                    lambda a, b: max(abs(x - y) / max(y, 1) for x, y in zip(a, b)))
    measure("esc_rpm_off_node", max(rpm), "1", high=RPM_MATCH)
    measure("esc_rpm_hover_min", min(min(n["ESC_TELEMETRY_1_TO_4"]) for _, (_, n) in hold), "rpm", low=1000)

    names = can_node_names(bench)
    devid = int(vehicle.get_param("COMPASS_DEV_ID"))
    compass_node = next(i for i, n in names.items() if n == "doublebee.compass")
    measure("compass_devid_bus_type", devid & 7, "", low=UAVCAN_BUS_TYPE, high=UAVCAN_BUS_TYPE)
    measure("compass_devid_node", (devid >> 8) & 0xFF, "", low=compass_node, high=compass_node)

    ardupilot_land(bench, vehicle, measure)
    logged = ardupilot_log_nodes(bench)
    measure("bench_nodes_in_ardupilot_log", sum(logged.get(i) == n for i, n in names.items()), "count",
            low=len(names))
