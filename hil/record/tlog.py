"""MAVLink telemetry logs (.tlog): write the GCS link as ground stations do, and turn a tlog's
pilot inputs and mode changes into a scenario.

A .tlog is a plain sequence of records: a big-endian u64 timestamp in microseconds, then
one MAVLink frame. QGroundControl and MAVProxy stamp the wall clock; the bench stamps sim
time, so a bench tlog replays on the sim's clock. The framing is read here by hand, from
the frame headers, because pymavlink's own tlog reader lives in mavutil, whose module state
library code does not use; the frames themselves are decoded by pymavlink's MAVLink codec.
"""
from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO, Iterator

from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.mavlink_hil import Mode

_TS = struct.Struct(">Q")
STICK_STEP = 0.02      # a new phase when a stick moves more than this (of its full range)
MIN_PHASE_S = 0.25     # shorter stick wiggles are merged into the phase before


class TlogWriter:
    """Appends frames to a .tlog, one record each (the bench's GCS link, both directions)."""

    def __init__(self, path: Path) -> None:
        self._f: BinaryIO = open(path, "wb")
        self._parser = {d: mavlink.MAVLink(None) for d in ("tx", "rx")}
        for p in self._parser.values():
            p.robust_parsing = True

    def write(self, direction: str, time_us: int, data: bytes) -> None:
        """data: one or more whole frames as they crossed the link."""
        for m in self._parser[direction].parse_buffer(data) or ():
            if m.get_type() != "BAD_DATA":
                self._f.write(_TS.pack(time_us) + bytes(m.get_msgbuf()))

    def close(self) -> None:
        self._f.close()


def read_tlog(path: Path | str) -> Iterator[tuple[int, mavlink.MAVLink_message]]:
    """(timestamp us, message) for every frame; a damaged record ends the read."""
    data = Path(path).read_bytes()
    codec = mavlink.MAVLink(None)
    codec.robust_parsing = True
    i = 0
    while i + 8 + 8 <= len(data):
        (ts,) = _TS.unpack_from(data, i)
        j = i + 8
        magic = data[j]
        if magic == 0xFD:
            n = 10 + data[j + 1] + 2 + (13 if data[j + 2] & 0x01 else 0)
        elif magic == 0xFE:
            n = 6 + data[j + 1] + 2
        else:
            return
        frame = data[j:j + n]
        if len(frame) < n:
            return
        for m in codec.parse_buffer(frame) or ():
            if m.get_type() != "BAD_DATA":
                yield ts, m
        i = j + n


def scenario_from_tlog(path: Path | str, name: str | None = None, start_pitch_deg: float = 0.0,
                       start_held: bool = False) -> dict:
    """A scenario (the YAML structure of hil/scenario/scenario.py) of what a log's ground station sent:
    mode requests (COMMAND_LONG DO_SET_MODE), arming and disarming (ARM_DISARM) and sticks
    (MANUAL_CONTROL, or RC_CHANNELS_OVERRIDE channels 1-4).

    A phase starts at each command and wherever a stick moves by more than STICK_STEP (shorter
    wiggles than MIN_PHASE_S merge into the phase before); its sticks are the values at its
    start. The log does not say how the robot stood: `start_pitch_deg` and `start_held` (a
    hand holds it until it is armed) do, and the time before the first input is the still
    hold of the scenario's start."""
    inputs: list[tuple[float, str, object]] = []
    for ts, m in read_tlog(path):
        t, kind = ts * 1e-6, m.get_type()
        if m.get_srcComponent() == hil.FC_COMPONENT_ID and m.get_srcSystem() == hil.FC_SYSTEM_ID:
            continue  # what the FC said; the pilot's side is what we want
        if kind == "MANUAL_CONTROL":
            inputs.append((t, "sticks", {"roll": m.y / 1000.0, "pitch": m.x / 1000.0, "throttle": m.z / 1000.0,
                                         "yaw": m.r / 1000.0}))
        elif kind == "RC_CHANNELS_OVERRIDE":
            ch = [m.chan1_raw, m.chan2_raw, m.chan3_raw, m.chan4_raw]
            if all(c not in (0, 65535) for c in ch):
                inputs.append((t, "sticks", {"roll": (ch[0] - 1500) / 500.0, "pitch": (ch[1] - 1500) / 500.0,
                                             "throttle": (ch[2] - 1000) / 1000.0, "yaw": (ch[3] - 1500) / 500.0}))
        elif kind == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_DO_SET_MODE:
            try:
                inputs.append((t, "mode", Mode(int(m.param2)).name))
            except ValueError:
                pass
        elif kind == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            inputs.append((t, "arm" if m.param1 > 0.5 else "disarm", None))
    if not inputs:
        raise ValueError(f"{path}: no pilot input (MANUAL_CONTROL, RC override, mode or arming command) in the log")
    t_end = max(ts * 1e-6 for ts, _ in read_tlog(path))
    t0 = inputs[0][0]
    phases: list[dict] = []
    sticks = {"roll": 0.0, "pitch": 0.0, "throttle": 0.0, "yaw": 0.0}
    open_: dict | None = None

    def close(t: float) -> None:
        if open_ is None:
            return
        dur = round(t - open_["t"], 4)
        if dur <= 0:
            return
        plain = not ({"mode", "arm", "disarm"} & set(open_))
        if phases and plain and dur < MIN_PHASE_S:
            phases[-1]["duration_s"] = round(phases[-1]["duration_s"] + dur, 4)
            return
        ph = {"name": f"p{len(phases) + 1}", "label": f"from t = {open_['t']:.3f} s of the log", "duration_s": dur,
              "sticks": {k: round(v, 3) for k, v in open_["sticks"].items()}}
        for k in ("mode", "arm", "disarm"):
            if k in open_:
                ph[k] = open_[k]
        phases.append(ph)

    for t, kind, value in inputs:
        if kind == "sticks":
            moved = any(abs(value[k] - sticks[k]) > STICK_STEP for k in sticks)  # type: ignore[index]
            sticks = dict(value)  # type: ignore[arg-type]
            if not moved and open_ is not None:
                continue
        if open_ is not None and abs(t - open_["t"]) < 1e-9:
            open_["sticks"] = dict(sticks)  # the same period: one phase
        else:
            close(t)
            open_ = {"t": t, "sticks": dict(sticks)}
        if kind == "mode":
            open_["mode"] = value
        elif kind == "arm":
            open_["arm"] = True
        elif kind == "disarm" and phases:
            phases[-1]["disarm"] = True  # a scenario disarms at the end of a phase
    close(t_end)
    return {"name": name or Path(path).stem, "description": f"pilot inputs and mode changes of {Path(path).name}",
            "start": {"pitch_deg": start_pitch_deg, "hold_s": round(t0, 4), "held": start_held}, "phases": phases}
