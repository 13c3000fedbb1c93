"""The emulated DoubleBee flight controller: firmware logic behind two MAVLink links.

`FlightController` is the firmware: it consumes MAVLink messages and returns the messages it
sends, with no I/O of its own, so a process loop (`run`) or a test can drive it.
- The HIL link carries sensors in and actuator outputs out. In lockstep the FC runs exactly
  one control cycle per HIL_SENSOR, and HIL_SENSOR.time_usec is its only clock.
- The GCS link carries the pilot and the ground station: commands, sticks, parameters,
  telemetry. In lockstep, GCS input is taken at the start of a cycle, and the cycle's GCS
  output is sent before its HIL reply, so a run replays exactly (docs/wire.md).
"""
from __future__ import annotations

import argparse
import functools
import logging
import json
import math
import operator
import select
import sys
import time
from pathlib import Path

import can
from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.can import dronecan_codec as dc
from bridges.can.bus import CanConfigError, open_bus, parse_bus_spec, send_frames
from bridges.link import LinkClosedError, LinkError, PeerUnreachable, open_link
from bridges.mavlink_hil import Mode
from bridges.signing import SigningConfig, SigningError

from .can_out import CanActuatorOutput
from .controllers import (AerialController, DecoupledController, GroundController, Outputs, PilotInput,
                          TransitionController, VehicleState, clamp, transition_scale)
from .estimator import MahonyFilter
from .params import PARAM_DEFS, ParamStore

HEARTBEAT_PERIOD_US = 1_000_000
# default telemetry intervals on the GCS link, in microseconds of HIL time
DEFAULT_INTERVALS_US = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1_000_000,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1_000_000,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 100_000,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 100_000,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1_000_000,
    mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: 50_000,   # TRANS_C, the transition scale
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: 100_000,    # the active controller's set-points
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1_000_000,   # the power module's last reading
}
_HEALTHY = 0xFFFFFFFF
# ATTITUDE_TARGET.type_mask: body rates not set (bits 0-2), attitude and thrust are
ATTITUDE_TARGET_IGNORE_RATES = 0b111
# AUTOPILOT_VERSION: what a ground station (MAVSDK, QGC) asks on connect. Only what the FC does.
CAPABILITIES = mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 255   # 0.1.0, FIRMWARE_VERSION_TYPE_OFFICIAL
# the sensors the FC watches: name -> SYS_STATUS bits (docs/firmware-contract.md, failsafes)
SENSOR_BITS = {"imu": mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
               "mag": mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG, "baro": mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE,
               "range": mavlink.MAV_SYS_STATUS_SENSOR_LASER_POSITION}
_SENSORS = functools.reduce(operator.or_, SENSOR_BITS.values())  # present and enabled


class FlightController:
    def __init__(self, params: ParamStore, lockstep: bool = True) -> None:
        self.params = params
        self.lockstep = lockstep
        self.ahrs = MahonyFilter(params["AHRS_KP"], params["AHRS_KI"])
        self.ground = GroundController(params)
        self.aerial = AerialController(params)
        self.transition = TransitionController(params, self.aerial, self.ground)
        self.decoupled = DecoupledController(params)
        self.can = CanActuatorOutput(params)
        self.mode = Mode.IDLE
        self.armed = False
        self.airborne = False        # has been in AERIAL since leaving the ground
        self.sticks = {"roll": 0.0, "pitch": 0.0, "throttle": 0.0, "yaw": 0.0}
        self.last_time_us: int | None = None
        self.cycles = 0
        self.outputs = Outputs()
        self.setpoint = (0.0, 0.0, 0.0, 0.0)   # roll, theta (paper pitch), yaw NWU, thrust: rad, 0..1
        self.battery: tuple[float, float, int, int] | None = None  # V, A, remaining %, consumed mAh
        self.battery_cells = 0
        # failsafes (docs/firmware-contract.md): None, "gcs", "battery" or "servo"; when it began (HIL us)
        self.failsafe: str | None = None
        self._failsafe_since_us = 0
        self._failsafe_throttle = 0.0
        self._gcs_heard_us: int | None = None
        self._batt_low_since_us: int | None = None
        # sensor health: when each was last updated (HIL us), how often it repeated itself exactly
        self._sensor_seen_us: dict[str, int] = {}
        self._sensor_prev: dict[str, tuple] = {}
        self._sensor_repeats: dict[str, int] = {}
        self.unhealthy: set[str] = set()
        self.controls: list[float] = [0.0] * 16
        self._intervals = dict(DEFAULT_INTERVALS_US)
        self._next_due: dict[int, int] = {}
        self._next_any_due_us = 0
        self._next_hil_heartbeat_us = 0
        self._broadcast: list[mavlink.MAVLink_message] = []   # for every link, this cycle
        self._telemetry: list[mavlink.MAVLink_message] = []   # for the GCS link
        # wheel odometry
        self._wheel_dist: tuple[float, float] | None = None
        self._wheel_time_us = 0
        self._rel_speed = 0.0
        self._speed = 0.0
        self._speed_accel = 0.0
        self._gyro = (0.0, 0.0, 0.0)
        self._handlers = {
            "HIL_SENSOR": self._on_hil_sensor,
            "WHEEL_DISTANCE": self._on_wheel_distance,
            "COMMAND_LONG": self._on_command_long,
            "MANUAL_CONTROL": self._on_manual_control,
            "RC_CHANNELS_OVERRIDE": self._on_rc_override,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "PING": self._on_ping,
            "BATTERY_STATUS": self._on_battery_status,
            "DISTANCE_SENSOR": self._on_distance_sensor,
        }
        self._sender = (0, 0)

    # --- state reported on the wire ------------------------------------------------------
    @property
    def base_mode(self) -> int:
        flags = mavlink.MAV_MODE_FLAG_HIL_ENABLED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def heartbeat(self) -> mavlink.MAVLink_message:
        state = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return hil.heartbeat(mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_GENERIC,
                             self.base_mode, int(self.mode), state)

    @property
    def transition_scale(self) -> float:
        return self.transition.scale

    def take_broadcast(self) -> list[mavlink.MAVLink_message]:
        out, self._broadcast = self._broadcast, []
        return out

    def can_cycle(self, received: list, t_us: int, error_frames: int = 0) -> list:
        """CAN for this cycle: take in what the nodes sent (and the bus's error-frame count so
        far), return the payloads to send."""
        for r in received:
            line = self.can.on_transfer(r, t_us)
            if line:
                self._broadcast.append(_statustext(line, mavlink.MAV_SEVERITY_INFO))
        line = self.can.error_frame_report(error_frames, t_us)
        if line:
            self._broadcast.append(_statustext(line, mavlink.MAV_SEVERITY_WARNING))
        for node, why in self.can.newly_failed(t_us):
            self._actuator_node_failed(node, why)
        for node, aid, model, pos in self.can.newly_stuck():
            self._servo_stuck(node, aid, model, pos, t_us)
        return self.can.outputs(t_us, self.controls)

    def _servo_stuck(self, node: int, aid: int, model_rad: float, pos_rad: float, t_us: int) -> None:
        """A tilt servo stuck: a bicopter cannot hold pitch and yaw on one servo, so in the air
        the FC levels and lands as in the GCS failsafe; on the ground it only reports."""
        self._broadcast.append(_statustext(
            f"Servo {aid} (node {node}) stuck: {math.degrees(pos_rad):.0f} deg, "
            f"want {math.degrees(model_rad):.0f}", mavlink.MAV_SEVERITY_CRITICAL))
        if self.armed and self.mode in (Mode.AERIAL, Mode.TRANSITION) and self.failsafe in (None, "gcs"):
            self._begin_failsafe("servo", t_us, "tilt servo stuck")  # outranks GCS lost, which a GCS would end

    @property
    def wheels_failed(self) -> bool:
        """A wheel driver is lost or has reported a fault (until it is heard again or reboots):
        the ground modes and arming are refused."""
        return any(self.can.kind.get(n) == "esc" for n in self.can.failed)

    def _actuator_node_failed(self, node: int, why: str) -> None:
        """Failsafe: an actuator node is gone or faulty, so the outputs it carries are not applied.
        Flying (AERIAL, or TRANSITION on the way down), the wheels are not needed: a wheel
        driver's failure refuses the ground modes instead, and touching down disarms.
        Anything else disarms (docs/firmware-contract.md)."""
        if self.can.kind.get(node) == "esc" and self.mode in (Mode.AERIAL, Mode.TRANSITION):
            self._broadcast.append(_statustext(f"CAN node {node} {why}: no ground modes",
                                               mavlink.MAV_SEVERITY_CRITICAL))
            return
        self._broadcast.append(_statustext(f"CAN node {node} {why}: disarming", mavlink.MAV_SEVERITY_CRITICAL))
        if self.armed:
            self.armed = False
            self._broadcast.append(self.heartbeat())

    def take_telemetry(self) -> list[mavlink.MAVLink_message]:
        out, self._telemetry = self._telemetry, []
        return out

    # --- message handling ----------------------------------------------------------------
    def handle(self, msg: mavlink.MAVLink_message) -> list[mavlink.MAVLink_message]:
        """Replies to the sender of msg. See take_broadcast/take_telemetry for the rest."""
        if msg.get_srcSystem() != hil.SIM_SYSTEM_ID:  # any ground-station message: the GCS link is alive
            self._gcs_heard_us = self.last_time_us or 0
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            return []
        self._sender = (msg.get_srcSystem(), msg.get_srcComponent())  # acks go back to whoever asked
        return handler(msg)

    def _on_wheel_distance(self, msg: mavlink.MAVLink_message) -> list:
        dist = (msg.distance[0], msg.distance[1])
        if self._wheel_dist is not None and msg.time_usec > self._wheel_time_us:
            dt = (msg.time_usec - self._wheel_time_us) * 1e-6
            raw = 0.5 * ((dist[0] - self._wheel_dist[0]) + (dist[1] - self._wheel_dist[1])) / dt
            alpha = 1.0 - math.exp(-2 * math.pi * self.params["GND_V_LPF_HZ"] * dt)
            self._rel_speed += alpha * (raw - self._rel_speed)
        self._wheel_dist, self._wheel_time_us = dist, msg.time_usec
        return []

    def _on_manual_control(self, msg: mavlink.MAVLink_message) -> list:
        s = self.sticks
        s["pitch"], s["roll"] = clamp(msg.x / 1000.0, -1, 1), clamp(msg.y / 1000.0, -1, 1)
        s["throttle"], s["yaw"] = clamp(msg.z / 1000.0, 0, 1), clamp(msg.r / 1000.0, -1, 1)
        return []

    def _on_rc_override(self, msg: mavlink.MAVLink_message) -> list:
        """Channels 1-4 = roll, pitch, throttle, yaw (AETR), 1000-2000 us; 0 and 65535 leave a channel."""
        for chan, key in ((msg.chan1_raw, "roll"), (msg.chan2_raw, "pitch"), (msg.chan3_raw, "throttle"),
                          (msg.chan4_raw, "yaw")):
            if chan in (0, 65535):
                continue
            if key == "throttle":
                self.sticks[key] = clamp((chan - 1000) / 1000.0, 0, 1)
            else:
                self.sticks[key] = clamp((chan - 1500) / 500.0, -1, 1)
        return []

    # --- parameters ----------------------------------------------------------------------
    def _param_value(self, name: str) -> mavlink.MAVLink_message:
        names = list(PARAM_DEFS)
        return mavlink.MAVLink_param_value_message(name.encode(), float(self.params[name]),
                                                   mavlink.MAV_PARAM_TYPE_REAL32, len(names), names.index(name))

    def _on_param_request_list(self, msg: mavlink.MAVLink_message) -> list:
        return [self._param_value(name) for name in PARAM_DEFS]

    def _on_param_request_read(self, msg: mavlink.MAVLink_message) -> list:
        names = list(PARAM_DEFS)
        name = _param_id(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                return [_statustext(f"PARAM index {msg.param_index} out of range")]
            name = names[msg.param_index]
        if name not in PARAM_DEFS:
            return [_statustext(f"PARAM {name} unknown")]
        return [self._param_value(name)]

    def _on_param_set(self, msg: mavlink.MAVLink_message) -> list:
        name = _param_id(msg.param_id)
        if name not in PARAM_DEFS or not math.isfinite(msg.param_value):
            return [_statustext(f"PARAM {name} unknown or not a number")]
        self.params.set(name, msg.param_value)
        self._sync_gains()
        return [self._param_value(name)]

    def _sync_gains(self) -> None:
        """Apply new gains without resetting integrators."""
        self.ahrs.kp, self.ahrs.ki = self.params["AHRS_KP"], self.params["AHRS_KI"]
        self.aerial.sync()
        self.decoupled.sync()

    # --- commands and the mode manager ------------------------------------------------------
    def _on_command_long(self, msg: mavlink.MAVLink_message) -> list:
        cmd = msg.command
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm(msg.param1 > 0.5)
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            try:
                mode = Mode(int(msg.param2))
            except ValueError:
                return self._ack(cmd, mavlink.MAV_RESULT_DENIED, f"Mode {int(msg.param2)} unknown")
            reason = self._mode_refusal(mode)
            if reason:
                return self._ack(cmd, mavlink.MAV_RESULT_DENIED, reason)
            self._enter(Mode.TRANSITION if mode == Mode.AERIAL else mode)
            return self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED)
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval = int(msg.param1), msg.param2
            if interval < 0:
                self._intervals[msg_id] = -1
            elif interval == 0:
                self._intervals[msg_id] = DEFAULT_INTERVALS_US.get(msg_id, -1)
            else:
                self._intervals[msg_id] = int(interval)
            self._next_due.pop(msg_id, None)
            self._next_any_due_us = 0
            return self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED)
        if cmd in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            wanted = (int(msg.param1) if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE
                      else mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            out = self._message(wanted)
            if out is None:
                return self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED, f"Message {int(msg.param1)} not available")
            return self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED) + [out]
        return self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED)

    def _on_battery_status(self, msg: mavlink.MAVLink_message) -> list:
        """The power module's reading (on a Cube: its ADC; in HIL: the bench's BATTERY_STATUS)."""
        self.battery = (hil.battery_voltage_v(msg), msg.current_battery / 100.0, msg.battery_remaining,
                        msg.current_consumed)
        self.battery_cells = max(1, sum(1 for mv in msg.voltages if mv != 65535))
        return []

    def _on_distance_sensor(self, msg: mavlink.MAVLink_message) -> list:
        self._sensor_seen_us["range"] = self.last_time_us or 0  # (whole cm: equal readings are normal)
        return []

    def _sensor_update(self, name: str, t_us: int, value: tuple) -> None:
        self._sensor_seen_us[name] = t_us
        same = self._sensor_prev.get(name) == value
        self._sensor_repeats[name] = self._sensor_repeats.get(name, 0) + 1 if same else 0
        self._sensor_prev[name] = value

    def _check_sensors(self, t_us: int) -> None:
        """Unhealthy: not updated for FS_SENS_TIMEOUT, or stuck on one exact value. Reported
        in SYS_STATUS and a STATUSTEXT; a lost IMU disarms (nothing to balance or fly on)."""
        p = self.params
        for name, seen in self._sensor_seen_us.items():
            stale = t_us - seen > p["FS_SENS_TIMEOUT"] * 1e6
            stuck = self._sensor_repeats.get(name, 0) >= p["FS_STUCK_SAMPLES"]
            bad = stale or stuck
            if bad and name not in self.unhealthy:
                self.unhealthy.add(name)
                why = "stuck" if stuck else "not updated"
                self._broadcast.append(_statustext(f"Sensor lost: {name} ({why})", mavlink.MAV_SEVERITY_CRITICAL
                                                   if name == "imu" else mavlink.MAV_SEVERITY_WARNING))
                if name == "imu":
                    self._failsafe_disarm("IMU lost")
            elif not bad and name in self.unhealthy:
                self.unhealthy.discard(name)
                self._broadcast.append(_statustext(f"Sensor back: {name}", mavlink.MAV_SEVERITY_INFO))

    def _on_ping(self, msg: mavlink.MAVLink_message) -> list:
        """A ping request (target 0/0) is answered with the same time and sequence (MAVLink ping protocol)."""
        if msg.target_system or msg.target_component:
            return []
        return [mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())]

    def _arm(self, arm: bool) -> list:
        cmd = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        if arm:
            if self.mode == Mode.IDLE:
                return self._ack(cmd, mavlink.MAV_RESULT_DENIED, "Arm: select a mode other than IDLE first")
            if self.mode in (Mode.TRANSITION, Mode.AERIAL):
                return self._ack(cmd, mavlink.MAV_RESULT_DENIED, "Arm: only in GROUND or DECOUPLED")
            if self.wheels_failed:
                return self._ack(cmd, mavlink.MAV_RESULT_DENIED, "Arm: a wheel driver has failed")
            if self.can.stuck:
                return self._ack(cmd, mavlink.MAV_RESULT_DENIED, "Arm: a tilt servo is stuck")
            if not self.ahrs.calibrated:
                return self._ack(cmd, mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "Arm: gyro calibration running, keep still")
            if not self.armed:
                self._reset_controllers()
        else:
            self.failsafe = None  # disarmed: nothing left to protect
        self.armed = arm
        self._broadcast.append(self.heartbeat())
        return self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED)

    def _mode_refusal(self, mode: Mode) -> str | None:
        """Why a requested mode is refused now, or None (docs/wire.md, mode rules)."""
        cur = self.mode
        if mode == cur or mode == Mode.IDLE:
            return None
        if self.wheels_failed and mode in (Mode.GROUND, Mode.DECOUPLED):
            return f"{mode.name}: a wheel driver has failed"
        if mode == Mode.GROUND:
            if cur in (Mode.TRANSITION, Mode.AERIAL) and self.transition_scale > 0.0:
                return "GROUND: lower the throttle to idle first"
            return None
        if mode == Mode.DECOUPLED:
            return None if cur in (Mode.IDLE, Mode.GROUND) else f"DECOUPLED: not from {cur.name}"
        # AERIAL or TRANSITION: through the transition, from the ground, armed
        if not self.armed:
            return f"{mode.name}: arm first"
        if cur not in (Mode.GROUND, Mode.TRANSITION, Mode.AERIAL):
            return f"{mode.name}: only from GROUND"
        return None

    def _enter(self, mode: Mode) -> None:
        if mode == self.mode:
            return
        prev = self.mode
        self.mode = mode
        if mode == Mode.IDLE:
            self.armed = False
        if mode in (Mode.GROUND, Mode.DECOUPLED) and self.armed and self.wheels_failed:
            self.armed = False  # touched down with a failed wheel driver: it cannot balance
            self._broadcast.append(_statustext(f"{mode.name}: a wheel driver has failed, disarming",
                                               mavlink.MAV_SEVERITY_CRITICAL))
        if mode in (Mode.GROUND, Mode.DECOUPLED, Mode.IDLE):
            self.airborne = False
        if mode == Mode.TRANSITION and prev == Mode.GROUND:
            self.aerial.reset(self._yaw())
        if mode == Mode.TRANSITION and prev == Mode.AERIAL:
            self.ground.reset()  # touching down: the balance loop starts afresh
        if mode == Mode.DECOUPLED or prev == Mode.DECOUPLED:
            self.decoupled.reset()
            self.ground.reset()
        self._broadcast.append(self.heartbeat())
        self._broadcast.append(_statustext(f"Mode {mode.name}", mavlink.MAV_SEVERITY_INFO))

    def _automatic_mode_changes(self) -> None:
        """Ground <-> aerial goes through TRANSITION, driven by the throttle."""
        c = self.transition_scale
        if self.mode == Mode.TRANSITION and c >= 1.0:
            self.airborne = True
            self._enter(Mode.AERIAL)
        elif self.mode == Mode.AERIAL and c < self.params["TRANS_C_EXIT"]:
            self._enter(Mode.TRANSITION)
        elif self.mode == Mode.TRANSITION and self.airborne and c <= 0.0:
            self._enter(Mode.GROUND)

    def _reset_controllers(self) -> None:
        self.ground.reset()
        self.aerial.reset(self._yaw())
        self.decoupled.reset()

    def _ack(self, command: int, result: int, text: str | None = None) -> list:
        sysid, compid = self._sender
        out: list[mavlink.MAVLink_message] = [mavlink.MAVLink_command_ack_message(command, result, 0, 0, sysid, compid)]
        if text:
            out.append(_statustext(text))
        return out

    # --- the control cycle ----------------------------------------------------------------
    def _on_hil_sensor(self, msg: mavlink.MAVLink_message) -> list:
        t_us = msg.time_usec
        dt = 1.0 / 400.0 if self.last_time_us is None else max(1e-6, (t_us - self.last_time_us) * 1e-6)
        self.last_time_us = t_us
        gyro = (msg.xgyro, msg.ygyro, msg.zgyro)
        self._gyro = gyro
        # in the air the accelerometer measures thrust, not gravity: trust the gyro more, and do
        # not learn a gyro bias from it. In TRANSITION (C < 1) the wheels are on the ground.
        in_air = self.mode == Mode.AERIAL
        self.ahrs.kp = self.params["AHRS_KP_AIR" if in_air else "AHRS_KP"]
        self.ahrs.ki = 0.0 if in_air else self.params["AHRS_KI"]
        if self.armed:
            self.ahrs.calibrated = True  # the offsets are frozen once armed
        fields = msg.fields_updated
        imu_fresh = fields & (hil.FIELDS_ACCEL | hil.FIELDS_GYRO) == hil.FIELDS_ACCEL | hil.FIELDS_GYRO
        if imu_fresh:
            self._sensor_update("imu", t_us, gyro + (msg.xacc, msg.yacc, msg.zacc))
            self.ahrs.update(gyro, (msg.xacc, msg.yacc, msg.zacc), dt)  # no fresh IMU: the attitude coasts
        if fields & hil.FIELDS_MAG == hil.FIELDS_MAG:
            self._sensor_update("mag", t_us, (msg.xmag, msg.ymag, msg.zmag))
        if fields & hil.FIELD_ABS_PRESSURE:
            self._sensor_update("baro", t_us, (msg.abs_pressure,))
        self._check_sensors(t_us)
        state = self._vehicle_state(t_us, gyro, dt)
        self._check_failsafes(t_us)
        out = self._control(state, dt)
        self._automatic_mode_changes()
        self.outputs = out
        self.controls = self._controls(out)
        self.cycles += 1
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
        speed = self._rel_speed + self.params["WHEEL_RADIUS"] * pitch_rate
        alpha = 1.0 - math.exp(-2 * math.pi * self.params["GND_V_LPF_HZ"] * dt)
        self._speed_accel += alpha * ((speed - self._speed) / dt - self._speed_accel)
        self._speed = speed
        state = VehicleState(t_us * 1e-6, math.atan2(dx, dz), pitch_rate, steer_rate, speed)
        if self.mode in (Mode.TRANSITION, Mode.AERIAL):  # the full attitude only where it is used
            state.rot, state.rates_rad_s = self.ahrs.rotation_flu_nwu(), (g[0], -g[1], -g[2])
        return state

    def _check_failsafes(self, t_us: int) -> None:
        """GCS lost: level and land in the air, stop the wheels and balance on the ground.
        Battery critical: the same, latched. A returning GCS ends the GCS failsafe."""
        p = self.params
        gcs_lost = (p["FS_GCS_ENABLE"] > 0.5 and self._gcs_heard_us is not None
                    and t_us - self._gcs_heard_us > p["FS_GCS_TIMEOUT"] * 1e6)
        if self.battery is not None and self.battery[0] < p["BATT_CRT_VOLT"]:
            self._batt_low_since_us = t_us if self._batt_low_since_us is None else self._batt_low_since_us
        else:
            self._batt_low_since_us = None
        batt = self._batt_low_since_us is not None and t_us - self._batt_low_since_us >= p["BATT_CRT_TIME"] * 1e6
        if self.failsafe is None and self.armed and (gcs_lost or batt):
            self._begin_failsafe("battery" if batt else "gcs", t_us, "battery critical" if batt else "GCS lost")
        elif self.failsafe == "gcs" and not gcs_lost:
            self.failsafe = None
            self._broadcast.append(_statustext("Failsafe cleared: GCS regained", mavlink.MAV_SEVERITY_INFO))

    def _pilot(self) -> PilotInput:
        if self.failsafe is not None:
            return self._failsafe_pilot()
        return self._stick_pilot()

    def hil_lost(self) -> None:
        """Real time: the sensor stream stopped. Without sensors there is nothing to fly on."""
        self._failsafe_disarm("HIL sensors lost")

    def _begin_failsafe(self, kind: str, t_us: int, what: str) -> None:
        """Fly the failsafe pilot from now (_failsafe_pilot), from the throttle held, at most hover."""
        self.failsafe = kind
        self._failsafe_since_us = t_us
        self._failsafe_throttle = min(self.sticks["throttle"], self.params["TRANS_T_HOVER"])
        self._broadcast.append(_statustext(f"Failsafe: {what}", mavlink.MAV_SEVERITY_CRITICAL))

    def _failsafe_disarm(self, what: str) -> None:
        """Nothing left to fly on: disarm, if armed, and say why."""
        if self.armed:
            self.armed = False
            self.failsafe = None
            self._broadcast.append(_statustext(f"Failsafe: {what}, disarming", mavlink.MAV_SEVERITY_CRITICAL))
            self._broadcast.append(self.heartbeat())

    def _failsafe_pilot(self) -> PilotInput:
        """What the FC flies instead of the sticks in a failsafe."""
        p, m = self.params, self.mode
        if m in (Mode.AERIAL, Mode.TRANSITION):
            elapsed = ((self.last_time_us or 0) - self._failsafe_since_us) * 1e-6
            return PilotInput(throttle=max(0.0, self._failsafe_throttle - p["FS_LAND_RATE"] * elapsed))
        pilot = PilotInput()
        if m == Mode.DECOUPLED:  # keep the pitch it holds; no driving
            pilot.pitch_setpoint_rad = (2.0 * self.sticks["throttle"] - 1.0) * (math.pi / 2)
        return pilot

    def _stick_pilot(self) -> PilotInput:
        p, s, m = self.params, self.sticks, self.mode
        if m in (Mode.AERIAL, Mode.TRANSITION):
            a = p["PILOT_ANGLE_MAX"]
            return PilotInput(throttle=s["throttle"], roll_rad=s["roll"] * a, pitch_rad=s["pitch"] * a,
                              yaw_rate_rad_s=s["yaw"] * p["PILOT_YAW_RATE"])
        pilot = PilotInput(speed_m_s=s["pitch"] * p["PILOT_SPEED_MAX"], steer_rate_rad_s=s["yaw"] * p["PILOT_STEER_MAX"])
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
        self.transition.scale = transition_scale(pilot.throttle, self.params["TRANS_T_IDLE"], self.params["TRANS_T_HOVER"])
        return self.aerial.update(s, pilot, dt)

    def _controls(self, out: Outputs) -> list[float]:
        stall = self.params["WHEEL_STALL_TQ"]
        rng = self.params["SERVO_RANGE"]
        c = [0.0] * 16
        for i in range(2):
            c[hil.CH_THRUST[i]] = clamp(out.thrust[i], 0.0, 1.0)
            c[hil.CH_TILT[i]] = clamp(out.tilt_rad[i] / rng, -1.0, 1.0)
            c[hil.CH_WHEEL[i]] = clamp(out.wheel_torque_nm[i] / stall, -1.0, 1.0)
        return c

    # --- telemetry ---------------------------------------------------------------------------
    def _yaw(self) -> float:
        r = self.ahrs.rotation_flu_nwu()
        return math.atan2(r[3], r[0])

    def _message(self, msg_id: int) -> mavlink.MAVLink_message | None:
        t_ms = (self.last_time_us or 0) // 1000
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            roll, pitch, yaw = self.ahrs.euler_frd_ned()
            g = self._gyro
            return mavlink.MAVLink_attitude_message(t_ms, roll, pitch, yaw, g[0], g[1], g[2])
        if msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            # health: 1 = no error, also for what is not present (a 0 there reads as a failed fence, say)
            health = _HEALTHY if self.ahrs.initialised else _HEALTHY & ~mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            for name in self.unhealthy:
                health &= ~SENSOR_BITS[name]
            if self.battery is None:  # no power module heard yet: voltage and current unknown
                volt_mv, curr_ca, remaining = 65535, -1, -1
            else:
                volt_mv, curr_ca, remaining = round(self.battery[0] * 1000), round(self.battery[1] * 100), self.battery[2]
            return mavlink.MAVLink_sys_status_message(_SENSORS, _SENSORS, health, 0, min(65534, volt_mv), curr_ca,
                                                      remaining, 0, 0, 0, 0, 0, 0)
        if msg_id == mavlink.MAVLINK_MSG_ID_BATTERY_STATUS:
            if self.battery is None:
                return None
            v, a, remaining, used = self.battery
            return hil.battery_status_counts(self.battery_cells, v, a, used, -1, remaining)
        if msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, self.landed_state)
        if msg_id == mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
            return mavlink.MAVLink_named_value_float_message(t_ms & 0xFFFFFFFF, b"TRANS_C", float(self.transition_scale))
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET:
            roll, theta, yaw_nwu, thrust = self.setpoint
            # aviation FRD -> NED: roll as is, pitch = -theta, yaw = -yaw about up (docs/frames.md)
            q = _quat_from_euler(roll, -theta, -yaw_nwu)
            return mavlink.MAVLink_attitude_target_message(t_ms & 0xFFFFFFFF, ATTITUDE_TARGET_IGNORE_RATES, q,
                                                           0.0, 0.0, 0.0, float(thrust))
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mavlink.MAVLink_autopilot_version_message(
                CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, b"\0" * 8, b"\0" * 8, b"\0" * 8, 0, 0, 0)
        if msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            # no GPS indoors: home is the local origin (NED 0,0,0); latitude and longitude unknown (0)
            return mavlink.MAVLink_home_position_message(0, 0, 0, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                                         0.0, 0.0, 0.0, (self.last_time_us or 0))
        if msg_id == mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            c = self.controls
            pwm = [round(1000 + 1000 * c[0]), round(1000 + 1000 * c[1])] + [round(1500 + 500 * v) for v in c[2:6]]
            return mavlink.MAVLink_servo_output_raw_message((self.last_time_us or 0) & 0xFFFFFFFF, 0, *pwm, 0, 0)
        return None

    @property
    def landed_state(self) -> int:
        if self.mode == Mode.AERIAL:
            return mavlink.MAV_LANDED_STATE_IN_AIR
        if self.mode == Mode.TRANSITION:
            return mavlink.MAV_LANDED_STATE_LANDING if self.airborne else mavlink.MAV_LANDED_STATE_TAKEOFF
        return mavlink.MAV_LANDED_STATE_ON_GROUND

    def _schedule_telemetry(self, t_us: int) -> None:
        if t_us < self._next_any_due_us:
            return
        for msg_id, interval in self._intervals.items():
            if interval <= 0:
                continue
            due = self._next_due.get(msg_id, 0)
            if t_us >= due:
                self._next_due[msg_id] = t_us + interval
                m = self._message(msg_id)
                if m is not None:
                    self._telemetry.append(m)
        due = [self._next_due.get(i, 0) for i, iv in self._intervals.items() if iv > 0]
        self._next_any_due_us = min(due) if due else 1 << 62


def _quat_from_euler(roll: float, pitch: float, yaw: float) -> list[float]:
    """w, x, y, z of the ZYX (yaw, pitch, roll) rotation, MAVLink's convention."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy]


def _can_drain(bus: can.BusABC, codec: dc.DroneCanCodec) -> list:
    """Every complete transfer readable now, without waiting."""
    out = []
    while (msg := bus.recv(0.0)) is not None:
        r = codec.feed(msg)
        if r is not None:
            out.append(r)
    return out


def _param_id(raw: str | bytes) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return raw.split("\x00", 1)[0]


def _statustext(text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0)


def _gcs_send(g: hil.MavlinkEndpoint, msgs: list, lockstep: bool) -> None:
    """In real time a ground station may not be listening yet (hil serve); in lockstep the bench
    is the listener, and its going away ends the run."""
    try:
        g.send(msgs)
    except PeerUnreachable:
        if lockstep:
            raise


def _gcs_drain(g: hil.MavlinkEndpoint, lockstep: bool) -> list:
    try:
        return g.drain()
    except PeerUnreachable:
        if lockstep:
            raise
        return []


def run(link_url: str, gcs_urls: list[str], params: ParamStore, stats_path: Path | None, lockstep: bool,
        can_spec: str | None = None, signing: SigningConfig | None = None, clock_us: int = 0) -> int:
    """Serve the FC on its links until the bench goes away.

    Every GCS link (a ground station, an API link such as MAVSDK's) gets the broadcast and the
    telemetry; a reply goes back on the link its request came in on."""
    try:
        link = open_link(link_url)
        gcs_links = [open_link(u) for u in gcs_urls]
        can_bus = open_bus(**parse_bus_spec(can_spec)) if can_spec else None
    except (LinkError, CanConfigError) as exc:
        print(f"emulated FC: {exc}", file=sys.stderr)
        return 2
    can_codec = dc.DroneCanCodec(int(params["CAN_NODE"]))
    ep = hil.MavlinkEndpoint(link, hil.FC_SYSTEM_ID, hil.FC_COMPONENT_ID, signing=signing)
    gcss = [hil.MavlinkEndpoint(g, hil.FC_SYSTEM_ID, hil.FC_COMPONENT_ID, signing=signing) for g in gcs_links]
    by_fd = {g.link.fileno(): g for g in gcss}
    fc = FlightController(params, lockstep=lockstep)
    busy_s, reply_s, can_s, cycles = 0.0, 0.0, 0.0, 0
    last_sensor_wall = 0.0
    announced = time.monotonic()  # the hello below
    fds = [link.fileno()] + list(by_fd)
    if clock_us:  # a reboot within a run: lockstep signing timestamps go on from the clock at
        for e in (ep, *gcss):  # boot (MAVLink spec: a rebooted node's timestamps must not go back)
            e.sync_signing_clock(clock_us)
    hello = [fc.heartbeat()]
    ep.send(hello)
    for g in gcss:
        _gcs_send(g, hello, lockstep)
    try:
        while True:
            # lockstep, once the clock runs: GCS input is taken only with a HIL_SENSOR (below), so
            # how datagrams and sensor frames happen to group into wake-ups leaves no trace
            clocked = lockstep and fc.last_time_us is not None
            ready, _, _ = select.select(fds[:1] if clocked else fds, (), (), 0.05 if not lockstep else 1.0)
            if not lockstep and fc.armed and last_sensor_wall and \
                    time.monotonic() - last_sensor_wall > params["FS_HIL_TIMEOUT"]:
                fc.hil_lost()  # real hardware would see its sensor feed stop: it disarms
                out = fc.take_broadcast()
                for g in gcss:
                    _gcs_send(g, out, lockstep)
                ep.send(out)

            if not ready:
                now = time.monotonic()
                # real time: announce once a second until the bench is heard. Not in lockstep: the
                # bench listens before it starts the FC, and a wall-timed repeat would land in its
                # recording only when start-up is slow (a run would then not replay)
                if not lockstep and fc.last_time_us is None and not ep.stats.frames_rx and now - announced >= 1.0:
                    announced = now
                    ep.send([fc.heartbeat()])
                    for g in gcss:
                        _gcs_send(g, [fc.heartbeat()], lockstep)
                continue
            t0 = time.perf_counter()
            hil_out: list = []
            gcs_out: dict[int, list] = {fd: [] for fd in by_fd}
            for fd, g in by_fd.items():
                if fd in ready:
                    for f in _gcs_drain(g, lockstep):
                        gcs_out[fd].extend(fc.handle(f.msg))
            can_out: list = []
            if link.fileno() in ready:
                for f in ep.receive(0.0):
                    is_sensor = f.msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HIL_SENSOR
                    if is_sensor:
                        last_sensor_wall = time.monotonic()
                        if lockstep and signing is not None:
                            for e in (ep, *gcss):  # signing timestamps from HIL time (bridges/signing.py)
                                e.sync_signing_clock(f.msg.time_usec)
                        # lockstep: GCS input sent before this HIL_SENSOR belongs to this cycle
                        for fd, g in by_fd.items():
                            for m in _gcs_drain(g, lockstep):
                                gcs_out[fd].extend(fc.handle(m.msg))
                    hil_out.extend(fc.handle(f.msg))
                    if is_sensor and can_bus is not None:
                        tc = time.perf_counter()
                        can_out.extend(fc.can_cycle(_can_drain(can_bus, can_codec), f.msg.time_usec,
                                                    can_codec.stats.error_frames))
                        can_s += time.perf_counter() - tc
            common = fc.take_broadcast()
            telemetry = fc.take_telemetry()
            sent_early = False
            if not lockstep and hil_out:
                # real time: the actuator reply first, as a fast loop writes its outputs first;
                # the order below (GCS and CAN before the reply) is what lockstep needs
                t1 = time.perf_counter()
                ep.send(common + hil_out)
                reply_s += time.perf_counter() - t1
                sent_early = True
            for fd, g in by_fd.items():
                out = gcs_out[fd] + common + telemetry
                if out:
                    _gcs_send(g, out, lockstep)  # before the HIL reply: the bench reads it after that reply
            tc = time.perf_counter()
            if can_bus is not None:
                frames = [f for node in fc.can.take_info_requests()  # GetNodeInfo to each new node
                          for f in can_codec.encode_service(dc.uavcan.protocol.GetNodeInfo.Request(), node, request=True)]
                frames += [f for payload in can_out for f in can_codec.encode(payload)]
                send_frames(can_bus, frames)  # before the HIL reply: the bench reads CAN after that reply
            can_s += time.perf_counter() - tc
            t1 = time.perf_counter()
            if (hil_out or common) and not sent_early:
                ep.send(common + hil_out)
            t2 = time.perf_counter()
            busy_s += t2 - t0
            reply_s += t2 - t1
            cycles = fc.cycles
    except LinkClosedError:
        code = 0  # the bench closed a link: a normal end
    except KeyboardInterrupt:
        code = 0
    except can.CanError as exc:
        print(f"emulated FC: CAN bus {can_spec}: {exc}", file=sys.stderr)
        code = 3
    finally:
        link.close()
        for g in gcs_links:
            g.close()
        if can_bus is not None:
            can_bus.shutdown()
        if stats_path is not None:
            first = gcss[0].stats if gcss else None
            stats_path.write_text(json.dumps({
                "cycles": cycles, "busy_s": busy_s, "hil_reply_s": reply_s, "can_s": can_s,
                "hil_parse_s": ep.stats.parse_s, "hil_pack_s": ep.stats.pack_s, "hil_write_s": ep.stats.write_s,
                "gcs_parse_s": first.parse_s if first else 0.0, "gcs_read_s": first.read_s if first else 0.0,
                "gcs_pack_s": first.pack_s if first else 0.0, "gcs_write_s": first.write_s if first else 0.0,
                "bad_frames": ep.stats.bad_frames, "can": can_codec.stats.as_dict(),
                "frames_rx": ep.stats.frames_rx, "frames_tx": ep.stats.frames_tx,
                # MAVLink signing: frames rejected, all links, and [unsigned, badly signed] per GCS link
                "unsigned_rejected": ep.stats.unsigned_rejected + sum(g.stats.unsigned_rejected for g in gcss),
                "badsig_rejected": ep.stats.badsig_rejected + sum(g.stats.badsig_rejected for g in gcss),
                "gcs_rejected": [[g.stats.unsigned_rejected, g.stats.badsig_rejected] for g in gcss]}))
    return code


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ci", description="Emulated DoubleBee flight controller")
    ap.add_argument("--link", required=True, help="HIL link, e.g. /dev/pts/3,921600 or udpout:127.0.0.1:14560")
    ap.add_argument("--gcs", action="append", default=None,
                    help="GCS link, repeatable (default udpout:127.0.0.1:14550, where ground stations listen; "
                         "add udpout:127.0.0.1:14540 for MAVSDK); 'none' for none")
    ap.add_argument("--can", help="CAN bus for the servos and wheel drivers, python-can keywords: "
                                  "interface=socketcand,channel=can0,host=127.0.0.1,port=N (default: none)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="override a parameter")
    ap.add_argument("--stats", type=Path, help="write timing statistics as JSON here on exit")
    ap.add_argument("--realtime", action="store_true", help="no lockstep flag in HIL_ACTUATOR_CONTROLS")
    ap.add_argument("--signing-key", type=Path, help="MAVLink 2 signing on every link, with this key file "
                                                       "(docs/wire.md, signing); unsigned frames are rejected")
    ap.add_argument("--clock-us", type=int, default=0, metavar="T",
                    help="lockstep: HIL time at boot (a restart within a run); signing timestamps start from it")
    args = ap.parse_args(argv)
    # python-can's socketcand backend logs a warning for every TCP read that ends mid-frame; it
    # then waits for the rest, which is normal on a stream. Keep real errors only.
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    params = ParamStore.defaults()
    try:
        params.apply_overrides(args.param)
    except (KeyError, ValueError) as exc:
        print(f"emulated FC: {exc}", file=sys.stderr)
        return 2
    gcs_urls = [u for u in (args.gcs or ["udpout:127.0.0.1:14550"]) if u != "none"]
    try:
        signing = (SigningConfig.from_key_file(args.signing_key, wall_clock=args.realtime)
                   if args.signing_key else None)
    except SigningError as exc:
        print(f"emulated FC: {exc}", file=sys.stderr)
        return 2
    return run(args.link, gcs_urls, params, args.stats, lockstep=not args.realtime, can_spec=args.can,
               signing=signing, clock_us=args.clock_us)
