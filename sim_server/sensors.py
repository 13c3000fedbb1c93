"""Sensor models: IMU, magnetometer, barometer, laser rangefinder, wheel encoders.

Each has a turn-on bias drawn once from the seed and white noise per sample. Outputs are in
the wire frames the flight controller expects: body FRD, NED, hPa, gauss (docs/frames.md).
The models run natively each period (native/src/plant.rs, through sim_server/plant.py); a
sample is a flat row there, and a `SensorSample` here for whoever wants names.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence


class Row:
    """Where each measurement sits in the plant's flat sensor row (sim_server/plant.py
    SENSOR_LAYOUT): time_s, then these."""
    ACCEL = slice(1, 4)         # m/s^2, body FRD
    GYRO = slice(4, 7)          # rad/s, body FRD
    MAG = slice(7, 10)          # gauss, body FRD
    PRESSURE = 10               # hPa, absolute
    PRESSURE_ALT = 11           # m
    TEMPERATURE = 12            # deg C
    RANGE = 13                  # m; NaN: no ground within range
    WHEELS = slice(14, 16)      # m, left and right


@dataclass(frozen=True)
class SensorSample:
    time_us: int
    accel_frd_m_s2: tuple[float, float, float]
    gyro_frd_rad_s: tuple[float, float, float]
    mag_frd_gauss: tuple[float, float, float]
    abs_pressure_hpa: float
    pressure_alt_m: float
    temperature_c: float
    range_m: float | None            # None: no ground within range (e.g. lying flat)
    wheel_distance_m: tuple[float, float]

    @classmethod
    def from_row(cls, time_us: int, r: Sequence[float]) -> "SensorSample":
        """From the plant's flat row (sim_server/plant.py SENSOR_LAYOUT; range NaN: none)."""
        rng = r[Row.RANGE]
        return cls(time_us, tuple(r[Row.ACCEL]), tuple(r[Row.GYRO]), tuple(r[Row.MAG]), r[Row.PRESSURE],
                   r[Row.PRESSURE_ALT], r[Row.TEMPERATURE], None if math.isnan(rng) else rng, tuple(r[Row.WHEELS]))
