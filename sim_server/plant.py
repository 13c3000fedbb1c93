"""One DoubleBee's plant: its physics, actuator drivers, power model and sensor models, one
control period at a time, natively (hil_core.Plant, native/src/plant.rs).

A period is three calls, in this order:
- `actuate(controls)`: the drivers turn normalised controls into set-points (an ESC's
  throttle into thrust at the pack's voltage, a servo's -1..1 into an angle at its rate
  limit, a wheel driver's duty into volts), after any actuator fault;
- `step()`: MuJoCo's substeps in one call, then the power model over the period;
- `sense(time_us)`: every sensor at the new instant, with its bias and noise.
Each returns its record as flat floats (the layouts of hil/record/recorder.py), so the period costs
three native calls and no Python objects. The physics (`DoubleBeePhysics`) stays Python's: the
model's construction, placement, the hand that holds it, the named getters. The random stream
stays numpy's (biases once, then noise in blocks), so a seed gives the noise it always gave.
Plant terms only (N, rad, V, W, SI sensor units): which wire carries them is not known here.
"""
from __future__ import annotations

import math

import numpy as np

import hil_core

from .actuators import PlantControls
from .physics import DoubleBeePhysics, GroundTruth, ground_truth_from_vector, libmujoco_path
from .power import POWER_LAYOUT, PowerSample, battery, power_model
from .sensors import SensorSample
from .vehicle import VehicleParams

NOISE_BLOCK = 4096   # sensor noise rows drawn at once: a sample costs an index, not a generator call
SENSOR_LAYOUT = [("time_s", 1), ("accel_frd_m_s2", 3), ("gyro_frd_rad_s", 3), ("mag_frd_gauss", 3),
                 ("abs_pressure_hpa", 1), ("pressure_alt_m", 1), ("temperature_c", 1), ("range_m", 1),
                 ("wheel_distance_m", 2)]


class Plant:
    """The plant of one vehicle file, its sensors seeded by `seed`."""

    def __init__(self, params: VehicleParams, seed: int) -> None:
        self.params = params
        self.physics = DoubleBeePhysics(params)
        ph, m, d, s = self.physics, self.physics.model, self.physics.data, params.sensors
        rng = np.random.default_rng(seed + s.seed_offset)
        # drawn in this order since the first recordings: a seed's biases do not change
        acc_bias = (rng.standard_normal(3) * s.imu.accel_bias_m_s2).tolist()
        gyr_bias = (rng.standard_normal(3) * s.imu.gyro_bias_rad_s).tolist()
        mag_bias = (rng.standard_normal(3) * s.mag.bias_gauss).tolist()
        baro_bias = float(rng.standard_normal() * s.baro.bias_hpa)
        rng_bias = float(rng.standard_normal() * s.rangefinder.bias_m)
        enc_scale = (1.0 + rng.standard_normal(2) * s.wheel_encoders.scale_bias).tolist()
        scale = np.array([s.imu.accel_noise_m_s2] * 3 + [s.imu.gyro_noise_rad_s] * 3 + [s.mag.noise_gauss] * 3
                         + [s.baro.noise_hpa, s.rangefinder.noise_m])
        self._refill = lambda: (rng.standard_normal((NOISE_BLOCK, len(scale))) * scale).tobytes()
        n, e, dn = s.mag.field_ned_gauss
        wm = params.wheel_motor
        arrays = {k: getattr(d, k) for k in ("qpos", "qvel", "act", "ctrl", "sensordata", "xmat", "actuator_force")}
        sensor_adr = {k: int(m.sensor_adr[m.sensor(k).id]) for k in ("accel", "gyro", "range")}
        ix = ph.indices
        self.core = hil_core.Plant(
            str(libmujoco_path()), m._address, d._address,
            {k: a.ctypes.data for k, a in arrays.items()}, {k: a.size for k, a in arrays.items()},
            {"ctrl_thrust": ix.act_thrust, "ctrl_tilt": ix.act_tilt, "ctrl_wheel": ix.act_wheel,
             "act_thrust": ix.actadr_thrust, "force_wheel": ix.act_wheel, "force_tilt": ix.act_tilt,
             "qpos_wheel": ix.qadr_wheel, "qvel_wheel": ix.dadr_wheel, "qpos_tilt": ix.qadr_tilt,
             "qvel_tilt": ix.dadr_tilt, "xmat_chassis": [9 * ph.chassis_id],
             "sensor_accel": [sensor_adr["accel"]], "sensor_gyro": [sensor_adr["gyro"]],
             "sensor_range": [sensor_adr["range"]]},
            ph.substeps,
            {"control_period_s": ph.control_period_s, "gear_ratio": wm.gear_ratio,
             "thrust_max_n": params.propeller.thrust_max_n, "tilt_range_rad": params.servo.range_rad,
             "wheel_voltage_max_v": wm.voltage_max_v,
             "thrust_reference_voltage_v": params.power.thrust_reference_voltage_v,
             "tilt_rate_max_rad_s": params.servo.rate_max_rad_s,
             "baro_bias_hpa": baro_bias, "range_bias_m": rng_bias, "sea_level_hpa": s.baro.sea_level_hpa,
             "ground_alt_m": s.gps.home_alt_m,
             "temperature_c": s.baro.temperature_c, "range_min_m": s.rangefinder.min_m,
             "range_max_m": s.rangefinder.max_m, "encoder_counts_per_rad": wm.encoder_counts_per_rev / (2 * math.pi),
             "metres_per_count": 2 * math.pi * params.wheels.radius_m / wm.encoder_counts_per_rev},
            {"accel_bias": acc_bias, "gyro_bias": gyr_bias, "mag_bias": mag_bias, "encoder_scale": enc_scale,
             "mag_world_nwu_gauss": [n, -e, -dn]},
            power_model(params), battery(params), self._refill)
        self._arrays = arrays  # the core reads and writes through these: they live as long as it does
        if self.core.mujoco_version != ph.mujoco_version:
            raise RuntimeError(f"{libmujoco_path()}: version {self.core.mujoco_version}, "
                               f"the mujoco module is {ph.mujoco_version}")

    # --- the period --------------------------------------------------------------------------
    def actuate(self, controls: PlantControls) -> list[float]:
        """Set-points for the next period from the drivers' controls (out-of-range values are
        saturated, as the drivers do): thrust N x2, tilt rad x2, wheel V x2, after faults."""
        return self.core.actuate(controls.throttle, controls.tilt_units, controls.wheel_duty)

    def step(self, time_s: float) -> list[float]:
        """One control period; the power row (POWER_LAYOUT) stamped `time_s` (the bench stamps
        it with the period's start on its own clock)."""
        return self.core.step(time_s)

    def advance(self, substeps: int, dt_s: float, time_s: float) -> list[float]:
        """`substeps` physics steps (a SITL frame's share, not a whole period), then the power
        model over dt_s; the power row stamped `time_s`."""
        return self.core.step(time_s, substeps, dt_s)

    def sense(self, time_us: int) -> list[float]:
        """Every sensor now (SENSOR_LAYOUT; range NaN when no ground is in range)."""
        return self.core.sense(time_us)

    def sample(self) -> SensorSample:
        """The sensors now, as named fields (tests, tools; the bench uses `sense`)."""
        t_us = round(self.physics.time_s * 1e6)
        return SensorSample.from_row(t_us, self.core.sense(t_us))

    # --- named state -----------------------------------------------------------------------------
    def ground_truth_vector(self) -> list[float]:
        """The true state as flat floats (GROUND_TRUTH_LAYOUT), cheap to record."""
        return self.core.ground_truth()

    def ground_truth(self) -> GroundTruth:
        return ground_truth_from_vector(self.core.ground_truth())

    @property
    def tilt_setpoint_rad(self) -> tuple[float, float]:
        """The servos' rate-limited set-points as applied last period."""
        return self.core.tilt_setpoint_rad

    @property
    def power(self) -> PowerSample:
        """The last period's draw and the pack's state."""
        return PowerSample(*_fields(self.core.power_row, POWER_LAYOUT))

    @property
    def voltage_v(self) -> float:
        return self.core.voltage_v

    @property
    def battery(self) -> hil_core.Battery:
        """The pack now (a copy)."""
        return self.core.battery

    @property
    def actuator_faults(self) -> tuple[tuple[float, float], tuple[bool, bool]]:
        """(thrust_scale, servo_stuck) now."""
        return self.core.actuator_faults

    def set_actuator_faults(self, thrust_scale: tuple[float, float] = (1.0, 1.0),
                            servo_stuck: tuple[bool, bool] = (False, False)) -> None:
        """Each propeller's thrust times a factor; a tilt servo stuck at its set-point."""
        self.core.set_actuator_faults(thrust_scale, servo_stuck)

    def reset(self) -> None:
        """The physics at its initial state, the servos' set-points at zero, a fresh pack."""
        self.physics.reset()
        self.core.reset_actuators()
        self.core.reset_power()


def _fields(flat: list[float], layout: list[tuple[str, int]]) -> list:
    out, i = [], 0
    for _, n in layout:
        out.append(flat[i] if n == 1 else tuple(flat[i:i + n]))
        i += n
    return out
