"""Emulated CAN actuator nodes: the tilt servos and the wheel drivers as DroneCAN nodes.

Each node has its own node id and transfer ids, publishes NodeStatus (1 Hz) and its status
(actuator.Status for a servo, esc.Status for a wheel driver, at STATUS_HZ) with values from
the sim, and takes its command from the bus: the servo from ArrayCommand (its actuator id),
the wheel driver from RawCommand (its index). The sim applies these, not the HIL channels.

Lockstep rule (docs/can.md): the FC sends its cycle's ArrayCommand (when due) and then its
RawCommand before HIL_ACTUATOR_CONTROLS; after that reply the bench reads the bus up to and
including the next RawCommand, which is this cycle's. The hub keeps the FC's frames in order.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import can

from bridges.can import dronecan_codec as dc

from .physics import DoubleBeePhysics

STATUS_HZ = 10.0


@dataclass
class NodeSpec:
    name: str
    node_id: int
    kind: str        # "servo" or "esc"
    index: int       # actuator id or esc index; 0 = left, 1 = right


DEFAULT_NODES = (NodeSpec("tilt_left", 11, "servo", 0), NodeSpec("tilt_right", 12, "servo", 1),
                 NodeSpec("wheel_left", 13, "esc", 0), NodeSpec("wheel_right", 14, "esc", 1))


class CanTimeout(RuntimeError):
    """The FC's CAN command for a cycle did not arrive."""


@dataclass
class _Node:
    spec: NodeSpec
    codec: dc.DroneCanCodec
    silent: bool = False
    next_status_us: int = 0
    next_node_status_us: int = 0


class ActuatorNodes:
    def __init__(self, physics: DoubleBeePhysics, bus: can.BusABC, fc_node_id: int = 10,
                 nodes: tuple[NodeSpec, ...] = DEFAULT_NODES, timeout_s: float = 2.0) -> None:
        self.physics = physics
        self.bus = bus
        self.fc_node_id = fc_node_id
        self.timeout_s = timeout_s
        self.nodes = [_Node(n, dc.DroneCanCodec(n.node_id)) for n in nodes]
        self.rx = dc.DroneCanCodec(0)          # decoding side, shared by all emulated nodes
        self.tilt_units = [0.0, 0.0]           # last ArrayCommand per servo, -1..1
        self.wheel_duty = [0.0, 0.0]           # last RawCommand per wheel driver, -1..1
        self.frames_rx: list[can.Message] = []  # for the recorder, taken by the bench
        self.frames_tx: list[can.Message] = []
        self._tilt_range = physics.params.servo.range_rad
        self._volt = physics.params.wheel_motor.voltage_max_v
        self.last_rx = "nothing yet"

    def silence(self, name: str) -> None:
        """The node stops talking and stops acting on commands (a pulled connector)."""
        for n in self.nodes:
            if n.spec.name == name:
                n.silent = True
                return
        raise KeyError(f"no CAN node {name!r}; nodes: {[n.spec.name for n in self.nodes]}")

    def _live(self, kind: str, index: int) -> bool:
        return any(n.spec.kind == kind and n.spec.index == index and not n.silent for n in self.nodes)

    # --- node -> bus ---------------------------------------------------------------------------
    def publish(self, t_us: int) -> None:
        """Send what each live node has due at this period start."""
        gt = None
        for n in self.nodes:
            if n.silent:
                continue
            payloads = []
            if t_us >= n.next_node_status_us:
                n.next_node_status_us = t_us + 1_000_000
                payloads.append(dc.node_status(t_us // 1_000_000))
            if t_us >= n.next_status_us:
                n.next_status_us = t_us + round(1e6 / STATUS_HZ)
                gt = gt or self.physics.ground_truth()
                payloads.append(self._status(n.spec, gt))
            for p in payloads:
                for frame in n.codec.encode(p):
                    self.bus.send(frame)
                    self.frames_tx.append(frame)

    def _status(self, spec: NodeSpec, gt) -> object:
        i = spec.index
        if spec.kind == "servo":
            s = dc.uavcan.equipment.actuator.Status()
            s.actuator_id = i
            s.position = gt.tilt_rad[i]
            s.force = 0.0
            s.speed = 0.0
            s.power_rating_pct = min(100, round(100 * abs(self.tilt_units[i])))
            return s
        s = dc.uavcan.equipment.esc.Status()
        s.esc_index = i
        s.rpm = round(gt.wheel_speed_rad_s[i] * 60 / (2 * math.pi) * self.physics.params.wheel_motor.gear_ratio)
        wm = self.physics.params.wheel_motor
        s.current = abs(gt.wheel_torque_nm[i]) / (wm.kt_nm_per_a * wm.gear_ratio)
        s.voltage = self._volt
        s.temperature = 298.15
        s.error_count = 0
        s.power_rating_pct = min(100, round(100 * abs(self.wheel_duty[i])))
        return s

    # --- bus -> nodes ------------------------------------------------------------------------
    def take_commands(self, t_us: int) -> None:
        """Read the FC's commands of this cycle (up to its RawCommand); raise CanTimeout."""
        deadline = time.monotonic() + self.timeout_s
        while True:
            msg = self.bus.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                raise CanTimeout(f"CAN: no esc.RawCommand from FC node {self.fc_node_id} for time_usec={t_us} "
                                 f"within {self.timeout_s} s on {self.bus.channel_info}; last CAN transfer: {self.last_rx}")
            self.frames_rx.append(msg)
            r = self.rx.feed(msg)
            if r is None or r.source_node_id != self.fc_node_id:
                continue
            self.last_rx = f"type {r.data_type_id} transfer {r.transfer_id}"
            if r.data_type_id == dc.DTID_ARRAY_COMMAND:
                for c in r.payload.commands:
                    if c.actuator_id in (0, 1) and self._live("servo", c.actuator_id):
                        self.tilt_units[c.actuator_id] = max(-1.0, min(1.0, c.command_value))
            elif r.data_type_id == dc.DTID_RAW_COMMAND:
                cmd = list(r.payload.cmd)
                for i in (0, 1):
                    if i < len(cmd) and self._live("esc", i):
                        self.wheel_duty[i] = max(-1.0, min(1.0, cmd[i] / 8191.0))
                    elif not self._live("esc", i):
                        self.wheel_duty[i] = 0.0  # a dead driver drives nothing
                return
