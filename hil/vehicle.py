"""The vehicle handle a plan drives, as a pilot or ground station would: commands and telemetry.

Commands go to the FC as MAVLink COMMAND_LONG on the bench's link, queued to the start of the
next control period, so in lockstep a command lands on a known cycle and runs are repeatable.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.mavlink_hil import Mode

if TYPE_CHECKING:
    from .bench import Bench


class VehicleCommandError(RuntimeError):
    """The FC refused or did not acknowledge a command."""


_RESULTS = {v: k for k, v in vars(mavlink).items() if k.startswith("MAV_RESULT_") and isinstance(v, int)}


class Vehicle:
    def __init__(self, bench: "Bench") -> None:
        self._bench = bench
        self.mode: Mode | None = None
        self.armed = False
        self.heartbeats = 0
        self.status_texts: list[str] = []
        self._acks: dict[int, int] = {}

    def on_message(self, msg: mavlink.MAVLink_message) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT" and msg.get_srcComponent() == hil.FC_COMPONENT_ID:
            self.heartbeats += 1
            try:
                self.mode = Mode(msg.custom_mode)
            except ValueError:
                self.mode = None
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        elif t == "COMMAND_ACK":
            self._acks[msg.command] = msg.result
        elif t == "STATUSTEXT":
            text = msg.text.rstrip("\x00") if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            self.status_texts.append(text)
            self._bench.event("statustext", text=text)

    def command(self, command: int, *params: float, timeout_s: float = 1.0) -> None:
        """Send COMMAND_LONG and wait, in sim time, for an ACCEPTED ack."""
        p = list(params) + [0.0] * (7 - len(params))
        self._acks.pop(command, None)
        self._bench.queue(mavlink.MAVLink_command_long_message(hil.FC_SYSTEM_ID, hil.FC_COMPONENT_ID, command, 0, *p))
        self._bench.event("command", command=command, params=p)
        self._bench.run_until(lambda: command in self._acks, timeout_s, f"COMMAND_ACK for command {command}")
        result = self._acks[command]
        if result != mavlink.MAV_RESULT_ACCEPTED:
            last = f" ({self.status_texts[-1]})" if self.status_texts else ""
            raise VehicleCommandError(f"command {command} refused: {_RESULTS.get(result, result)}{last}")

    def set_mode(self, mode: Mode) -> None:
        self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(mode))

    def arm(self) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def disarm(self) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
