"""MAVLink 2 HIL protocol over any Link: the wire native (hil_core), payloads of the two hot
messages native, every other payload pymavlink's generated classes.

One `MavlinkEndpoint` per link owns one native codec (sequence numbers, signing, the
resynchronising framer), so a corrupted byte costs one frame, not the whole read. The channel
map of HIL_ACTUATOR_CONTROLS and the lockstep contract are in docs/wire.md.
"""
from __future__ import annotations

import math

import enum
import struct
from dataclasses import dataclass
from time import perf_counter
from typing import Callable, Iterable, Union

import hil_core
from pymavlink.dialects.v20 import ardupilotmega
from pymavlink.dialects.v20 import common as mavlink

from .link import Link, Wait
from .signing import SigningConfig, sim_signing_timestamp

# HIL_ACTUATOR_CONTROLS.controls[] channel map (docs/wire.md)
CH_THRUST = (0, 1)   # propeller throttle 0..1, left, right
CH_TILT = (2, 3)     # tilt servo -1..1 of the servo range, left, right
CH_WHEEL = (4, 5)    # wheel motor duty -1..1 of the driver voltage, left, right

FLAG_LOCKSTEP = 1    # HIL_ACTUATOR_CONTROLS.flags bit 0


class Mode(enum.IntEnum):
    """DoubleBee flight modes as HEARTBEAT.custom_mode and DO_SET_MODE param2 (docs/wire.md)."""
    IDLE = 0
    GROUND = 1
    DECOUPLED = 2
    TRANSITION = 3
    AERIAL = 4

    @property
    def do_set_mode(self) -> tuple[int, int]:
        """DO_SET_MODE's param2 (custom mode) and param3 (custom sub-mode)."""
        return int(self), 0


class CopterMode(enum.IntEnum):
    """ArduCopter's flight modes, as its HEARTBEAT.custom_mode and DO_SET_MODE's custom mode
    (ArduCopter/mode.h; `vehicle.custom_mode` is the raw value heard)."""
    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9

    @property
    def do_set_mode(self) -> tuple[int, int]:
        """DO_SET_MODE's param2 (custom mode) and param3 (custom sub-mode)."""
        return int(self), 0


class Px4Mode(enum.IntEnum):
    """PX4's flight modes as its HEARTBEAT.custom_mode carries them: the main mode in bits 16-23,
    the sub-mode (of AUTO) in bits 24-31 (PX4's px4_custom_mode.h); DO_SET_MODE takes them apart."""
    MANUAL = 1 << 16
    ALTCTL = 2 << 16
    POSCTL = 3 << 16
    AUTO_LOITER = 4 << 16 | 3 << 24
    AUTO_RTL = 4 << 16 | 5 << 24
    AUTO_LAND = 4 << 16 | 6 << 24
    ACRO = 5 << 16
    STABILIZED = 7 << 16

    @property
    def do_set_mode(self) -> tuple[int, int]:
        return (int(self) >> 16) & 0xFF, (int(self) >> 24) & 0xFF


# HIL_SENSOR.fields_updated: accel (0-2), gyro (3-5), mag (6-8), abs_pressure (9),
# pressure_alt (11), temperature (12). No airspeed sensor, so diff_pressure (10) is never set.
FIELDS_ACCEL = 0b111
FIELDS_GYRO = 0b111 << 3
FIELDS_MAG = 0b111 << 6
FIELD_ABS_PRESSURE = 1 << 9
FIELD_DIFF_PRESSURE = 1 << 10
FIELD_PRESSURE_ALT = 1 << 11
FIELD_TEMPERATURE = 1 << 12
FIELDS_ALL_SIM = FIELDS_ACCEL | FIELDS_GYRO | FIELDS_MAG | FIELD_ABS_PRESSURE | FIELD_PRESSURE_ALT | FIELD_TEMPERATURE
_FIELD_BITS = {"accel": FIELDS_ACCEL, "gyro": FIELDS_GYRO, "mag": FIELDS_MAG, "abs_pressure": FIELD_ABS_PRESSURE,
               "diff_pressure": FIELD_DIFF_PRESSURE, "pressure_alt": FIELD_PRESSURE_ALT,
               "temperature": FIELD_TEMPERATURE}


def fields_updated(fresh: Iterable[str]) -> int:
    """The set of fresh measurements, by name ("accel", "gyro", "mag", "abs_pressure",
    "diff_pressure", "pressure_alt", "temperature") -> HIL_SENSOR.fields_updated."""
    bits = 0
    for name in fresh:
        try:
            bits |= _FIELD_BITS[name]
        except KeyError:
            raise ValueError(f"fields_updated: unknown measurement {name!r} (one of {', '.join(_FIELD_BITS)})") from None
    return bits

SIM_SYSTEM_ID = 1          # the bench speaks as a component of the vehicle, like PX4's simulator
SIM_COMPONENT_ID = 51      # MAV_COMP_ID_USER27; anything that is not the autopilot (1)
FC_SYSTEM_ID = 1
FC_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER


@dataclass
class LinkStats:
    frames_rx: int = 0
    frames_tx: int = 0
    bytes_rx: int = 0
    bytes_tx: int = 0
    bad_frames: int = 0          # pieces of bad data (a run of bytes no good frame took), rejected signatures included
    bad_bytes: int = 0           # their bytes
    unsigned_rejected: int = 0   # with signing on: unsigned frames rejected
    badsig_rejected: int = 0     # with signing on: frames with a wrong signature (key or timestamp)
    last_msg: "Message | None" = None  # the last good frame's message, for error messages
    # wall time spent, for benchmarks: packing, writing, waiting + reading, parsing
    pack_s: float = 0.0
    write_s: float = 0.0
    read_s: float = 0.0
    parse_s: float = 0.0

    @property
    def last_rx(self) -> str:
        """The last good frame received, briefly (formatted when asked: not in the period)."""
        m = self.last_msg
        return "nothing yet" if m is None else f"{m.get_type()} {_brief(m)}"


Message = Union[mavlink.MAVLink_message, hil_core.HilSensor, hil_core.HilActuatorControls]
# packed and decoded natively; every other message's payload is pymavlink's
_NATIVE = (hil_core.HilSensor, hil_core.HilActuatorControls)
# ArduPilot's own messages (ESC_TELEMETRY_1_TO_4, ...), beyond common: decoded by its dialect
_ARDUPILOT_ONLY = {i: c for i, c in ardupilotmega.mavlink_map.items() if i not in mavlink.mavlink_map}
# every message id known: (CRC_EXTRA, full payload length), handed to the native framer
DIALECT: dict[int, tuple[int, int]] = {i: (c.crc_extra, c.unpacker.size)
                                       for i, c in {**mavlink.mavlink_map, **_ARDUPILOT_ONLY}.items()}


class _Decoder:
    """pymavlink's decode of a frame the native side checked: common's, or ArduPilot's for its own."""

    def __init__(self) -> None:
        self._common, self._ardupilot = mavlink.MAVLink(None), ardupilotmega.MAVLink(None)

    def __call__(self, frame: bytes) -> mavlink.MAVLink_message:
        msg_id = frame[7] | frame[8] << 8 | frame[9] << 16 if frame[0] == 0xFD else frame[5]
        return (self._ardupilot if msg_id in _ARDUPILOT_ONLY else self._common).decode(frame)


@dataclass
class RxFrame:
    """A received message and its exact wire bytes."""
    msg: Message
    raw: bytes


class MavlinkEndpoint:
    """Encode, send, receive and decode MAVLink 2 on one link.

    The wire is native (`hil_core.MavlinkCodec`, native/src/mavlink.rs): framing, sequence
    numbers, CRC, signing and its acceptance rules, and the resynchronising stream framer (a
    bad frame costs one byte of resync, not the good frames around it). HIL_SENSOR and
    HIL_ACTUATOR_CONTROLS are native messages; any other message's payload is packed by
    pymavlink and, on receipt, decoded by pymavlink once the native side has checked its CRC
    and signature.

    `tap(direction, data)`, if set, sees every write ("tx") and every frame parsed ("rx",
    bad data included), for recording. `link` may be replaced (a wrapper) at any time.
    """

    def __init__(self, link: Link, system_id: int, component_id: int,
                 tap: Callable[[str, bytes], None] | None = None, signing: SigningConfig | None = None) -> None:
        self.link = link
        self.tap = tap
        self.system_id = system_id
        self.component_id = component_id
        # pymavlink objects for payloads only: never framing or signing (so signing stays off)
        self._payload_packer = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.codec = hil_core.MavlinkCodec(system_id, component_id, DIALECT, _Decoder(),
                                           name=getattr(link, "url", repr(link)))
        self.signing = signing
        if signing is not None:
            signing.apply(self.codec)
        self.stats = LinkStats()
        self.bad: list[bytes] = []  # the first 100 bad frames, for error messages

    def _item(self, msg: Message) -> Message | tuple[int, bytes]:
        """What the native encoder takes: a native message, or a pymavlink one's payload bytes."""
        if isinstance(msg, _NATIVE):
            return msg
        try:
            msg.pack(self._payload_packer)  # unsigned, seq 0: only its payload is used
        except (struct.error, TypeError, ValueError) as exc:
            raise ValueError(f"link {self.codec.name}: {msg.get_type()} ({msg.get_msgId()}): "
                             f"cannot pack it: {exc}") from exc
        return msg.get_msgId(), msg.get_payload()

    def pack(self, msg: Message) -> bytes:
        """One frame, as `send` would write it (it takes a sequence number and a signing timestamp)."""
        return self.codec.encode([self._item(msg)])

    def send(self, msgs: Iterable[Message]) -> bytes:
        """Pack and write messages in one write; return the bytes as sent."""
        st = self.stats
        t0 = perf_counter()
        items = [self._item(m) for m in msgs]
        data = self.codec.encode(items)
        st.pack_s += perf_counter() - t0
        self._write(data, len(items))
        return data

    def sync_signing_clock(self, time_us: int) -> None:
        """Lockstep signing: timestamps follow HIL time, not the count of frames so far, so what
        was sent before the clock started (wall-timed announcements) leaves no trace."""
        if self.signing is not None and not self.signing.wall_clock:
            self.codec.advance_signing_clock(sim_signing_timestamp(time_us))

    def send_raw(self, data: bytes, frames: int) -> None:
        """Write frames another codec packed (MAVSDK's, relayed by the bench), as they are."""
        self._write(data, frames)

    def _write(self, data: bytes, frames: int) -> None:
        st = self.stats
        t1 = perf_counter()
        self.link.write(data)
        st.write_s += perf_counter() - t1
        if self.tap is not None:
            self.tap("tx", data)
        st.frames_tx += frames
        st.bytes_tx += len(data)

    def receive(self, timeout_s: float | None, wait: Wait = hil_core.wait_readable) -> list[RxFrame]:
        """Frames that arrive within timeout_s, waited for by `wait` (Link.read); bad frames are
        counted and kept in `bad`."""
        st = self.stats
        t0 = perf_counter()
        data = self.link.read(timeout_s, wait)
        t1 = perf_counter()
        st.read_s += t1 - t0
        if not data:
            return []
        st.bytes_rx += len(data)
        out: list[RxFrame] = []
        parsed = self.codec.feed(data)
        st.parse_s += perf_counter() - t1
        tap = self.tap
        if self.signing is not None:
            st.unsigned_rejected, st.badsig_rejected = self.codec.unsigned_rejected, self.codec.badsig_rejected
        for raw, msg in parsed:
            if tap is not None:  # per frame: how a stream splits into reads is timing, not data
                tap("rx", raw)
            if msg is None:  # resynchronised bytes, bad CRC, unknown id, rejected signature
                st.bad_frames += 1
                st.bad_bytes += len(raw)
                if len(self.bad) < 100:
                    self.bad.append(raw)
                continue
            out.append(RxFrame(msg, raw))
        if out:
            st.frames_rx += len(out)
            st.last_msg = out[-1].msg
        return out

    def drain(self) -> list[RxFrame]:
        """Everything readable now, without waiting (a UDP link yields one datagram per read)."""
        out: list[RxFrame] = []
        while True:
            before = self.stats.bytes_rx
            frames = self.receive(0.0)
            if self.stats.bytes_rx == before:
                return out
            out.extend(frames)


def _brief(msg: Message) -> str:
    for key in ("time_usec", "time_boot_ms", "custom_mode", "command"):
        if hasattr(msg, key):
            return f"{key}={getattr(msg, key)}"
    return ""


# --- message builders (sim side) -----------------------------------------------------------
def heartbeat(mav_type: int, autopilot: int, base_mode: int, custom_mode: int, state: int) -> mavlink.MAVLink_heartbeat_message:
    return mavlink.MAVLink_heartbeat_message(mav_type, autopilot, base_mode, custom_mode, state, 3)


def hil_sensor(time_us: int, accel: tuple[float, float, float], gyro: tuple[float, float, float],
               mag: tuple[float, float, float], abs_pressure_hpa: float, pressure_alt_m: float,
               temperature_c: float, fields_updated: int = FIELDS_ALL_SIM) -> hil_core.HilSensor:
    return hil_core.HilSensor(
        time_us, accel[0], accel[1], accel[2], gyro[0], gyro[1], gyro[2], mag[0], mag[1], mag[2],
        abs_pressure_hpa, 0.0, pressure_alt_m, temperature_c, fields_updated, 0)


def distance_sensor(time_us: int, range_m: float | None, min_m: float, max_m: float) -> mavlink.MAVLink_distance_sensor_message:
    """Downward laser. No return is sent as max+1 cm with signal_quality 1 (invalid), per MAVLink."""
    min_cm, max_cm = round(min_m * 100), round(max_m * 100)
    if range_m is None:
        current, quality = max_cm + 1, 1
    else:
        current, quality = round(range_m * 100), 100
    return mavlink.MAVLink_distance_sensor_message(
        time_us // 1000, min_cm, max_cm, current, mavlink.MAV_DISTANCE_SENSOR_LASER, 0,
        mavlink.MAV_SENSOR_ROTATION_PITCH_270, 0, 0, 0, [0.0, 0.0, 0.0, 0.0], quality)


def wheel_distance(time_us: int, distances_m: tuple[float, float]) -> mavlink.MAVLink_wheel_distance_message:
    return mavlink.MAVLink_wheel_distance_message(time_us, 2, list(distances_m) + [0.0] * 14)


def hil_gps(time_us: int, lat_deg: float, lon_deg: float, alt_m: float, vel_ned_m_s: tuple[float, float, float],
            eph_m: float, epv_m: float, satellites: int, fix_type: int = 3) -> mavlink.MAVLink_hil_gps_message:
    """A GPS fix as PX4's simulator takes it: degE7, mm, cm, cm/s; course over ground in cdeg."""
    vn, ve, vd = vel_ned_m_s
    speed = math.hypot(vn, ve)
    cog = round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100) % 36000 if speed > 0.05 else 65535
    return mavlink.MAVLink_hil_gps_message(time_us, fix_type, round(lat_deg * 1e7), round(lon_deg * 1e7),
                                           round(alt_m * 1000), round(eph_m * 100), round(epv_m * 100),
                                           round(speed * 100), round(vn * 100), round(ve * 100), round(vd * 100),
                                           cog, satellites)


def hil_state_quaternion(time_us: int, quat_ned_frd: tuple[float, float, float, float],
                         rates_frd_rad_s: tuple[float, float, float], lat_deg: float, lon_deg: float, alt_m: float,
                         vel_ned_m_s: tuple[float, float, float], accel_frd_m_s2: tuple[float, float, float],
                         airspeed_m_s: float) -> mavlink.MAVLink_hil_state_quaternion_message:
    """The true state, as a simulator sends it to a firmware that asks (PX4 logs it as ground
    truth): attitude body FRD -> NED, degE7, mm, cm/s, mG."""
    cms = [max(-32767, min(32767, round(v * 100))) for v in vel_ned_m_s]
    mg = [max(-32767, min(32767, round(a / 9.80665 * 1000))) for a in accel_frd_m_s2]
    air = max(0, min(65535, round(airspeed_m_s * 100)))
    return mavlink.MAVLink_hil_state_quaternion_message(
        time_us, list(quat_ned_frd), *rates_frd_rad_s, round(lat_deg * 1e7), round(lon_deg * 1e7), round(alt_m * 1000),
        *cms, air, air, *mg)


def battery_status(cells: int, voltage_v: float, current_a: float, consumed_mah: float, energy_wh: float,
                   soc: float, battery_id: int = 0) -> mavlink.MAVLink_battery_status_message:
    """The pack as a power module reports it: consumed mAh and hJ, remaining %."""
    return battery_status_counts(cells, voltage_v, current_a, round(consumed_mah), round(energy_wh * 36),
                                 max(0, min(100, round(soc * 100))), battery_id)


def battery_status_counts(cells: int, voltage_v: float, current_a: float, consumed_mah: int, energy_hj: int,
                          remaining_pct: int, battery_id: int = 0) -> mavlink.MAVLink_battery_status_message:
    """BATTERY_STATUS from values already in its units (-1: unknown): per-cell voltages (mV; the
    pack's voltage shared evenly), current in cA. UINT16_MAX marks cells not there."""
    cell_mv = min(65534, round(voltage_v / cells * 1000))
    volts = [cell_mv] * min(cells, 10) + [65535] * (10 - min(cells, 10))
    return mavlink.MAVLink_battery_status_message(
        battery_id, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, volts,
        round(current_a * 100), consumed_mah, energy_hj, remaining_pct)


def battery_voltage_v(msg: mavlink.MAVLink_battery_status_message) -> float:
    """The pack voltage of a BATTERY_STATUS: the sum of the cells it reports."""
    return sum(v for v in msg.voltages if v != 65535) / 1000.0


# --- message builders (FC side) ------------------------------------------------------------
def hil_actuator_controls(time_us: int, controls: list[float], mode: int, lockstep: bool) -> hil_core.HilActuatorControls:
    padded = list(controls[:16]) + [0.0] * (16 - len(controls))
    return hil_core.HilActuatorControls(time_us, padded, mode, FLAG_LOCKSTEP if lockstep else 0)
