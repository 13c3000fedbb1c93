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
        return cls(time_us, (r[1], r[2], r[3]), (r[4], r[5], r[6]), (r[7], r[8], r[9]), r[10], r[11], r[12],
                   None if math.isnan(r[13]) else r[13], (r[14], r[15]))
