"""Emulated CAN actuator nodes: the tilt servos and the wheel drivers as DroneCAN nodes.

Each node has its own node id and transfer ids, publishes NodeStatus (1 Hz) and its status
(actuator.Status for a servo, esc.Status for a wheel driver, at [can] status_rate_hz) with values from
the sim, answers GetNodeInfo (name doublebee.<node>, uptime from sim time), and takes its
command from the bus: the servo from ArrayCommand (its actuator id),
the wheel driver from RawCommand (its index). The sim applies these, not the HIL channels.

Lockstep rule (docs/can.md): the FC sends its cycle's ArrayCommand (when due) and then its
RawCommand before HIL_ACTUATOR_CONTROLS; after that reply the bench reads the bus up to and
including the next RawCommand, which is this cycle's. The hub keeps the FC's frames in order.
What the nodes send at a period start is in the FC's socket before HIL_SENSOR is written: on
the bench's own hub (bridges/can/hub.py) a send returns once every client has it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import can

from bridges.can import dronecan_codec as dc
from bridges.can.bus import send_frames

from sim_server.plant import Plant

@dataclass
class NodeSpec:
    name: str
    node_id: int
    kind: str        # "servo" or "esc"
    index: int       # actuator id or esc index; 0 = left, 1 = right


def nodes_from_params(p) -> tuple[NodeSpec, ...]:
    """The four actuator nodes with the ids of the vehicle file's [can] table."""
    c = p.can
    return (NodeSpec("tilt_left", c.tilt_left_node, "servo", 0), NodeSpec("tilt_right", c.tilt_right_node, "servo", 1),
            NodeSpec("wheel_left", c.wheel_left_node, "esc", 0), NodeSpec("wheel_right", c.wheel_right_node, "esc", 1))


class CanTimeout(RuntimeError):
    """The FC's CAN command for a cycle did not arrive."""


@dataclass
class _Node:
    spec: NodeSpec
    codec: dc.DroneCanCodec
    silent: bool = False
    next_status_us: int = 0
    next_node_status_us: int = 0
    boot_us: int = 0              # when it last started: NodeStatus uptime counts from here
    down_until_us: int = -1       # restarting: neither talking nor acting until then
    error: bool = False           # a latched fault (a driver's over-current trip): reports it, drives nothing
    error_count: int = 0          # esc.Status error_count: errors since boot


class ActuatorNodes:
    """The emulated nodes; a node named in `real` is not emulated: the bench listens to the real
    node's actuator.Status instead and feeds its measured angle into the sim (servos)."""

    def __init__(self, plant: Plant, bus: can.BusABC, fc_node_id: int = 10,
                 nodes: tuple[NodeSpec, ...] | None = None, timeout_s: float = 2.0,
                 real: tuple[str, ...] = ()) -> None:
        params = plant.params
        nodes = nodes_from_params(params) if nodes is None else nodes
        self.status_period_us = round(1e6 / params.can.status_rate_hz)
        self.plant = plant
        self.bus = bus
        self._now_us = 0  # sim time of the latest period the nodes were told of
        self.bus_kwargs: dict = {}  # how the bench opened the bus (for tools that join it)
        self.fc_node_id = fc_node_id
        self.timeout_s = timeout_s
        unknown = set(real) - {n.name for n in nodes}
        if unknown:
            raise KeyError(f"real CAN nodes {sorted(unknown)} unknown; nodes: {[n.name for n in nodes]}")
        for n in nodes:
            if n.name in real and n.kind != "servo":
                raise ValueError(f"real CAN node {n.name}: real-actuator mode is implemented for servos only")
        self.real = {n.node_id: n for n in nodes if n.name in real}
        self.measured_tilt_rad: dict[int, float] = {}   # actuator id -> angle reported by a real node
        self.nodes = [_Node(n, dc.DroneCanCodec(n.node_id)) for n in nodes if n.name not in real]
        self.rx = dc.DroneCanCodec(0)          # decoding side, shared by all emulated nodes
        self.tilt_units = [0.0, 0.0]           # last ArrayCommand per servo, -1..1
        self.wheel_duty = [0.0, 0.0]           # last RawCommand per wheel driver, -1..1
        # every frame read and sent, as recorded (dc.frame_record), taken by the bench
        self.frames_rx: list[bytes] = []
        self.frames_tx: list[bytes] = []
        self._queued: list[can.Message] = []      # service responses, sent at the next period start
        self._tilt_range = params.servo.range_rad
        self._volt = params.wheel_motor.voltage_max_v
        self._cmd_timeout_us = round(params.can.command_timeout_s * 1e6)
        self._last_cmd_us = [0, 0]             # when each wheel driver last took a RawCommand
        self.bus_off_until_us = -1             # the nodes' side of the bus is off until then
        self.last_rx = "nothing yet"

    def stats(self, window_s: float, bitrate: float = 1_000_000.0) -> dict:
        """Bus statistics since the last call: frames/s, load %, lost and bad transfers, error frames."""
        rx = self.rx.stats
        tx_frames = sum(n.codec.stats.frames_tx for n in self.nodes)
        prev = getattr(self, "_prev", (0, 0, 0))
        d_rx, d_tx, d_bits = rx.frames_rx - prev[0], tx_frames - prev[1], rx.bits_rx - prev[2]
        self._prev = (rx.frames_rx, tx_frames, rx.bits_rx)
        # a node's own frames are on the bus too: count them at the FC's average frame size
        bits = d_bits + d_tx * dc.frame_bits(8)
        return {"frames_rx_per_s": d_rx / window_s, "frames_tx_per_s": d_tx / window_s,
                "bus_load_pct": 100.0 * bits / (bitrate * window_s), "lost_transfers": rx.lost_transfers,
                "bad_transfers": rx.bad_transfers, "error_frames": rx.error_frames,
                "silent_nodes": [n.spec.name for n in self.nodes if n.silent],
                "failed_nodes": [n.spec.name for n in self.nodes if n.error],
                "bus_off": self._now_us < self.bus_off_until_us}

    def _node(self, name: str) -> "_Node":
        for n in self.nodes:
            if n.spec.name == name:
                return n
        raise KeyError(f"no CAN node {name!r}; nodes: {[n.spec.name for n in self.nodes]}")

    def silence(self, name: str) -> None:
        """The node stops talking and stops acting on commands (a pulled connector)."""
        self._node(name).silent = True

    def fail(self, name: str) -> None:
        """The node trips (a wheel driver's over-current, a servo's stall): it keeps talking,
        reports health ERROR in NodeStatus and counts errors in its status, and drives nothing."""
        self._node(name).error = True

    def reset(self, name: str, t_us: int, down_s: float) -> None:
        """The node reboots: silent and inert for down_s, then back with its uptime from zero."""
        n = self._node(name)
        n.down_until_us = t_us + round(down_s * 1e6)
        n.boot_us = n.down_until_us
        n.next_node_status_us = n.next_status_us = n.down_until_us
        n.error, n.error_count = False, 0  # a reboot clears a latched fault and counts from zero
        self._now_us = t_us

    def bus_off(self, t_us: int, down_s: float) -> None:
        """The nodes' side of the bus goes bus-off (error counters past 255): for down_s they
        send nothing and hear nothing, then recover as error-active nodes. No reboot: their
        uptime runs on. A wheel driver keeps its last command for [can] command_timeout_s,
        then stops; a servo holds its angle."""
        self.bus_off_until_us = t_us + round(down_s * 1e6)
        self._now_us = t_us

    def _up(self, n: "_Node") -> bool:
        """Powered and booted."""
        return not n.silent and self._now_us >= n.down_until_us

    def _talks(self, n: "_Node") -> bool:
        """On the bus: up, and not bus-off."""
        return self._up(n) and self._now_us >= self.bus_off_until_us

    def _live(self) -> set[tuple[str, int]]:
        """(kind, index) of the nodes that take commands from the bus and act on them now."""
        return {(n.spec.kind, n.spec.index) for n in self.nodes if self._talks(n) and not n.error}

    def _driving(self) -> set[int]:
        """The wheel drivers whose power stage is on: up, no latched fault (bus-off or not)."""
        return {n.spec.index for n in self.nodes if n.spec.kind == "esc" and self._up(n) and not n.error}

    # --- node -> bus ---------------------------------------------------------------------------
    def publish(self, t_us: int) -> None:
        """Send what each live node has due at this period start."""
        self._now_us = t_us
        sent: list[can.Message] = list(self._queued) if t_us >= self.bus_off_until_us else []
        self._queued.clear()
        gt = None
        for n in self.nodes:
            if not self._talks(n):
                continue
            payloads = []
            if t_us >= n.next_node_status_us:
                n.next_node_status_us = t_us + 1_000_000
                health = dc.NodeStatus.HEALTH_ERROR if n.error else 0
                payloads.append(dc.node_status((t_us - n.boot_us) // 1_000_000, health=health))
            if t_us >= n.next_status_us:
                n.next_status_us = t_us + self.status_period_us
                gt = gt or self.plant.ground_truth()
                if n.error:
                    n.error_count += 1
                payloads.append(self._status(n, gt))
            for p in payloads:
                sent += n.codec.encode(p)
        send_frames(self.bus, sent)
        self.frames_tx += [dc.frame_record(m) for m in sent]

    def _status(self, n: "_Node", gt) -> dc.ActuatorStatus | dc.EscStatus:
        i = n.spec.index
        if n.spec.kind == "servo":
            return dc.ActuatorStatus(actuator_id=i, position=gt.tilt_rad[i], force=0.0, speed=0.0,
                                     power_rating_pct=min(100, round(100 * abs(self.tilt_units[i]))))
        wm = self.plant.params.wheel_motor
        return dc.EscStatus(error_count=n.error_count, voltage=self._volt,
                            current=abs(gt.wheel_torque_nm[i]) / (wm.kt_nm_per_a * wm.gear_ratio),
                            temperature=298.15, rpm=round(gt.wheel_speed_rad_s[i] * 60 / (2 * math.pi) * wm.gear_ratio),
                            power_rating_pct=min(100, round(100 * abs(self.wheel_duty[i]))), esc_index=i)

    def _answer_node_info(self, r: dc.Received, t_us: int) -> None:
        for n in self.nodes:
            if n.spec.node_id == r.dest_node_id and self._talks(n):
                resp = dc.uavcan.protocol.GetNodeInfo.Response()
                resp.name = f"doublebee.{n.spec.name}"
                resp.status.uptime_sec = t_us // 1_000_000
                resp.software_version.major, resp.software_version.minor = 0, 1
                resp.hardware_version.major = 1
                self._queued.extend(n.codec.encode_service(resp, r.source_node_id, request=False,
                                                           transfer_id=r.transfer_id))

    # --- bus -> nodes ------------------------------------------------------------------------
    def take_commands(self, t_us: int, block: bool = True) -> None:
        """Read the FC's commands of this cycle (up to its RawCommand); raise CanTimeout.

        With block=False (real time) take whatever has arrived and keep the latest. While the
        nodes are bus-off the FC's frames are still read (lockstep needs them) but nobody hears them."""
        self._now_us = t_us
        live = self._live()
        until = (self.fc_node_id, dc.DTID_RAW_COMMAND) if block else None
        transfers, frames, found = self.rx.take(self.bus, until, self.timeout_s if block else 0.0)
        self.frames_rx += frames
        for r in transfers:
            self._on_transfer(r, t_us, live)
        if block and not found:
            raise CanTimeout(f"CAN: no esc.RawCommand from FC node {self.fc_node_id} for time_usec={t_us} "
                             f"within {self.timeout_s} s on {self.bus.channel_info}; last CAN transfer: {self.last_rx}")
        self._watchdog(t_us)

    def _on_transfer(self, r: dc.Received, t_us: int, live: set[tuple[str, int]]) -> None:
        """One transfer from the bus: a real node's status, a GetNodeInfo request, the FC's commands."""
        if r.source_node_id in self.real:
            if r.data_type_id == dc.DTID_ACTUATOR_STATUS:
                self.measured_tilt_rad[self.real[r.source_node_id].index] = float(r.payload.position)
            return
        if r.source_node_id != self.fc_node_id:
            return
        if r.service:
            if r.request and r.data_type_id == dc.DTID_GET_NODE_INFO:
                self._answer_node_info(r, t_us)
            return
        self.last_rx = f"type {r.data_type_id} transfer {r.transfer_id}"
        if r.data_type_id == dc.DTID_ARRAY_COMMAND:
            for c in r.payload.commands:
                if ("servo", c.actuator_id) in live:
                    self.tilt_units[c.actuator_id] = max(-1.0, min(1.0, c.command_value))
        elif r.data_type_id == dc.DTID_RAW_COMMAND:
            cmd = list(r.payload.cmd)
            for i in (0, 1):
                if i < len(cmd) and ("esc", i) in live:
                    self.wheel_duty[i] = max(-1.0, min(1.0, cmd[i] / 8191.0))
                    self._last_cmd_us[i] = t_us

    def _watchdog(self, t_us: int) -> None:
        """A driver that is off drives nothing; one that has heard no command for
        command_timeout_s stops (bus-off, an FC that went away)."""
        driving = self._driving()
        for i in (0, 1):
            if i not in driving or t_us - self._last_cmd_us[i] > self._cmd_timeout_us:
                self.wheel_duty[i] = 0.0
