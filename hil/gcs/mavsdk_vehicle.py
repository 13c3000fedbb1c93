"""The plan's ground station on MAVSDK's C++ core (the `mavsdk` 4.x ctypes binding, no mavsdk_server).

MAVSDK sits on a `raw://` connection that the bench relays over the FC's real UDP GCS link:
each period the FC's GCS frames go into MAVSDK, and what MAVSDK sent goes to the FC at the
start of the next period. MAVSDK keeps its own threads and wall-clock timers, so the relay
pins down, in lockstep, what a plan depends on:
- after the FC's frames go in, the bench waits (wall time) until MAVSDK has dispatched them,
  so what the plan reads after a step is that step's state;
- after the plan asks for something (arm, a mode, a parameter, sticks), the bench waits until
  MAVSDK has put the request on the wire, so it reaches the FC on the next period.
What MAVSDK sends on its own timers (its HEARTBEAT, its requests on connect) reaches the FC on
whatever period is next in wall time. It changes only what the FC sends on the GCS link, never
its control state, so the HIL link and the physics replay exactly; the GCS channels of the
recording do not (docs/recording.md).

Modes are DoubleBee custom modes, so they go as COMMAND_LONG DO_SET_MODE through
`mavlink_direct`, and the mode is read from HEARTBEAT.custom_mode the same way.
"""
from __future__ import annotations

import ctypes
import json
import math
import threading
import time
from typing import Any, Callable

from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.mavlink_hil import Mode

from hil.gcs.vehicle import (PARAM_TIMEOUT_S, STICK_PERIOD_US, Attitude, BenchPort, GroundStation, VehicleCommandError)

WALL_TIMEOUT_S = 2.0   # MAVSDK's threads answer in well under a millisecond; this is for a stuck core
MAVSDK_SYSID, MAVSDK_COMPID = 245, 190  # MAVSDK's own ground-station ids (MAV_COMP_ID_MISSIONPLANNER)
SETTLE_S = 0.05        # wall time for MAVSDK to finish frames handed over before counting starts
MAVSDK_TIMEOUT_S = 2.0  # MAVSDK's own request timeout, wall time (its default is 0.5 s)


class MavsdkError(RuntimeError):
    """MAVSDK did not connect or did not act; the message says what it was waiting for."""


class MavsdkVehicle(GroundStation):
    def __init__(self, bench: BenchPort) -> None:
        # imported here, not at the top: loading MAVSDK's native library is a side effect kept out of import time
        from mavsdk import Configuration, Mavsdk  # heavy optional: MAVSDK
        from mavsdk.logging import log_subscribe  # heavy optional: MAVSDK

        self._bench = bench
        self.mode: Mode | None = None
        self.armed = False
        self.landed_state: int | None = None
        self.battery_voltage_v = math.nan
        self.battery_remaining = math.nan
        self.attitude = Attitude()
        self.status_texts: list[str] = []
        self.mode_changes: list[tuple[float, Mode]] = []
        self.named_values: dict[str, list[tuple[float, float]]] = {}
        self.log: list[tuple[str, str]] = []          # MAVSDK's own log lines: (level, text)
        self._log_flushed = 0
        self._log_before_link: int | None = None      # log lines before the FC's first frame reached MAVSDK
        self._cv = threading.Condition()
        self._tx: list[bytes] = []                    # frames MAVSDK wants sent, not yet relayed
        self._tx_seen: list[mavlink.MAVLink_message] = []  # everything MAVSDK sent, decoded
        self._tx_parser = mavlink.MAVLink(None)
        self._tx_parser.robust_parsing = True
        self._rx_passed = 0                           # FC frames handed to MAVSDK since subscribing
        self._rx_done = 0                             # ... and dispatched back to us by MAVSDK
        self._rx: list[tuple[str, int, dict]] = []    # (name, component, fields) not yet applied
        self._subscribed = False
        self._answers: list[tuple[str, dict]] = []    # COMMAND_ACK and PARAM_VALUE heard, in order
        self._sticks = (0.0, 0.0, 0.0, 0.0)
        self._sticks_due_us = 0
        self._log_handle = log_subscribe(self._on_log)
        # A ground station's ids (245/190, MAVSDK's defaults), but no HEARTBEAT before a vehicle
        # is heard: the raw connection has to exist before its byte subscription can, and a
        # HEARTBEAT sent in between fails (MAVSDK logs it as an error).
        self._mavsdk = Mavsdk(Configuration.create_manual(MAVSDK_SYSID, MAVSDK_COMPID, False))
        # MAVSDK retransmits a request after 0.5 s of wall time. The FC answers on its next period,
        # which the bench steps at once; a retransmit would only mean a loaded machine, and a
        # second copy of a command. The C API has the setting; the Python binding does not wrap it.
        set_timeout = self._mavsdk._lib.mavsdk_set_timeout_s
        set_timeout.argtypes, set_timeout.restype = [ctypes.c_void_p, ctypes.c_double], None
        set_timeout(self._mavsdk._handle, MAVSDK_TIMEOUT_S)
        self._mavsdk.add_any_connection("raw://")
        self._mavsdk.subscribe_raw_bytes_to_be_sent(self._on_tx)
        self._system: Any = None

    # --- MAVSDK's threads ----------------------------------------------------------------------
    def _on_log(self, level: Any, message: str, file: str | None, line: int) -> bool:
        with self._cv:
            self.log.append((level.name, message))
        return True  # kept in the recording (events), not printed

    def _on_tx(self, data: bytes) -> None:
        with self._cv:
            self._tx.append(data)
            self._tx_seen.extend(m for m in (self._tx_parser.parse_buffer(data) or ()) if m.get_type() != "BAD_DATA")
            self._cv.notify_all()

    def _on_rx(self, msg: Any, _user_data: Any) -> None:
        with self._cv:
            try:
                fields = json.loads(msg.fields_json) if msg.fields_json else {}
            except ValueError:
                fields = {}
            self._rx.append((msg.message_name, msg.component_id, fields))
            self._rx_done += 1
            self._cv.notify_all()

    def _wait(self, predicate: Callable[[], bool], what: str) -> None:
        with self._cv:
            if not self._cv.wait_for(predicate, WALL_TIMEOUT_S):
                raise MavsdkError(f"MAVSDK: {what} not within {WALL_TIMEOUT_S} s (wall)")

    def _await_tx(self, start: int, predicate: Callable[[mavlink.MAVLink_message], bool], what: str,
                  answered: Callable[[], bool] = lambda: False) -> None:
        """Wait until MAVSDK has sent, since index `start`, a frame matching predicate (or has
        answered already, from its own cache)."""
        try:
            self._wait(lambda: answered() or any(predicate(m) for m in self._tx_seen[start:]), f"sending {what}")
        except MavsdkError as exc:
            sent = [m.get_type() for m in self._tx_seen[start:]][-5:]
            raise MavsdkError(f"{exc}; MAVSDK sent since: {sent or 'nothing'}; its log ends: {self.log[-3:]}") from None

    # --- the bench's side ------------------------------------------------------------------------
    def connect(self) -> None:
        from mavsdk.plugins.action import Action  # heavy optional: MAVSDK
        from mavsdk.plugins.manual_control import ManualControl  # heavy optional: MAVSDK
        from mavsdk.plugins.mavlink_direct import MavlinkDirect  # heavy optional: MAVSDK
        from mavsdk.plugins.param import Param  # heavy optional: MAVSDK
        from mavsdk.plugins.telemetry import Telemetry  # heavy optional: MAVSDK

        if not self._bench.has_gcs_link:
            raise MavsdkError(f"MAVSDK needs a GCS link; {self._bench.fc_description} has none")
        deadline = time.monotonic() + WALL_TIMEOUT_S * 5
        while self._system is None:
            # the first HEARTBEAT went in with on_frames; the FC repeats it each second until the clock starts
            self._system = self._mavsdk.first_autopilot(0.1)
            if self._system is None:
                if time.monotonic() > deadline:
                    raise MavsdkError("MAVSDK: no autopilot discovered on the GCS link")
                self.on_frames(self._bench.drain_gcs())
        self._direct = MavlinkDirect(self._system)
        self._direct.subscribe_message("", self._on_rx)
        # Frames handed over before this subscription may still be on their way through MAVSDK's
        # threads and would be dispatched to it uncounted, putting the count one ahead. MAVSDK
        # turns a frame around in microseconds; after a pause none is in flight, and counting
        # starts from zero. What was dispatched is applied (it is the FC's, of period 0).
        time.sleep(SETTLE_S)
        with self._cv:
            self._rx_passed = self._rx_done = 0
        self._subscribed = True
        self._action = Action(self._system)
        self._manual = ManualControl(self._system)
        self._param = Param(self._system)
        self._telemetry = Telemetry(self._system)
        t = self._telemetry
        t.subscribe_armed(lambda armed, _ud: setattr(self, "armed", bool(armed)))
        t.subscribe_landed_state(lambda s, _ud: setattr(self, "landed_state", int(s)))
        t.subscribe_attitude_euler(self._on_attitude)
        t.subscribe_battery(self._on_battery)

    def _on_attitude(self, e: Any, _ud: Any) -> None:
        self.attitude = Attitude(e.timestamp_us * 1e-6, math.radians(e.roll_deg), math.radians(e.pitch_deg),
                                 math.radians(e.yaw_deg))

    def _on_battery(self, b: Any, _ud: Any) -> None:
        # SYS_STATUS says "unknown" as UINT16_MAX mV, which MAVSDK passes on as 65.535 V
        self.battery_voltage_v = math.nan if b.voltage_v >= 65.5 else b.voltage_v
        self.battery_remaining = b.remaining_percent

    def close(self) -> None:
        from mavsdk.logging import log_unsubscribe  # heavy optional: MAVSDK

        self._mavsdk.destroy()
        log_unsubscribe()
        self._flush_log()

    def on_period(self, t_us: int) -> None:
        if self._system is not None and t_us >= self._sticks_due_us:
            self._sticks_due_us = t_us + STICK_PERIOD_US
            start = len(self._tx_seen)
            self._manual.set_manual_control_input(*self._sticks)
            self._await_tx(start, lambda m: m.get_type() == "MANUAL_CONTROL", "MANUAL_CONTROL")
        with self._cv:
            out, self._tx = self._tx, []
        if out:
            self._bench.queue_raw(b"".join(out), len(out))
        self._flush_log()

    def _flush_log(self) -> None:
        """MAVSDK's log lines, into the recording from the bench's thread."""
        with self._cv:
            first, lines = self._log_flushed, self.log[self._log_flushed:]
            self._log_flushed = len(self.log)
        for i, (level, text) in enumerate(lines, first):
            # Under load MAVSDK may send its own first frame in the instant between adding the
            # raw connection and subscribing to its bytes, and log "Sending message failed". That
            # is before any FC frame reached it: recorded, marked, not a fault of the link.
            before = self._log_before_link is None or i < self._log_before_link
            self._bench.event("mavsdk_log", level=level, text=text, **({"before_link": True} if before else {}))

    def on_frames(self, frames: list) -> None:
        if not frames:
            return
        if self._log_before_link is None:
            with self._cv:
                self._log_before_link = len(self.log)
        data = b"".join(f.raw for f in frames)
        if self._subscribed:
            with self._cv:
                self._rx_passed += len(frames)
                target = self._rx_passed
            self._mavsdk.pass_received_raw_bytes(data)
            self._wait(lambda: self._rx_done >= target, f"dispatching {len(frames)} FC frames")
        else:
            self._mavsdk.pass_received_raw_bytes(data)
        with self._cv:
            rx, self._rx = self._rx, []
        for name, comp, f in rx:
            self._apply(name, comp, f)

    def _apply(self, name: str, comp: int, f: dict) -> None:
        now = self._bench.time_s
        if name == "HEARTBEAT" and comp == hil.FC_COMPONENT_ID:
            try:
                mode = Mode(int(f.get("custom_mode", -1)))
            except ValueError:
                return
            if mode != self.mode:
                self.mode_changes.append((now, mode))
            self.mode = mode
        elif name == "STATUSTEXT":
            text = str(f.get("text", "")).rstrip("\x00")
            self.status_texts.append(text)
            self._bench.event("statustext", text=text)
        elif name in ("COMMAND_ACK", "PARAM_VALUE"):
            self._answers.append((name, f))
        elif name == "NAMED_VALUE_FLOAT":
            key = str(f.get("name", "")).rstrip("\x00")
            self.named_values.setdefault(key, []).append((now, float(f.get("value", math.nan))))

    # --- what a plan does --------------------------------------------------------------------------
    def _call(self, start: Callable[[Callable[..., None]], None], sent: Callable[[mavlink.MAVLink_message], bool],
              answer: Callable[[str, dict], bool], what: str, timeout_s: float) -> tuple:
        """Start a MAVSDK call and step until the FC has answered it; return the call's result.

        `start(done)` begins the call and makes MAVSDK call done(*result). The bench waits (wall
        time) until the request is on the wire, steps (sim time) until the FC's answer (`answer`
        on a dispatched message) has been heard, then waits (wall time) for MAVSDK's own
        callback, without stepping: so the call returns on a known period, the one after the
        answer, whatever MAVSDK's threads do."""
        box: list[tuple] = []
        i, j = len(self._tx_seen), len(self._answers)  # before the call: MAVSDK may send at once
        start(lambda *args: box.append(args))
        self._await_tx(i, sent, what, lambda: bool(box))
        self._bench.event("command", client="mavsdk", what=what)
        self._bench.run_until(lambda: bool(box) or any(answer(n, f) for n, f in self._answers[j:]), timeout_s,
                              f"the FC's answer to {what}")
        with self._cv:
            self._cv.wait_for(lambda: bool(box), WALL_TIMEOUT_S)
        if not box:  # MAVSDK wants more than one answer (a retry, IN_PROGRESS): step until it is done
            self._bench.run_until(lambda: bool(box), timeout_s, f"MAVSDK's answer to {what}")
        return box[0]

    def _command_long(self, command: int, params: list[float]) -> Any:
        from mavsdk.plugins.mavlink_direct import MavlinkMessage  # heavy optional: MAVSDK
        fields = {"target_system": hil.FC_SYSTEM_ID, "target_component": hil.FC_COMPONENT_ID,
                  "command": command, "confirmation": 0,
                  **{f"param{i + 1}": float(p) for i, p in enumerate(params)}}
        return MavlinkMessage(message_name="COMMAND_LONG", system_id=0, component_id=0,
                              target_system_id=hil.FC_SYSTEM_ID, target_component_id=hil.FC_COMPONENT_ID,
                              fields_json=json.dumps(fields))

    def try_command(self, command: int, *params: float, timeout_s: float = 1.0) -> int:
        from mavsdk.plugins.mavlink_direct import MavlinkDirectResult  # heavy optional: MAVSDK
        p = list(params) + [0.0] * (7 - len(params))
        result, ack, _ud = self._call(lambda done: self._direct.send_command_async(self._command_long(command, p), done),
                                      lambda m: m.get_type() == "COMMAND_LONG" and m.command == command,
                                      _ack_of(command), f"COMMAND_LONG {command}", timeout_s)
        if result != MavlinkDirectResult.SUCCESS:
            raise VehicleCommandError(f"MAVSDK: command {command}: no final COMMAND_ACK ({result.name})")
        return int(json.loads(ack.fields_json)["result"])

    def _arm_disarm(self, name: str, arm: bool) -> None:
        from mavsdk.plugins.action import ActionResult  # heavy optional: MAVSDK
        call = self._action.arm_async if arm else self._action.disarm_async
        cmd = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        result, _ud = self._call(call, lambda m: m.get_type() == "COMMAND_LONG" and m.command == cmd,
                                 _ack_of(cmd), f"action.{name}", 1.0)
        if result != ActionResult.SUCCESS:
            last = f" ({self.status_texts[-1]})" if self.status_texts else ""
            raise VehicleCommandError(f"MAVSDK action.{name}: {result.name}{last}")

    def arm(self) -> None:
        self._arm_disarm("arm", True)

    def disarm(self) -> None:
        self._arm_disarm("disarm", False)

    def set_sticks(self, roll: float = 0.0, pitch: float = 0.0, throttle: float = 0.0, yaw: float = 0.0) -> None:
        """MAVSDK's manual_control input: x pitch, y roll, z throttle 0..1, r yaw; sent from the next period."""
        clamp = lambda v, lo, hi: max(lo, min(hi, v))
        self._sticks = (clamp(pitch, -1, 1), clamp(roll, -1, 1), clamp(throttle, 0, 1), clamp(yaw, -1, 1))
        self._sticks_due_us = 0

    def _blocking(self, fn: Callable[[], Any], sent: Callable[[mavlink.MAVLink_message], bool],
                  answer: Callable[[str, dict], bool], what: str, timeout_s: float) -> Any:
        """A blocking MAVSDK call (the param plugin has no async form), on a worker thread."""
        def start(done: Callable[..., None]) -> None:
            def work() -> None:
                try:
                    done(fn(), None)
                except Exception as exc:  # handed to the plan's thread
                    done(None, exc)
            # a daemon thread: a call MAVSDK never finishes (its core destroyed) must not hold up exit
            threading.Thread(target=work, name=f"mavsdk {what}", daemon=True).start()
        value, error = self._call(start, sent, answer, what, timeout_s)
        if error is not None:
            raise error
        return value

    def get_param(self, name: str, timeout_s: float = PARAM_TIMEOUT_S) -> float:
        return float(self._blocking(lambda: self._param.get_param_float(name),
                                    lambda m: m.get_type() in ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST"),
                                    _param_value_of(name), f"param get {name}", timeout_s))

    def set_param(self, name: str, value: float, timeout_s: float = PARAM_TIMEOUT_S) -> None:
        self._blocking(lambda: self._param.set_param_float(name, float(value)),
                       lambda m: m.get_type() == "PARAM_SET", _param_value_of(name), f"param set {name}", timeout_s)


def _ack_of(command: int) -> Callable[[str, dict], bool]:
    return lambda name, f: name == "COMMAND_ACK" and f.get("command") == command


def _param_value_of(param: str) -> Callable[[str, dict], bool]:
    return lambda name, f: name == "PARAM_VALUE" and str(f.get("param_id", "")).rstrip("\x00") == param
