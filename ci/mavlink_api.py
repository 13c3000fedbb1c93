"""The FC's MAVLink API: what a ground station sees of it (docs/wire.md, the GCS link).

The GCS-facing handlers (COMMAND_LONG, PARAM_*, MANUAL_CONTROL, RC_CHANNELS_OVERRIDE, PING),
the telemetry builders and their schedule on HIL time, HEARTBEAT and acks. Part of
FlightController (a mixin): a handler takes one decoded message and returns the replies to
its sender; what goes to every link is left in the FC's broadcast, telemetry in its telemetry.
No I/O: ci/board.py moves the bytes.
"""
from __future__ import annotations

import functools
import math
import operator

from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.mavlink_hil import Mode

from . import modes
from .controllers import clamp
from .params import PARAM_DEFS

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


class MavlinkApi:
    """Mixin of FlightController: the GCS-facing handlers and the telemetry."""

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

    def take_telemetry(self) -> list[mavlink.MAVLink_message]:
        out, self._telemetry = self._telemetry, []
        return out

    # --- sticks ---------------------------------------------------------------------------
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
        return mavlink.MAVLink_param_value_message(name.encode(), float(getattr(self.params, name)),
                                                   mavlink.MAV_PARAM_TYPE_REAL32, len(names), names.index(name))

    def _on_param_request_list(self, msg: mavlink.MAVLink_message) -> list:
        return [self._param_value(name) for name in PARAM_DEFS]

    def _on_param_request_read(self, msg: mavlink.MAVLink_message) -> list:
        names = list(PARAM_DEFS)
        name = _param_id(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                return [statustext(f"PARAM index {msg.param_index} out of range")]
            name = names[msg.param_index]
        if name not in PARAM_DEFS:
            return [statustext(f"PARAM {name} unknown")]
        return [self._param_value(name)]

    def _on_param_set(self, msg: mavlink.MAVLink_message) -> list:
        name = _param_id(msg.param_id)
        if name not in PARAM_DEFS or not math.isfinite(msg.param_value):
            return [statustext(f"PARAM {name} unknown or not a number")]
        self.params.set(name, msg.param_value)
        self._sync_gains()
        return [self._param_value(name)]

    def _sync_gains(self) -> None:
        """Apply new gains without resetting integrators."""
        self.ahrs.kp, self.ahrs.ki = self.params.AHRS_KP, self.params.AHRS_KI
        self.aerial.sync()
        self.decoupled.sync()

    # --- commands ---------------------------------------------------------------------------
    def _on_command_long(self, msg: mavlink.MAVLink_message) -> list:
        cmd = msg.command
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm(msg.param1 > 0.5)
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            try:
                mode = Mode(int(msg.param2))
            except (ValueError, OverflowError):  # not a mode, or not even a number (inf, nan)
                return self._ack(cmd, mavlink.MAV_RESULT_DENIED, f"Mode {msg.param2!r} unknown")
            reason = self._mode_refusal(mode)
            if reason:
                return self._ack(cmd, mavlink.MAV_RESULT_DENIED, reason)
            self._enter(modes.entered_as(mode))
            return self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED)
        # a message id or interval that is not a number (MAVSDK sends NaN in the params it leaves unused)
        needed = {mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: (msg.param1, msg.param2),
                  mavlink.MAV_CMD_REQUEST_MESSAGE: (msg.param1,)}.get(cmd, ())
        if not all(math.isfinite(v) for v in needed):
            return self._ack(cmd, mavlink.MAV_RESULT_DENIED, "Message id or interval not a number")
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

    def _on_ping(self, msg: mavlink.MAVLink_message) -> list:
        """A ping request (target 0/0) is answered with the same time and sequence (MAVLink ping protocol)."""
        if msg.target_system or msg.target_component:
            return []
        return [mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())]

    def _arm(self, arm: bool) -> list:
        cmd = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        if not arm:
            self.disarm("pilot")
            return self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED)
        refused = modes.arm_refusal(self)
        if refused is not None:
            result = mavlink.MAV_RESULT_TEMPORARILY_REJECTED if refused.temporary else mavlink.MAV_RESULT_DENIED
            return self._ack(cmd, result, f"Arm: {refused.why}")
        if not self.armed:
            self._reset_controllers()
        self.armed = True
        self._broadcast.append(self.heartbeat())
        return self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED)

    def _ack(self, command: int, result: int, text: str | None = None) -> list:
        sysid, compid = self._sender
        out: list[mavlink.MAVLink_message] = [mavlink.MAVLink_command_ack_message(command, result, 0, 0, sysid, compid)]
        if text:
            out.append(statustext(text))
        return out

    # --- telemetry ---------------------------------------------------------------------------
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


def _param_id(raw: str | bytes) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return raw.split("\x00", 1)[0]


def statustext(text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0)

