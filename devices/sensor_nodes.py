"""What the bench's DroneCAN sensor nodes say: a GNSS receiver, a compass, a barometer and a laser
rangefinder, each a node of its own, fed by the plant's sensor models with their noise, bias and
faults (sim_server/plant.py, gps.py, faults.py). A firmware on the bus reads them with its own
drivers (ArduPilot: AP_GPS_DroneCAN, AP_Compass_DroneCAN, AP_Baro_DroneCAN,
AP_RangeFinder_DroneCAN), as it reads a Here3 or a CAN lidar.

Messages (DSDL packed by the dronecan package, framed natively):
- gnss: gnss.Fix2 + gnss.Auxiliary, at the vehicle file's GPS rate (the fix model's own period);
- compass: ahrs.MagneticFieldStrength2, gauss, body FRD (COMPASS_ORIENT none);
- baro: air_data.StaticPressure (Pa) + air_data.StaticTemperature (K);
- rangefinder: range_sensor.Measurement, m, lidar, beam down; TOO_FAR when no floor is in range.
A sensor a fault turns `off` says nothing; a GNSS without a fix (GPS-denied) says nothing either.
"""
from __future__ import annotations

import math
from typing import Any

import can

from bridges.can.dronecan_codec import DroneCanCodec
from bridges.can.dsdl import data_type_id, dsdl_bytes, uavcan
from sim_server.sensors import Row

from devices.sensor_source import SensorInstant, SensorSource

# The GNSS's UTC: a fixed epoch plus sim time, so a run's messages do not depend on the wall clock
UTC_EPOCH_US = 1_798_761_600_000_000   # 2027-01-01T00:00:00Z
LEAP_SECONDS = 18
TIME_STANDARD_UTC = 2
FIX_3D, MODE_SINGLE = 3, 0
HDOP, VDOP = 0.8, 1.2                  # estimate: open sky, 12 satellites
LIDAR, VALID_RANGE, TOO_FAR = 2, 1, 3  # range_sensor.Measurement sensor_type, reading_type
RANGE_FOV_RAD = math.radians(2.0)      # estimate: TFmini-S class beam


def payloads(kind: str, sensor_id: int, source: SensorSource, now: SensorInstant) -> list[Any]:
    """The messages one sensor node sends when due (none for a sensor that is off)."""
    return _BUILDERS[kind](sensor_id, source, now)


def frames(codec: DroneCanCodec, kind: str, sensor_id: int, source: SensorSource, now: SensorInstant) -> list[can.Message]:
    """Those messages as the node's broadcasts (their DSDL packed by dronecan, framed natively)."""
    return [f for m in payloads(kind, sensor_id, source, now) for f in codec.encode_bytes(data_type_id(m), dsdl_bytes(m))]


def _stamped(msg: Any, t_us: int) -> Any:
    msg.timestamp.usec = t_us  # uavcan.Timestamp, sim time
    return msg


def _gnss(sensor_id: int, source: SensorSource, now: SensorInstant) -> list[Any]:
    fix = source.fix()
    if fix is None or fix.fix_type < 3:
        return []
    sv2 = source.vel_noise_m_s ** 2
    fix2 = uavcan.equipment.gnss.Fix2(
        gnss_time_standard=TIME_STANDARD_UTC, num_leap_seconds=LEAP_SECONDS,
        longitude_deg_1e8=round(fix.lon_deg * 1e8), latitude_deg_1e8=round(fix.lat_deg * 1e8),
        height_ellipsoid_mm=round(fix.alt_m * 1e3), height_msl_mm=round(fix.alt_m * 1e3),
        ned_velocity=list(fix.vel_ned_m_s), sats_used=fix.satellites, status=FIX_3D, mode=MODE_SINGLE,
        # ArduPilot reads a 6-long covariance: position N, E, D, then velocity N, E, D variances
        covariance=[fix.eph_m ** 2, fix.eph_m ** 2, fix.epv_m ** 2, sv2, sv2, sv2],
        pdop=math.hypot(HDOP, VDOP))
    _stamped(fix2, now.t_us).gnss_timestamp.usec = UTC_EPOCH_US + now.t_us
    aux = uavcan.equipment.gnss.Auxiliary(hdop=HDOP, vdop=VDOP, pdop=math.hypot(HDOP, VDOP),
                                          sats_visible=fix.satellites, sats_used=fix.satellites)
    return [fix2, aux]


def _compass(sensor_id: int, source: SensorSource, now: SensorInstant) -> list[Any]:
    if "mag" not in now.fresh:
        return []
    return [uavcan.equipment.ahrs.MagneticFieldStrength2(sensor_id=sensor_id, magnetic_field_ga=now.row[Row.MAG])]


def _baro(sensor_id: int, source: SensorSource, now: SensorInstant) -> list[Any]:
    if "abs_pressure" not in now.fresh:
        return []
    return [uavcan.equipment.air_data.StaticPressure(static_pressure=now.row[Row.PRESSURE] * 100.0),
            uavcan.equipment.air_data.StaticTemperature(static_temperature=now.row[Row.TEMPERATURE] + 273.15)]


def _rangefinder(sensor_id: int, source: SensorSource, now: SensorInstant) -> list[Any]:
    if not now.send_range:
        return []
    r = now.row[Row.RANGE]
    seen = math.isfinite(r)
    return [_stamped(uavcan.equipment.range_sensor.Measurement(
        sensor_id=sensor_id, field_of_view=RANGE_FOV_RAD, sensor_type=LIDAR,
        reading_type=VALID_RANGE if seen else TOO_FAR, range=r if seen else 0.0), now.t_us)]


_BUILDERS = {"gnss": _gnss, "compass": _compass, "baro": _baro, "rangefinder": _rangefinder}
