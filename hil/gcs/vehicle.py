"""The vehicle handle a plan drives, as a pilot and ground station would.

Everything goes over MAVLink on the FC's ground-station link: COMMAND_LONG, MANUAL_CONTROL
sticks, the PARAM protocol; telemetry comes back the same way. Messages are queued to the
start of the next control period, so in lockstep a command lands on a known cycle and a run
replays exactly. Waits are in sim time.

`GroundStation` is the capability; its clients are registered by name: `pymavlink` (this
file, the bench's own codec) and `mavsdk` (hil/gcs/mavsdk_vehicle.py, MAVSDK's C++ core). A plan
asks for one with `@pytest.mark.gcs_client("mavsdk")` and sees the same methods either way.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from abc import ABC, abstractmethod
from typing import Any, Callable, Protocol

from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.mavlink_hil import Mode


class BenchPort(Protocol):
    """What a ground-station client may use of the bench: a protocol, not the class (labgrid's
    bindings), so clients and the bench do not import each other."""

    @property
    def time_s(self) -> float: ...
    @property
    def period_s(self) -> float: ...
    @property
    def has_gcs_link(self) -> bool: ...
    @property
    def fc_description(self) -> str: ...
    def drain_gcs(self) -> list: ...
    def queue(self, msg: mavlink.MAVLink_message) -> None: ...
    def queue_raw(self, data: bytes, frames: int) -> None: ...
    def run_for(self, duration_s: float, probe: Callable[[Any], Any] | None = None) -> list: ...
    def run_until(self, predicate: Callable[[], bool], timeout_s: float, what: str) -> float: ...
    def event(self, kind: str, /, **fields: Any) -> None: ...


class VehicleCommandError(RuntimeError):
    """The FC refused or did not acknowledge a command."""


_RESULTS = {v: k for k, v in vars(mavlink).items() if k.startswith("MAV_RESULT_") and isinstance(v, int)}
STICK_PERIOD_US = 50_000  # MANUAL_CONTROL keep-alive, 20 Hz like a ground station's joystick
# sim time to wait for a PARAM_VALUE, asking again every PARAM_RETRY_S: the emulated FC answers in a
# period; PX4 SITL reads its MAVLink in a thread of its own on the wall clock, so in lockstep at 7x
# real time 1 s of sim is 0.14 s of wall, and less on a loaded machine (5 s was too short there)
PARAM_TIMEOUT_S = 10.0
PARAM_RETRY_S = 1.0


@dataclass
class Attitude:
    """From the FC's ATTITUDE telemetry: aviation roll/pitch/yaw, FRD -> NED, rad."""
    time_s: float = math.nan
    roll_rad: float = math.nan
    pitch_rad: float = math.nan
    yaw_rad: float = math.nan


class GcsPeer(ABC):
    """Whatever the bench puts on the FC's ground-station side: it hears the FC's GCS frames
    each period and may queue frames for the next one."""

    def connect(self) -> None:
        """Called once the FC's first HEARTBEAT is in."""

    def close(self) -> None:
        """Release the client; the bench calls it before closing the links."""

    @abstractmethod
    def on_period(self, t_us: int) -> None:
        """At each period start, before the bench writes to the FC: queue what is due."""

    @abstractmethod
    def on_frames(self, frames: list) -> None:
        """The FC's GCS frames of this period (bridges.mavlink_hil.RxFrame)."""


class GroundStation(GcsPeer):
    """What a plan may do with the vehicle and what it hears back; sim-time waits."""

    mode: Mode | None
    armed: bool
    mode_changes: list[tuple[float, Mode]]
    status_texts: list[str]
    named_values: dict[str, list[tuple[float, float]]]

    @abstractmethod
    def try_command(self, command: int, *params: float, timeout_s: float = 1.0) -> int: ...

    @abstractmethod
    def arm(self) -> None: ...

    @abstractmethod
    def disarm(self) -> None: ...

    @abstractmethod
    def set_sticks(self, roll: float = 0.0, pitch: float = 0.0, throttle: float = 0.0, yaw: float = 0.0) -> None: ...

    @abstractmethod
    def get_param(self, name: str, timeout_s: float = PARAM_TIMEOUT_S) -> float: ...

    @abstractmethod
    def set_param(self, name: str, value: float, timeout_s: float = PARAM_TIMEOUT_S) -> None: ...

    def command(self, command: int, *params: float, timeout_s: float = 1.0) -> None:
        """Send COMMAND_LONG and wait, in sim time, for an ACCEPTED ack."""
        result = self.try_command(command, *params, timeout_s=timeout_s)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            last = f" ({self.status_texts[-1]})" if self.status_texts else ""
            raise VehicleCommandError(f"command {command} refused: {_RESULTS.get(result, result)}{last}")

    def set_mode(self, mode: Mode) -> None:
        """A mode of the FC's firmware (Mode, CopterMode, Px4Mode: each knows its DO_SET_MODE params)."""
        self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *mode.do_set_mode)

    def try_set_mode(self, mode: Mode) -> int:
        return self.try_command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                *mode.do_set_mode)


class RecordedGroundStation(GcsPeer):
    """Sends a recording's ground-station frames again, byte for byte, in the periods they were
    sent in (hil replay RUN.mcap); it listens only to know the mode."""

    def __init__(self, bench: BenchPort) -> None:
        self._bench = bench
        self.schedule: dict[int, list[bytes]] = {}
        self.mode: Mode | None = None

    def on_period(self, t_us: int) -> None:
        for data in self.schedule.pop(t_us, ()):
            self._bench.queue_raw(data, 1)

    def on_frames(self, frames: list) -> None:
        for f in frames:
            m = f.msg
            if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == hil.FC_COMPONENT_ID:
                try:
                    self.mode = Mode(m.custom_mode)
                except ValueError:
                    pass


def sticks_to_manual_control(roll: float, pitch: float, throttle: float, yaw: float) -> tuple[int, int, int, int]:
    """MANUAL_CONTROL x (pitch), y (roll), z (throttle 0..1000), r (yaw), each in -1000..1000."""
    clamp = lambda v, lo, hi: max(lo, min(hi, v))
    return (round(clamp(pitch, -1, 1) * 1000), round(clamp(roll, -1, 1) * 1000),
            round(clamp(throttle, 0, 1) * 1000), round(clamp(yaw, -1, 1) * 1000))


# integer parameters, as PX4 sends them: their bytes in param_value's float (MAVLink's bytewise encoding)
_BYTEWISE = {mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b", mavlink.MAV_PARAM_TYPE_UINT16: "<H",
             mavlink.MAV_PARAM_TYPE_INT16: "<h", mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i"}


def param_value(msg: mavlink.MAVLink_param_value_message, autopilot: int | None) -> float:
    """A PARAM_VALUE's value. PX4 packs integers bytewise into the float; ArduPilot and the
    emulated FC send every value as a plain float (C cast)."""
    fmt = _BYTEWISE.get(msg.param_type)
    if fmt is None or autopilot != mavlink.MAV_AUTOPILOT_PX4:
        return msg.param_value
    raw = struct.pack("<f", msg.param_value)
    return float(struct.unpack_from(fmt, raw)[0])


class Vehicle(GroundStation):
    """The bench's own ground station: pymavlink messages, queued to the next period."""

    def __init__(self, bench: BenchPort) -> None:
        self._bench = bench
        self.mode: Mode | None = None
        self.custom_mode: int | None = None  # HEARTBEAT.custom_mode as heard (another firmware's modes)
        self.armed = False
        self.heartbeats = 0
        self.last_heartbeat_s = math.nan   # sim time of the FC's last HEARTBEAT heard
        self.landed_state: int | None = None
        self.autopilot: int | None = None  # HEARTBEAT.autopilot: how its PARAM_VALUEs encode integers
        self.target_system = hil.FC_SYSTEM_ID  # the system commands go to: the autopilot's, once heard
        self.attitude = Attitude()
        self.status_texts: list[str] = []
        self.params: dict[str, float] = {}
        self.mode_changes: list[tuple[float, Mode]] = []   # (sim time, new mode) as heard
        self.named_values: dict[str, list[tuple[float, float]]] = {}  # NAMED_VALUE_FLOAT history
        self.last: dict[str, mavlink.MAVLink_message] = {}  # the last message of each type heard (HOME_POSITION, ...)
        self.param_types: dict[str, int] = {}  # PARAM_VALUE.param_type by name, as the FC reports it
        self._acks: dict[int, int] = {}
        self._sticks = (0, 0, 0, 0)      # MANUAL_CONTROL x, y, z, r
        self._sticks_due_us = 0

    # --- telemetry ---------------------------------------------------------------------
    def on_message(self, msg: mavlink.MAVLink_message) -> None:
        t = msg.get_type()
        self.last[t] = msg
        if t == "HEARTBEAT" and msg.get_srcComponent() == hil.FC_COMPONENT_ID:
            self.heartbeats += 1
            self.last_heartbeat_s = self._bench.time_s
            self.custom_mode = msg.custom_mode
            try:
                mode = Mode(msg.custom_mode)
            except ValueError:
                mode = None
            if mode != self.mode and mode is not None:
                self.mode_changes.append((self._bench.time_s, mode))
            self.mode = mode
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.autopilot = msg.autopilot
            self.target_system = msg.get_srcSystem()  # PX4 SITL's instance N is system N + 1
        elif t == "COMMAND_ACK":
            self._acks[msg.command] = msg.result
        elif t == "STATUSTEXT":
            text = msg.text.rstrip("\x00") if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            self.status_texts.append(text)
            self._bench.event("statustext", text=text)
        elif t == "ATTITUDE":
            self.attitude = Attitude(msg.time_boot_ms / 1000.0, msg.roll, msg.pitch, msg.yaw)
        elif t == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif t == "NAMED_VALUE_FLOAT":
            name = msg.name if isinstance(msg.name, str) else msg.name.decode(errors="replace")
            self.named_values.setdefault(name.rstrip("\x00"), []).append((self._bench.time_s, msg.value))
        elif t == "PARAM_VALUE":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            self.params[name.rstrip("\x00")] = param_value(msg, self.autopilot)
            self.param_types[name.rstrip("\x00")] = msg.param_type

    def on_period(self, t_us: int) -> None:
        """Called by the bench at each period start: keep the sticks alive."""
        if t_us >= self._sticks_due_us:
            self._sticks_due_us = t_us + STICK_PERIOD_US
            x, y, z, r = self._sticks
            self._bench.queue(mavlink.MAVLink_manual_control_message(self.target_system, x, y, z, r, 0))

    # --- commands ------------------------------------------------------------------------
    def on_frames(self, frames: list) -> None:
        for f in frames:
            self.on_message(f.msg)

    def try_command(self, command: int, *params: float, timeout_s: float = 1.0) -> int:
        """Send COMMAND_LONG, wait for its ack in sim time, return the MAV_RESULT."""
        p = list(params) + [0.0] * (7 - len(params))
        self._acks.pop(command, None)
        self._bench.queue(mavlink.MAVLink_command_long_message(self.target_system, hil.FC_COMPONENT_ID, command, 0, *p))
        self._bench.event("command", command=command, params=p)
        self._bench.run_until(lambda: command in self._acks, timeout_s, f"COMMAND_ACK for command {command}")
        return self._acks[command]

    def arm(self) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def disarm(self) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)

    def set_sticks(self, roll: float = 0.0, pitch: float = 0.0, throttle: float = 0.0, yaw: float = 0.0) -> None:
        """Sticks in -1..1 (throttle 0..1), sent as MANUAL_CONTROL from the next period on."""
        self._sticks = sticks_to_manual_control(roll, pitch, throttle, yaw)
        self._sticks_due_us = 0  # now

    # --- parameters ------------------------------------------------------------------------
    def get_param(self, name: str, timeout_s: float = PARAM_TIMEOUT_S) -> float:
        self.params.pop(name, None)
        self._ask(mavlink.MAVLink_param_request_read_message(self.target_system, hil.FC_COMPONENT_ID, name.encode(),
                                                             -1), name, timeout_s, f"PARAM_VALUE {name}")
        return self.params[name]

    def _ask(self, msg: mavlink.MAVLink_message, name: str, timeout_s: float, what: str) -> None:
        """Send msg, and again every PARAM_RETRY_S of sim time, until PARAM_VALUE `name` comes back,
        as the parameter protocol has a ground station do: a busy autopilot can miss a request
        (PX4 beside two busy loops did). TimeoutError after timeout_s of sim time."""
        t0 = self._bench.time_s
        while True:
            self._bench.queue(msg)
            left = timeout_s - (self._bench.time_s - t0)
            try:
                self._bench.run_until(lambda: name in self.params, min(PARAM_RETRY_S, left), what)
                return
            except TimeoutError:
                if left <= PARAM_RETRY_S:
                    raise TimeoutError(f"{what}: not reached within {timeout_s:g} s of sim time") from None

    def set_param(self, name: str, value: float, timeout_s: float = PARAM_TIMEOUT_S) -> None:
        """PARAM_SET, echoed. To PX4 an integer parameter goes bytewise in its own type (read first)."""
        if self.autopilot == mavlink.MAV_AUTOPILOT_PX4 and name not in self.param_types:
            self.get_param(name, timeout_s)
        ptype = self.param_types.get(name, mavlink.MAV_PARAM_TYPE_REAL32)
        wire = float(value)
        if self.autopilot == mavlink.MAV_AUTOPILOT_PX4 and ptype in _BYTEWISE:
            if value != int(value):
                raise VehicleCommandError(f"PARAM_SET {name}={value}: an integer parameter")
            raw = struct.pack(_BYTEWISE[ptype], int(value)).ljust(4, b"\0")
            wire = struct.unpack("<f", raw)[0]
        self.params.pop(name, None)
        self._ask(mavlink.MAVLink_param_set_message(self.target_system, hil.FC_COMPONENT_ID, name.encode(), wire,
                                                    ptype), name, timeout_s, f"PARAM_VALUE echo of {name}")
        if not math.isclose(self.params[name], value, rel_tol=1e-6, abs_tol=1e-9):
            raise VehicleCommandError(f"PARAM_SET {name}={value}: FC reports {self.params[name]}")

    def list_params(self, timeout_s: float = PARAM_TIMEOUT_S) -> dict[str, float]:
        self.params.clear()
        self._bench.queue(mavlink.MAVLink_param_request_list_message(self.target_system, hil.FC_COMPONENT_ID))
        self._bench.run_for(0.0025)
        self._bench.run_until(lambda: len(self.params) > 0, timeout_s, "PARAM_VALUE list")
        return dict(self.params)
