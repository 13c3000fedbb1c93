"""Decoded, typed recording channels from what crosses the ground-station link.

The raw frames are recorded byte-exact anyway; this turns the few messages a person plots
into typed rows: the FC's mode, arming and attitude estimate (/fc/state, one row per
ATTITUDE), its set-points (/fc/setpoints, from ATTITUDE_TARGET), the pilot's sticks as sent
(/pilot/sticks, from MANUAL_CONTROL) and STATUSTEXT as log lines (/hil/log). It reads only
the wire, so it works the same for the emulated FC, a real one, and any ground-station client.
"""
from __future__ import annotations

import math
from typing import Any, Iterable

from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil

# MAV_SEVERITY -> foxglove.Log level
_LEVELS = {0: "FATAL", 1: "FATAL", 2: "FATAL", 3: "ERROR", 4: "WARNING", 5: "INFO", 6: "INFO", 7: "DEBUG"}


def theta_from_euler(roll_rad: float, pitch_rad: float) -> float:
    """The paper's pitch (docs/frames.md) from aviation roll and pitch (FRD -> NED, ZYX):
    the down vector in the body is (-sin p, sin r cos p, cos r cos p), theta = atan2(d_x, d_z)."""
    return math.atan2(-math.sin(pitch_rad), math.cos(roll_rad) * math.cos(pitch_rad))


def euler_from_quat_wxyz(q: Iterable[float]) -> tuple[float, float, float]:
    """Aviation roll, pitch, yaw (ZYX) of a FRD -> NED quaternion."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


class TelemetryDecoder:
    """Keeps the FC's latest mode, arming and TRANS_C; yields rows (key, fields) to record."""

    def __init__(self) -> None:
        self.mode = math.nan
        self.armed = math.nan
        self.trans_c = math.nan
        self._out_parser = mavlink.MAVLink(None)
        self._out_parser.robust_parsing = True

    def from_fc(self, msgs: Iterable[mavlink.MAVLink_message], t_s: float) -> list[tuple[str, Any]]:
        rows: list[tuple[str, Any]] = []
        for m in msgs:
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.get_srcComponent() == hil.FC_COMPONENT_ID:
                self.mode = float(m.custom_mode)
                self.armed = 1.0 if m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED else 0.0
            elif kind == "NAMED_VALUE_FLOAT" and _text(m.name) == "TRANS_C":
                self.trans_c = float(m.value)
            elif kind == "ATTITUDE":
                rows.append(("fc_state", {"time_s": t_s, "mode": self.mode, "armed": self.armed,
                                          "roll_rad": m.roll, "pitch_rad": m.pitch, "yaw_rad": m.yaw,
                                          "theta_rad": theta_from_euler(m.roll, m.pitch), "trans_c": self.trans_c}))
            elif kind == "ATTITUDE_TARGET":
                roll, pitch, yaw = euler_from_quat_wxyz(m.q)
                rows.append(("setpoints", {"time_s": t_s, "roll_rad": roll, "theta_rad": theta_from_euler(roll, pitch),
                                           "yaw_rad": yaw, "thrust": m.thrust}))
            elif kind == "STATUSTEXT":
                rows.append(("log", (_LEVELS.get(m.severity, "INFO"), _text(m.text), "fc")))
        return rows

    def from_gcs(self, msgs: Iterable[mavlink.MAVLink_message], t_s: float) -> list[tuple[str, Any]]:
        return [("sticks", {"time_s": t_s, "roll": m.y / 1000.0, "pitch": m.x / 1000.0, "throttle": m.z / 1000.0,
                            "yaw": m.r / 1000.0})
                for m in msgs if m.get_type() == "MANUAL_CONTROL"]

    def from_gcs_bytes(self, data: bytes, t_s: float) -> list[tuple[str, Any]]:
        """The same, for frames another client packed (MAVSDK)."""
        return self.from_gcs([m for m in (self._out_parser.parse_buffer(data) or ()) if m.get_type() != "BAD_DATA"], t_s)


def _text(raw: str | bytes) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return raw.split("\x00", 1)[0]
