"""The emulated DoubleBee flight controller: firmware logic behind two MAVLink links.

`FlightController` is the firmware: it consumes MAVLink messages and returns the messages it
sends, with no I/O of its own, so the board (ci/board.py, `run`) or a test can drive it.
- The HIL link carries sensors in and actuator outputs out. In lockstep the FC runs exactly
  one control cycle per HIL_SENSOR (ci/cycle.py), and HIL_SENSOR.time_usec is its only clock.
- The GCS link carries the pilot and the ground station: commands, sticks, parameters,
  telemetry (ci/mavlink_api.py). In lockstep, GCS input is taken at the start of a cycle, and
  the cycle's GCS output is sent before its HIL reply, so a run replays exactly (docs/wire.md).
- The mode manager's rules are a table (ci/modes.py); the failsafes and the one `disarm`
  are in ci/failsafes.py. This module holds the state, the dispatch, CAN and mode entry.
"""
from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.mavlink_hil import Mode

from . import modes
from .can_out import CanActuatorOutput
from .controllers import (AerialController, DecoupledController, GroundController, Outputs, TransitionController)
from .cycle import ControlCycle
from .estimator import MahonyFilter
from .failsafes import Failsafes
from .mavlink_api import DEFAULT_INTERVALS_US, MavlinkApi, statustext
from .params import ParamStore


class FlightController(ControlCycle, Failsafes, MavlinkApi):
    def __init__(self, params: ParamStore, lockstep: bool = True) -> None:
        self.params = params
        self.lockstep = lockstep
        self.ahrs = MahonyFilter(params.AHRS_KP, params.AHRS_KI)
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
        self._batt_volt_filt: float | None = None   # V, for the thrust's voltage compensation
        self._batt_time_us = 0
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
        self._rel_accel = 0.0     # d/dt of the wheels' speed relative to the body, m/s^2
        self._pitch_rate = 0.0
        self._pitch_accel = 0.0   # d/dt of the gyro's pitch rate, rad/s^2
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

    @property
    def transition_scale(self) -> float:
        return self.transition.scale

    @property
    def gyro_calibrated(self) -> bool:
        return self.ahrs.calibrated

    def take_broadcast(self) -> list[mavlink.MAVLink_message]:
        out, self._broadcast = self._broadcast, []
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

    # --- CAN --------------------------------------------------------------------------------
    def can_cycle(self, received: list, t_us: int, error_frames: int = 0) -> list:
        """CAN for this cycle: take in what the nodes sent (and the bus's error-frame count so
        far), return the payloads to send."""
        for r in received:
            line = self.can.on_transfer(r, t_us)
            if line:
                self._broadcast.append(statustext(line, mavlink.MAV_SEVERITY_INFO))
        line = self.can.error_frame_report(error_frames, t_us)
        if line:
            self._broadcast.append(statustext(line, mavlink.MAV_SEVERITY_WARNING))
        for node, why in self.can.newly_failed(t_us):
            self._actuator_node_failed(node, why)
        for node, aid, model, pos in self.can.newly_stuck():
            self._servo_stuck(node, aid, model, pos, t_us)
        return self.can.outputs(t_us, self.controls)

    # --- the mode manager (rules: ci/modes.py) ---------------------------------------------
    def _mode_refusal(self, mode: Mode) -> str | None:
        """Why a requested mode is refused now, or None (docs/wire.md, mode rules)."""
        return modes.refusal(self, mode)

    def _enter(self, mode: Mode) -> None:
        if mode == self.mode:
            return
        prev = self.mode
        self.mode = mode
        if mode == Mode.IDLE:
            self.disarm("mode")
        if mode in (Mode.GROUND, Mode.DECOUPLED) and self.wheels_failed:
            # touched down with a failed wheel driver: it cannot balance
            self.disarm("mode", f"{mode.name}: a wheel driver has failed, disarming")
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
        self._broadcast.append(statustext(f"Mode {mode.name}", mavlink.MAV_SEVERITY_INFO))

    def _automatic_mode_changes(self) -> None:
        """Ground <-> aerial goes through TRANSITION, driven by the throttle (modes.AUTOMATIC)."""
        change = modes.automatic_change(self)
        if change is not None:
            if change.lifts_off:
                self.airborne = True
            self._enter(change.target)

    def _reset_controllers(self) -> None:
        self.ground.reset()
        self.aerial.reset(self._yaw())
        self.decoupled.reset()

