"""Sensor models: IMU, magnetometer, barometer, laser rangefinder, wheel encoders.

Each has a turn-on bias drawn once from the seed and white noise per sample. Outputs are in
the wire frames the flight controller expects: body FRD, NED, hPa, gauss (docs/frames.md).
Noise is drawn in blocks, so a sample costs an array index, not a generator call.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .physics import DoubleBeePhysics

_NOISE_BLOCK = 4096
# columns of the noise block
_ACC, _GYR, _MAG, _BARO, _RNG = 0, 3, 6, 9, 10
_NCOLS = 11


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


class SensorSuite:
    """Samples all sensors of one physics instance, deterministically from a seed."""

    def __init__(self, physics: DoubleBeePhysics, seed: int) -> None:
        self.physics = physics
        p = physics.params.sensors
        self.params = p
        self._rng = np.random.default_rng(seed + p.seed_offset)
        r = self._rng
        self._acc_bias = (r.standard_normal(3) * p.imu.accel_bias_m_s2).tolist()
        self._gyr_bias = (r.standard_normal(3) * p.imu.gyro_bias_rad_s).tolist()
        self._mag_bias = (r.standard_normal(3) * p.mag.bias_gauss).tolist()
        self._baro_bias = float(r.standard_normal() * p.baro.bias_hpa)
        self._rng_bias = float(r.standard_normal() * p.rangefinder.bias_m)
        self._enc_scale = (1.0 + r.standard_normal(2) * p.wheel_encoders.scale_bias).tolist()
        self._scale = np.array([p.imu.accel_noise_m_s2] * 3 + [p.imu.gyro_noise_rad_s] * 3
                               + [p.mag.noise_gauss] * 3 + [p.baro.noise_hpa, p.rangefinder.noise_m])
        self._block: list[list[float]] = []
        self._row = _NOISE_BLOCK
        n, e, d = p.mag.field_ned_gauss
        self._mag_world_nwu = (n, -e, -d)
        m = physics.model
        self._adr = {name: int(m.sensor_adr[m.sensor(name).id]) for name in ("accel", "gyro", "range")}
        wm = physics.params.wheel_motor
        self._counts_per_rad = wm.encoder_counts_per_rev / (2 * math.pi)
        self._metres_per_count = 2 * math.pi * physics.params.wheels.radius_m / wm.encoder_counts_per_rev

    def _noise(self) -> list[float]:
        if self._row >= _NOISE_BLOCK:
            self._block = (self._rng.standard_normal((_NOISE_BLOCK, _NCOLS)) * self._scale).tolist()
            self._row = 0
        row = self._block[self._row]
        self._row += 1
        return row

    def sample(self) -> SensorSample:
        ph = self.physics
        sd = ph.data.sensordata.tolist()  # plain floats: numpy scalar arithmetic is slower
        nz = self._noise()
        a, g = self._adr["accel"], self._adr["gyro"]
        ab, gb, mb = self._acc_bias, self._gyr_bias, self._mag_bias
        # FLU -> FRD: (x, -y, -z)
        accel = (sd[a] + ab[0] + nz[0], -sd[a + 1] + ab[1] + nz[1], -sd[a + 2] + ab[2] + nz[2])
        gyro = (sd[g] + gb[0] + nz[3], -sd[g + 1] + gb[1] + nz[4], -sd[g + 2] + gb[2] + nz[5])
        r = ph.data.xmat[ph.chassis_id].tolist()  # body FLU -> world NWU, row major
        fx, fy, fz = self._mag_world_nwu
        mag_flu = (r[0] * fx + r[3] * fy + r[6] * fz, r[1] * fx + r[4] * fy + r[7] * fz,
                   r[2] * fx + r[5] * fy + r[8] * fz)
        mag = (mag_flu[0] + mb[0] + nz[6], -mag_flu[1] + mb[1] + nz[7], -mag_flu[2] + mb[2] + nz[8])
        bp = self.params.baro
        alt_m = float(ph.data.qpos[2])
        pressure = bp.sea_level_hpa * (1.0 - 2.25577e-5 * alt_m) ** 5.25588 + self._baro_bias + nz[9]
        pressure_alt = 44330.77 * (1.0 - (pressure / bp.sea_level_hpa) ** 0.190263)
        rp = self.params.rangefinder
        raw = sd[self._adr["range"]]
        rng_m: float | None = None
        if raw >= 0.0:
            reading = raw + self._rng_bias + nz[10]
            if rp.min_m <= reading <= rp.max_m:
                rng_m = reading
        wl, wr = ph.wheel_angle_rad()
        cpr, mpc = self._counts_per_rad, self._metres_per_count
        wheel = (math.floor(wl * self._enc_scale[0] * cpr) * mpc, math.floor(wr * self._enc_scale[1] * cpr) * mpc)
        return SensorSample(
            time_us=round(ph.time_s * 1e6),
            accel_frd_m_s2=accel,
            gyro_frd_rad_s=gyro,
            mag_frd_gauss=mag,
            abs_pressure_hpa=pressure,
            pressure_alt_m=pressure_alt,
            temperature_c=bp.temperature_c,
            range_m=rng_m,
            wheel_distance_m=wheel,
        )
