"""MAVLink 2 HIL protocol over any Link, with pymavlink's generated codec.

One `MavlinkEndpoint` per link owns one `MAVLink` codec object (no mavutil globals) with
robust parsing on, so a corrupted byte costs one frame, not the whole read. The channel map
of HIL_ACTUATOR_CONTROLS and the lockstep contract are in docs/wire.md.
"""
from __future__ import annotations

import enum
import struct
from dataclasses import dataclass
from time import perf_counter
from typing import Callable, Iterable

from pymavlink.dialects.v20 import common as mavlink

from .link import Link
from .signing import SigningConfig, rejected_counts, sim_signing_timestamp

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
    last_rx: str = "nothing yet"
    # wall time spent, for benchmarks: packing, writing, waiting + reading, parsing
    pack_s: float = 0.0
    write_s: float = 0.0
    read_s: float = 0.0
    parse_s: float = 0.0


@dataclass
class RxFrame:
    """A received message and its exact wire bytes."""
    msg: mavlink.MAVLink_message
    raw: bytes


class MavlinkEndpoint:
    """Encode, send, receive and decode MAVLink 2 on one link.

    `tap(direction, data)`, if set, sees every write ("tx") and every frame parsed ("rx",
    bad data included), for recording.
    """

    def __init__(self, link: Link, system_id: int, component_id: int,
                 tap: Callable[[str, bytes], None] | None = None, signing: SigningConfig | None = None) -> None:
        self.link = link
        self.tap = tap
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.signing = signing
        if signing is not None:
            signing.apply(self.mav)
        self._framer = StreamFramer(self.mav)
        self.stats = LinkStats()
        self.bad: list[bytes] = []  # the first 100 bad frames, for error messages

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        return msg.pack(self.mav)

    def send(self, msgs: Iterable[mavlink.MAVLink_message]) -> bytes:
        """Pack and write messages in one write; return the bytes as sent."""
        st = self.stats
        t0 = perf_counter()
        frames = [m.pack(self.mav) for m in msgs]
        data = b"".join(frames)
        st.pack_s += perf_counter() - t0
        self._write(data, len(frames))
        return data

    def sync_signing_clock(self, time_us: int) -> None:
        """Lockstep signing: timestamps follow HIL time, not the count of frames so far, so what
        was sent before the clock started (wall-timed announcements) leaves no trace."""
        if self.signing is not None and not self.signing.wall_clock:
            s = self.mav.signing
            s.timestamp = max(s.timestamp, sim_signing_timestamp(time_us))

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

    def receive(self, timeout_s: float | None) -> list[RxFrame]:
        """Frames that arrive within timeout_s; bad frames are counted and kept in `bad`."""
        st = self.stats
        t0 = perf_counter()
        data = self.link.read(timeout_s)
        t1 = perf_counter()
        st.read_s += t1 - t0
        if not data:
            return []
        st.bytes_rx += len(data)
        out: list[RxFrame] = []
        parsed = self._framer.feed(data)
        st.parse_s += perf_counter() - t1
        tap = self.tap
        if self.signing is not None:
            st.unsigned_rejected, st.badsig_rejected = rejected_counts(self.mav)
        for msg in parsed:
            raw = bytes(msg.get_msgbuf())
            if tap is not None:  # per frame: how a stream splits into reads is timing, not data
                tap("rx", raw)
            if msg.get_type() == "BAD_DATA":  # the framer's: resynchronised bytes, unknown ids
                self.stats.bad_frames += 1
                self.stats.bad_bytes += len(raw)
                if len(self.bad) < 100:
                    self.bad.append(raw)
                continue
            out.append(RxFrame(msg, raw))
        if out:
            self.stats.frames_rx += len(out)
            last = out[-1].msg
            self.stats.last_rx = f"{last.get_type()} {_brief(last)}"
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


class StreamFramer:
    """MAVLink framing that resynchronises byte by byte; decoding stays pymavlink's.

    pymavlink's robust parser drops a frame that fails its CRC whole, at the length its
    (perhaps corrupted) header claims, and with it the good frames in that span; with 1 %
    of bytes corrupted that loses about 2 % of the intact frames. A receiver should move on
    by one byte and look again, so the framing is done here: find a start byte, take the
    length from the header, let `MAVLink.decode` check CRC and signature, and on failure
    count one byte as bad and look again from the next. Written by hand because pymavlink
    has no such mode."""

    def __init__(self, mav: mavlink.MAVLink) -> None:
        self.mav = mav
        self.buf = bytearray()

    def feed(self, data: bytes) -> list[mavlink.MAVLink_message]:
        buf = self.buf
        buf += data
        out: list[mavlink.MAVLink_message] = []
        i, bad_from, n = 0, -1, len(buf)
        decode = self.mav.decode
        while i < n:
            c = buf[i]
            if c == 0xFD:
                if n - i < 10:
                    break
                size = 12 + buf[i + 1] + (13 if buf[i + 2] & 0x01 else 0)
            elif c == 0xFE:
                if n - i < 6:
                    break
                size = 8 + buf[i + 1]
            else:
                if bad_from < 0:
                    bad_from = i
                i += 1
                continue
            if n - i < size:
                break  # the rest of this frame has not come yet
            try:
                msg = decode(buf[i:i + size])
            except (mavlink.MAVError, struct.error, ValueError, IndexError, TypeError):
                msg = None
            if msg is None or isinstance(msg, mavlink.MAVLink_unknown):
                # no CRC to trust: an unknown id has no CRC extra, and on these links it is a
                # corrupted id far more often than a real message; a start byte inside data
                if bad_from < 0:
                    bad_from = i
                i += 1
                continue
            if bad_from >= 0:
                out.append(_bad_data(bytes(buf[bad_from:i])))
                bad_from = -1
            out.append(msg)
            i += size
        if bad_from >= 0:
            out.append(_bad_data(bytes(buf[bad_from:i])))
        del buf[:i]
        if len(buf) > 4096:  # a start byte whose frame never completes: give it up
            out.append(_bad_data(bytes(buf[:1])))
            del buf[:1]
        return out


def _bad_data(raw: bytes) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_bad_data(bytearray(raw), "resynchronised past a bad frame")


def _brief(msg: mavlink.MAVLink_message) -> str:
    for key in ("time_usec", "time_boot_ms", "custom_mode", "command"):
        if hasattr(msg, key):
            return f"{key}={getattr(msg, key)}"
    return ""


# --- message builders (sim side) -----------------------------------------------------------
def heartbeat(mav_type: int, autopilot: int, base_mode: int, custom_mode: int, state: int) -> mavlink.MAVLink_heartbeat_message:
    return mavlink.MAVLink_heartbeat_message(mav_type, autopilot, base_mode, custom_mode, state, 3)


def hil_sensor(time_us: int, accel: tuple[float, float, float], gyro: tuple[float, float, float],
               mag: tuple[float, float, float], abs_pressure_hpa: float, pressure_alt_m: float,
               temperature_c: float, fields_updated: int = FIELDS_ALL_SIM) -> mavlink.MAVLink_hil_sensor_message:
    return mavlink.MAVLink_hil_sensor_message(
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
def hil_actuator_controls(time_us: int, controls: list[float], mode: int, lockstep: bool) -> mavlink.MAVLink_hil_actuator_controls_message:
    padded = list(controls) + [0.0] * (16 - len(controls))
    return mavlink.MAVLink_hil_actuator_controls_message(time_us, padded, mode, FLAG_LOCKSTEP if lockstep else 0)
