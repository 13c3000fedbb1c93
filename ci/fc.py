"""The emulated DoubleBee flight controller: firmware logic behind a MAVLink link.

`FlightController` is the firmware: it consumes MAVLink messages and returns the messages it
sends, with no I/O of its own, so it can be driven by a process loop (`run`) or a test.
In lockstep it runs exactly one control cycle per HIL_SENSOR, and HIL_SENSOR.time_usec is
its only clock: no wall time enters its outputs, so the same inputs give the same bytes.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.link import LinkClosedError, LinkError, open_link
from bridges.mavlink_hil import Mode

from .controllers import GroundController, Outputs, PilotInput, VehicleState
from .estimator import MahonyFilter
from .params import ParamStore


SUPPORTED_MODES = {Mode.IDLE, Mode.GROUND}
HEARTBEAT_PERIOD_US = 1_000_000


class FlightController:
    def __init__(self, params: ParamStore, lockstep: bool = True) -> None:
        self.params = params
        self.lockstep = lockstep
        self.ahrs = MahonyFilter(params["AHRS_KP"], params["AHRS_KI"])
        self.ground = GroundController(params)
        self.mode = Mode.IDLE
        self.armed = False
        self.pilot = PilotInput()
        self.last_time_us: int | None = None
        self.next_heartbeat_us = 0
        self.cycles = 0
        # wheel odometry
        self._wheel_dist: tuple[float, float] | None = None
        self._wheel_time_us = 0
        self._rel_speed = 0.0       # wheel speed relative to the chassis, m/s, low-passed
        self._speed = 0.0
        self._speed_accel = 0.0
        self._pitch_rate = 0.0
        self._handlers = {
            "HIL_SENSOR": self._on_hil_sensor,
            "WHEEL_DISTANCE": self._on_wheel_distance,
            "COMMAND_LONG": self._on_command_long,
            "HEARTBEAT": lambda m: [],
            "DISTANCE_SENSOR": lambda m: [],
        }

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

    # --- message handling ----------------------------------------------------------------
    def handle(self, msg: mavlink.MAVLink_message) -> list[mavlink.MAVLink_message]:
        handler = self._handlers.get(msg.get_type())
        return handler(msg) if handler else []

    def _on_wheel_distance(self, msg: mavlink.MAVLink_message) -> list:
        dist = (msg.distance[0], msg.distance[1])
        if self._wheel_dist is not None and msg.time_usec > self._wheel_time_us:
            dt = (msg.time_usec - self._wheel_time_us) * 1e-6
            raw = 0.5 * ((dist[0] - self._wheel_dist[0]) + (dist[1] - self._wheel_dist[1])) / dt
            alpha = 1.0 - math.exp(-2 * math.pi * self.params["GND_V_LPF_HZ"] * dt)
            self._rel_speed += alpha * (raw - self._rel_speed)
        self._wheel_dist, self._wheel_time_us = dist, msg.time_usec
        return []

    def _on_command_long(self, msg: mavlink.MAVLink_message) -> list:
        cmd = msg.command
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = msg.param1 > 0.5
            if arm and self.mode == Mode.IDLE:
                return self._ack(cmd, mavlink.MAV_RESULT_DENIED, "Arm: select a mode other than IDLE first")
            self.armed = arm
            if arm:
                self.ground.reset()
            return self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED)
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            try:
                mode = Mode(int(msg.param2))
            except ValueError:
                return self._ack(cmd, mavlink.MAV_RESULT_DENIED, f"Mode {int(msg.param2)} unknown")
            if mode not in SUPPORTED_MODES:
                return self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED, f"Mode {mode.name} not implemented")
            if mode != self.mode:
                self.ground.reset()
            self.mode = mode
            if mode == Mode.IDLE:
                self.armed = False
            return self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED)
        return self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED)

    def _ack(self, command: int, result: int, text: str | None = None) -> list:
        """COMMAND_ACK; an accepted change of mode or arming state is announced at once by HEARTBEAT."""
        out: list[mavlink.MAVLink_message] = [mavlink.MAVLink_command_ack_message(command, result, 0, 0, 0, 0)]
        if result == mavlink.MAV_RESULT_ACCEPTED:
            out.append(self.heartbeat())
        if text:
            out.append(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_WARNING, text.encode()[:50], 0, 0))
        return out

    def _on_hil_sensor(self, msg: mavlink.MAVLink_message) -> list:
        t_us = msg.time_usec
        dt = 1.0 / 400.0 if self.last_time_us is None else max(1e-6, (t_us - self.last_time_us) * 1e-6)
        self.last_time_us = t_us
        gyro = (msg.xgyro, msg.ygyro, msg.zgyro)
        self.ahrs.update(gyro, (msg.xacc, msg.yacc, msg.zacc), dt)
        state = self._vehicle_state(t_us, gyro, dt)
        out = self._control(state, dt)
        self.cycles += 1
        reply: list[mavlink.MAVLink_message] = [
            hil.hil_actuator_controls(t_us, self._controls(out), self.base_mode, self.lockstep)]
        if t_us >= self.next_heartbeat_us:
            self.next_heartbeat_us = t_us + HEARTBEAT_PERIOD_US
            reply.append(self.heartbeat())
        return reply

    def _vehicle_state(self, t_us: int, gyro_frd: tuple[float, float, float], dt: float) -> VehicleState:
        dx, dy, dz = self.ahrs.down_body()
        # body FRD rates -> paper axes: pitch about FLU +y is -y_FRD; steer about world up
        pitch_rate = -gyro_frd[1]
        steer_rate = -(gyro_frd[0] * dx + gyro_frd[1] * dy + gyro_frd[2] * dz)
        speed = self._rel_speed + self.params["WHEEL_RADIUS"] * pitch_rate
        alpha = 1.0 - math.exp(-2 * math.pi * self.params["GND_V_LPF_HZ"] * dt)
        self._speed_accel += alpha * ((speed - self._speed) / dt - self._speed_accel)
        self._speed = speed
        return VehicleState(t_us * 1e-6, self.ahrs.pitch_paper_rad(), pitch_rate, steer_rate, speed)

    def _control(self, s: VehicleState, dt: float) -> Outputs:
        if not self.armed or self.mode == Mode.IDLE:
            return Outputs()
        return self.ground.update(s, self.pilot, dt, self._speed_accel)

    def _controls(self, out: Outputs) -> list[float]:
        clamp = lambda v, lo, hi: lo if v < lo else hi if v > hi else v
        stall = self.params["WHEEL_STALL_TQ"]
        rng = self.params["SERVO_RANGE"]
        c = [0.0] * 16
        for i in range(2):
            c[hil.CH_THRUST[i]] = clamp(out.thrust[i], 0.0, 1.0)
            c[hil.CH_TILT[i]] = clamp(out.tilt_rad[i] / rng, -1.0, 1.0)
            c[hil.CH_WHEEL[i]] = clamp(out.wheel_torque_nm[i] / stall, -1.0, 1.0)
        return c


def run(link_url: str, params: ParamStore, stats_path: Path | None, lockstep: bool) -> int:
    """Serve the FC on a link until the bench goes away."""
    try:
        link = open_link(link_url)
    except LinkError as exc:
        print(f"emulated FC: {exc}", file=sys.stderr)
        return 2
    ep = hil.MavlinkEndpoint(link, hil.FC_SYSTEM_ID, hil.FC_COMPONENT_ID)
    fc = FlightController(params, lockstep=lockstep)
    busy_s, cycles = 0.0, 0
    ep.send([fc.heartbeat()])
    code = 0
    try:
        while True:
            frames = ep.receive(1.0)
            if not frames:
                if fc.last_time_us is None:
                    ep.send([fc.heartbeat()])  # announce until the bench starts the clock
                continue
            t0 = time.perf_counter()
            out: list = []
            for f in frames:
                out.extend(fc.handle(f.msg))
            if out:
                ep.send(out)
            busy_s += time.perf_counter() - t0
            cycles = fc.cycles
    except LinkClosedError:
        code = 0  # the bench closed the link: a normal end
    except KeyboardInterrupt:
        code = 0
    finally:
        link.close()
        if stats_path is not None:
            stats_path.write_text(json.dumps({
                "cycles": cycles, "busy_s": busy_s, "bad_frames": ep.stats.bad_frames,
                "frames_rx": ep.stats.frames_rx, "frames_tx": ep.stats.frames_tx}))
    return code


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ci", description="Emulated DoubleBee flight controller")
    ap.add_argument("--link", required=True, help="HIL link, e.g. /dev/pts/3,921600 or udpout:127.0.0.1:14560")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="override a parameter")
    ap.add_argument("--stats", type=Path, help="write timing statistics as JSON here on exit")
    ap.add_argument("--realtime", action="store_true", help="no lockstep flag in HIL_ACTUATOR_CONTROLS")
    args = ap.parse_args(argv)
    params = ParamStore.defaults()
    try:
        params.apply_overrides(args.param)
    except (KeyError, ValueError) as exc:
        print(f"emulated FC: {exc}", file=sys.stderr)
        return 2
    return run(args.link, params, args.stats, lockstep=not args.realtime)
