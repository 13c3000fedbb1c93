"""Attitude estimation on the flight controller, from the IMU samples it receives only.

A Mahony explicit complementary filter (Mahony et al., 2008) on body FRD -> NED. Written out
in plain floats: one update is a few dozen multiplies, and numpy's per-call overhead on
3-vectors would cost more than the arithmetic.
"""
from __future__ import annotations

import math

GRAVITY_M_S2 = 9.80665


class MahonyFilter:
    """Gyro integration corrected towards the accelerometer's gravity direction."""

    def __init__(self, kp: float, ki: float, calibration_s: float = 1.0) -> None:
        self.kp, self.ki = kp, ki
        self.q = [1.0, 0.0, 0.0, 0.0]  # w, x, y, z; body FRD -> NED
        self.bias = [0.0, 0.0, 0.0]    # integral term, rad/s
        self.initialised = False
        # gyro offset calibration at start-up, as autopilots do while the vehicle is still
        self.calibration_s = calibration_s
        self.gyro_offset = [0.0, 0.0, 0.0]
        self._cal_sum = [0.0, 0.0, 0.0]
        self._cal_time = 0.0
        self.calibrated = calibration_s <= 0

    def _init_from_accel(self, ax: float, ay: float, az: float) -> None:
        # shortest rotation taking the measured down direction (body) onto NED down
        n = math.sqrt(ax * ax + ay * ay + az * az)
        if not 0.8 * GRAVITY_M_S2 < n < 1.2 * GRAVITY_M_S2:
            return  # moving or in free fall: gravity is not what the accelerometer sees; wait
        ux, uy, uz = -ax / n, -ay / n, -az / n
        w = 1.0 + uz                    # u . (0, 0, 1)
        x, y, z = uy, -ux, 0.0          # u x (0, 0, 1)
        if w < 1e-6:                    # upside down: 180 deg about body x
            w, x, y, z = 0.0, 1.0, 0.0, 0.0
        m = math.sqrt(w * w + x * x + y * y + z * z)
        self.q = [w / m, x / m, y / m, z / m]
        self.initialised = True

    def down_body(self) -> tuple[float, float, float]:
        """NED down expressed in the body: the third row of R(q)."""
        w, x, y, z = self.q
        return (2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z)

    def corrected(self, gyro: tuple[float, float, float]) -> tuple[float, float, float]:
        """The gyro less its calibrated offset: the body rates the rate loops use, as an
        autopilot's calibrated gyro (the raw one carries the turn-on bias into every loop)."""
        o = self.gyro_offset
        return (gyro[0] - o[0], gyro[1] - o[1], gyro[2] - o[2])

    def _calibrate(self, gyro: tuple[float, float, float], dt_s: float) -> None:
        if max(abs(g) for g in gyro) > 0.1:  # moving: start again
            self._cal_sum, self._cal_time = [0.0, 0.0, 0.0], 0.0
            return
        for i in range(3):
            self._cal_sum[i] += gyro[i] * dt_s
        self._cal_time += dt_s
        if self._cal_time >= self.calibration_s:
            self.gyro_offset = [v / self._cal_time for v in self._cal_sum]
            self.calibrated = True

    def update(self, gyro: tuple[float, float, float], accel: tuple[float, float, float], dt_s: float) -> None:
        ax, ay, az = accel
        if not self.calibrated:
            self._calibrate(gyro, dt_s)
        if not self.initialised:
            self._init_from_accel(ax, ay, az)
            return
        gx, gy, gz = self.corrected(gyro)
        n = math.sqrt(ax * ax + ay * ay + az * az)
        if n > 1e-6:
            mx, my, mz = -ax / n, -ay / n, -az / n      # measured down
            vx, vy, vz = self.down_body()              # estimated down
            ex, ey, ez = my * vz - mz * vy, mz * vx - mx * vz, mx * vy - my * vx
            b = self.bias
            b[0] += self.ki * ex * dt_s
            b[1] += self.ki * ey * dt_s
            b[2] += self.ki * ez * dt_s
            gx += self.kp * ex + b[0]
            gy += self.kp * ey + b[1]
            gz += self.kp * ez + b[2]
        w, x, y, z = self.q
        h = 0.5 * dt_s
        w, x, y, z = (w + h * (-x * gx - y * gy - z * gz), x + h * (w * gx + y * gz - z * gy),
                      y + h * (w * gy - x * gz + z * gx), z + h * (w * gz + x * gy - y * gx))
        m = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        self.q = [w * m, x * m, y * m, z * m]

    def pitch_paper_rad(self) -> float:
        """Pitch about the axle in the paper's sign (top forward positive), valid through +-90 deg."""
        dx, _, dz = self.down_body()
        return math.atan2(dx, dz)

    def rotation_frd_ned(self) -> tuple[float, ...]:
        """R(q), body FRD -> NED, row major."""
        w, x, y, z = self.q
        return (w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y),
                2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x),
                2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z)

    def rotation_flu_nwu(self) -> tuple[float, ...]:
        """Body FLU -> world NWU: S R S with S = diag(1, -1, -1) flips rows and columns 1, 2."""
        r = self.rotation_frd_ned()
        return (r[0], -r[1], -r[2], -r[3], r[4], r[5], -r[6], r[7], r[8])

    def euler_frd_ned(self) -> tuple[float, float, float]:
        """Aviation roll, pitch, yaw (ZYX, FRD -> NED) for MAVLink ATTITUDE; singular at +-90 deg pitch."""
        r = self.rotation_frd_ned()
        return (math.atan2(r[7], r[8]), math.asin(max(-1.0, min(1.0, -r[6]))), math.atan2(r[3], r[0]))
