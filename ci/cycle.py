"""One control cycle: what the FC does with each HIL_SENSOR (docs/firmware-contract.md, HIL link).

`_on_hil_sensor` is the whole cycle, in order: the clock (HIL_SENSOR.time_usec, the FC's only
one), the estimator and sensor health, the vehicle state, the failsafes, the mode's control
law, the automatic mode changes, the outputs, the reply (HIL_ACTUATOR_CONTROLS, a HEARTBEAT
when due) and the telemetry schedule. Also the other HIL-link inputs (wheel odometry, the
power module, the range sensor). Part of FlightController (a mixin); no I/O.
"""
from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.mavlink_hil import Mode

from .controllers import Outputs, PilotInput, VehicleState, clamp, lowpass_alpha, transition_scale
from .mavlink_api import HEARTBEAT_PERIOD_US

_IMU_FIELDS = hil.FIELDS_ACCEL | hil.FIELDS_GYRO
BATT_VOLT_FILT_HZ = 0.5  # the thrust compensation's voltage filter (ArduPilot: AP_MOTORS_BATT_VOLT_FILT_HZ)


class ControlCycle:
    """Mixin of FlightController: the control cycle."""

    def _on_hil_sensor(self, msg: mavlink.MAVLink_message) -> list:
        t_us = msg.time_usec
        dt = self._tick(t_us)
        self._estimate(msg, t_us, dt)
        self._check_sensors(t_us)
        state = self._vehicle_state(t_us, self._gyro, dt)
        self._check_failsafes(t_us)
        out = self._control(state, dt)
        self._automatic_mode_changes()
        self.outputs = out
        self.controls = self._controls(out)
        self.cycles += 1
        return self._reply(t_us)

    def _tick(self, t_us: int) -> float:
        """The clock: this cycle's dt, s, from HIL time."""
        dt = 1.0 / 400.0 if self.last_time_us is None else max(1e-6, (t_us - self.last_time_us) * 1e-6)
        self.last_time_us = t_us
        return dt

    def _estimate(self, msg: mavlink.MAVLink_message, t_us: int, dt: float) -> None:
        """The attitude estimator and the sensors' health records, from the fresh fields."""
        gyro = (msg.xgyro, msg.ygyro, msg.zgyro)
        # in the air the accelerometer measures thrust, not gravity: trust the gyro more, and do
        # not learn a gyro bias from it. In TRANSITION (C < 1) the wheels are on the ground.
        in_air = self.mode == Mode.AERIAL
        self.ahrs.kp = self.params.AHRS_KP_AIR if in_air else self.params.AHRS_KP
        self.ahrs.ki = 0.0 if in_air else self.params.AHRS_KI
        if self.armed:
            self.ahrs.calibrated = True  # the offsets are frozen once armed
        fields = msg.fields_updated
        if fields & _IMU_FIELDS == _IMU_FIELDS:
            self._sensor_update("imu", t_us, gyro + (msg.xacc, msg.yacc, msg.zacc))
            self.ahrs.update(gyro, (msg.xacc, msg.yacc, msg.zacc), dt)  # no fresh IMU: the attitude coasts
        self._gyro = self.ahrs.corrected(gyro)
        if fields & hil.FIELDS_MAG == hil.FIELDS_MAG:
            self._sensor_update("mag", t_us, (msg.xmag, msg.ymag, msg.zmag))
        if fields & hil.FIELD_ABS_PRESSURE:
            self._sensor_update("baro", t_us, (msg.abs_pressure,))

    def _reply(self, t_us: int) -> list:
        """HIL_ACTUATOR_CONTROLS with this cycle's time, a HEARTBEAT when due; then the telemetry."""
        reply: list[mavlink.MAVLink_message] = [
            hil.hil_actuator_controls(t_us, self.controls, self.base_mode, self.lockstep)]
        if t_us >= self._next_hil_heartbeat_us:
            self._next_hil_heartbeat_us = t_us + HEARTBEAT_PERIOD_US
            reply.append(self.heartbeat())
        self._schedule_telemetry(t_us)
        return reply

    def _vehicle_state(self, t_us: int, g: tuple[float, float, float], dt: float) -> VehicleState:
        dx, dy, dz = self.ahrs.down_body()
        # body FRD rates -> paper axes: pitch about FLU +y is -y_FRD; steer about world up
        pitch_rate = -g[1]
        steer_rate = -(g[0] * dx + g[1] * dy + g[2] * dz)
        speed = self._rel_speed + self.params.WHEEL_RADIUS * pitch_rate
        # d(speed)/dt: the wheels' part differenced at the encoders' rate (_on_wheel_distance), the
        # gyro's here; differencing the encoders' 100 Hz steps at 400 Hz made a spike every 4th cycle
        alpha = lowpass_alpha(self.params.GND_V_LPF_HZ, dt)
        self._pitch_accel += alpha * ((pitch_rate - self._pitch_rate) / dt - self._pitch_accel)
        self._pitch_rate = pitch_rate
        self._speed_accel = self._rel_accel + self.params.WHEEL_RADIUS * self._pitch_accel
        state = VehicleState(t_us * 1e-6, math.atan2(dx, dz), pitch_rate, steer_rate, speed)
        if self.mode in (Mode.TRANSITION, Mode.AERIAL):  # the full attitude only where it is used
            state.rot, state.rates_rad_s = self.ahrs.rotation_flu_nwu(), (g[0], -g[1], -g[2])
        return state

    def _pilot(self) -> PilotInput:
        if self.failsafe is not None:
            return self._failsafe_pilot()
        return self._stick_pilot()

    def _stick_pilot(self) -> PilotInput:
        p, s, m = self.params, self.sticks, self.mode
        if m in (Mode.AERIAL, Mode.TRANSITION):
            a = p.PILOT_ANGLE_MAX
            return PilotInput(throttle=s["throttle"], roll_rad=s["roll"] * a, pitch_rad=s["pitch"] * a,
                              yaw_rate_rad_s=s["yaw"] * p.PILOT_YAW_RATE)
        pilot = PilotInput(speed_m_s=s["pitch"] * p.PILOT_SPEED_MAX, steer_rate_rad_s=s["yaw"] * p.PILOT_STEER_MAX)
        if m == Mode.DECOUPLED:
            pilot.pitch_setpoint_rad = (2.0 * s["throttle"] - 1.0) * (math.pi / 2)
        return pilot

    def _control(self, s: VehicleState, dt: float) -> Outputs:
        if self.mode not in (Mode.TRANSITION, Mode.AERIAL):
            self.transition.scale = 0.0
        if not self.armed or self.mode == Mode.IDLE:
            self.setpoint = (0.0, 0.0, 0.0, 0.0)
            return Outputs()
        pilot = self._pilot()
        out = self._mode_control(s, pilot, dt)
        # (roll, theta, yaw NWU, thrust) as the active controller sees them, for ATTITUDE_TARGET
        if self.mode in (Mode.AERIAL, Mode.TRANSITION):
            self.setpoint = (pilot.roll_rad, pilot.pitch_rad, self.aerial.yaw_d, pilot.throttle)
        elif self.mode == Mode.DECOUPLED:
            self.setpoint = (0.0, pilot.pitch_setpoint_rad, 0.0, 0.5 * (out.thrust[0] + out.thrust[1]))
        else:
            self.setpoint = (0.0, self.ground.pitch_target_rad, 0.0, 0.0)
        return out

    def _mode_control(self, s: VehicleState, pilot: PilotInput, dt: float) -> Outputs:
        if self.mode == Mode.GROUND:
            return self.ground.update(s, pilot, dt, self._speed_accel)
        if self.mode == Mode.DECOUPLED:
            return self.decoupled.update(s, pilot, dt)
        if self.mode == Mode.TRANSITION:
            return self.transition.update(s, pilot, dt, self._speed_accel)
        self.transition.scale = transition_scale(pilot.throttle, self.params.TRANS_T_IDLE, self.params.TRANS_T_HOVER)
        return self.aerial.update(s, pilot, dt)

    def _controls(self, out: Outputs) -> list[float]:
        stall = self.params.WHEEL_STALL_TQ
        rng = self.params.SERVO_RANGE
        c = [0.0] * 16
        gain = self._thrust_voltage_gain()
        for i in range(2):
            c[hil.CH_THRUST[i]] = clamp(out.thrust[i] * gain, 0.0, 1.0)
            c[hil.CH_TILT[i]] = clamp(out.tilt_rad[i] / rng, -1.0, 1.0)
            c[hil.CH_WHEEL[i]] = clamp(out.wheel_torque_nm[i] / stall, -1.0, 1.0)
        return c

    def _thrust_voltage_gain(self) -> float:
        """MOT_BAT_VOLT_MAX over the filtered pack voltage (clamped to MOT_BAT_VOLT_MIN..MAX), as
        ArduPilot's MOT_BAT_VOLT_MAX: a propeller's thrust goes with (throttle x voltage)^2, so this
        throttle gives a sagging pack the thrust the gains were tuned with. 1 until a reading."""
        v_max, v_min = self.params.MOT_BAT_VOLT_MAX, self.params.MOT_BAT_VOLT_MIN
        if v_max <= 0 or self._batt_volt_filt is None:
            return 1.0
        return v_max / clamp(self._batt_volt_filt, min(v_min, v_max), v_max)

    # --- helpers ---------------------------------------------------------------------------
    def _yaw(self) -> float:
        r = self.ahrs.rotation_flu_nwu()
        return math.atan2(r[3], r[0])

    # --- the other HIL-link inputs ---------------------------------------------------------
    def _on_wheel_distance(self, msg: mavlink.MAVLink_message) -> list:
        dist = (msg.distance[0], msg.distance[1])
        if self._wheel_dist is not None and msg.time_usec > self._wheel_time_us:
            dt = (msg.time_usec - self._wheel_time_us) * 1e-6
            raw = 0.5 * ((dist[0] - self._wheel_dist[0]) + (dist[1] - self._wheel_dist[1])) / dt
            alpha = lowpass_alpha(self.params.GND_V_LPF_HZ, dt)
            before = self._rel_speed
            self._rel_speed += alpha * (raw - self._rel_speed)
            self._rel_accel += alpha * ((self._rel_speed - before) / dt - self._rel_accel)
        self._wheel_dist, self._wheel_time_us = dist, msg.time_usec
        return []

    def _on_battery_status(self, msg: mavlink.MAVLink_message) -> list:
        """The power module's reading (on a Cube: its ADC; in HIL: the bench's BATTERY_STATUS)."""
        self.battery = (hil.battery_voltage_v(msg), msg.current_battery / 100.0, msg.battery_remaining,
                        msg.current_consumed)
        self.battery_cells = max(1, sum(1 for mv in msg.voltages if mv != 65535))
        # for the thrust's voltage compensation, low-passed (0.5 Hz, as ArduPilot's) against the
        # sag of each thrust change, which it would otherwise chase
        t_us = self.last_time_us or 0
        if self._batt_volt_filt is None:
            self._batt_volt_filt = self.battery[0]
        else:
            dt = max(0.0, (t_us - self._batt_time_us) * 1e-6)
            self._batt_volt_filt += lowpass_alpha(BATT_VOLT_FILT_HZ, dt) * (self.battery[0] - self._batt_volt_filt)
        self._batt_time_us = t_us
        return []

    def _on_distance_sensor(self, msg: mavlink.MAVLink_message) -> list:
        self._sensor_seen_us["range"] = self.last_time_us or 0  # (whole cm: equal readings are normal)
        return []

