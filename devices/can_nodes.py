"""Emulated DroneCAN nodes: the tilt servos, the ESCs and wheel drivers, and the sensors.

Each node has its own node id and transfer ids, publishes NodeStatus (1 Hz) and its status
(actuator.Status for a servo, esc.Status for an ESC or a wheel driver, at [can] status_rate_hz;
a sensor's messages at its own rate, devices/sensor_nodes.py) with values from the sim, answers
GetNodeInfo (name doublebee.<node>, a stable unique id, uptime from its boot in sim time), and
takes its command from the bus: a servo from ArrayCommand (its actuator id), an ESC from
RawCommand (its slot), each scaled by its `Output` (range and sign). The sim applies these, not
the HIL channels or SITL's servo packet. Which nodes exist is data: the vehicle file's [can]
for the loopback FC, a firmware's own node map for real firmware (devices/node_map.py).

Lockstep rule (docs/can.md): the FC sends its cycle's ArrayCommand (when due) and then its
RawCommand before HIL_ACTUATOR_CONTROLS; after that reply the bench reads the bus up to and
including the next RawCommand, which is this cycle's. The hub keeps the FC's frames in order.
What the nodes send at a period start is in the FC's socket before HIL_SENSOR is written: on
the bench's own hub (bridges/can/hub.py) a send returns once every client has it.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import can

from bridges.can import dronecan_codec as dc
from bridges.can.bus import send_frames

from sim_server.actuators import Output
from sim_server.plant import Plant

from devices.sensor_source import SENSOR_KINDS, SensorInstant, SensorSource

if TYPE_CHECKING:
    from devices.dna import DnaAllocatee

SIDES = {"left": 0, "right": 1}
ACTUATOR_KINDS = ("servo", "esc")


@dataclass(frozen=True)
class NodeSpec:
    """One bench node: its name (the actuator it drives, or its sensor), its node id, its kind
    (servo, esc, or a sensor of devices/sensor_nodes.py), for an actuator which command drives it
    and how (`output`: index = ArrayCommand actuator_id or RawCommand cmd[] slot, range and sign,
    the OutputMap mechanism), for a sensor its message rate and sensor_id."""
    name: str
    node_id: int
    kind: str
    output: Output | None = None
    rate_hz: float = 0.0
    sensor_id: int = 0

    @property
    def side(self) -> int:
        """0 for a left actuator, 1 for a right one."""
        return SIDES[self.name.rsplit("_", 1)[-1]]


def nodes_from_params(p) -> tuple[NodeSpec, ...]:
    """The loopback's four actuator nodes with the ids of the vehicle file's [can] table: the
    emulated FC sends ArrayCommand with actuator ids 0 and 1 (-1..1) and RawCommand +-8191."""
    c = p.can
    servo = lambda name, i: Output(name, i, (-1.0, 1.0))
    wheel = lambda name, i: Output(name, i, (-8191.0, 8191.0))
    return (NodeSpec("tilt_left", c.tilt_left_node, "servo", servo("tilt_left", 0)),
            NodeSpec("tilt_right", c.tilt_right_node, "servo", servo("tilt_right", 1)),
            NodeSpec("wheel_left", c.wheel_left_node, "esc", wheel("wheel_left", 0)),
            NodeSpec("wheel_right", c.wheel_right_node, "esc", wheel("wheel_right", 1)))


class CanTimeout(RuntimeError):
    """The FC's CAN command for a cycle did not arrive."""


@dataclass
class _Node:
    spec: NodeSpec
    codec: dc.DroneCanCodec
    status_period_us: int         # its status (actuator.Status, esc.Status) or sensor messages
    silent: bool = False
    next_status_us: int = 0
    next_node_status_us: int = 0
    boot_us: int = 0              # when it last started: NodeStatus uptime counts from here
    down_until_us: int = -1       # restarting: neither talking nor acting until then
    error: bool = False           # a latched fault (a driver's over-current trip): reports it, drives nothing
    error_count: int = 0          # esc.Status error_count: errors since boot
    last_cmd_us: int = 0          # an ESC: when it last took a RawCommand
    dna: DnaAllocatee | None = None  # a node with no static id: asking the allocator for one


def unique_id(name: str) -> bytes:
    """A bench node's 16-byte unique id: its own and stable, as a real node's (ArduPilot's node
    database refuses a node id whose unique id changes), the same in allocation and GetNodeInfo."""
    return hashlib.sha256(f"doublebee.{name}".encode()).digest()[:16]


def _allocatee(spec: NodeSpec) -> DnaAllocatee | None:
    """A node with no static id asks the FC's allocator for one (devices/dna.py)."""
    if spec.node_id != 0:
        return None
    from devices.dna import DnaAllocatee  # heavy optional: dronecan's DSDL, for a node without an id only
    return DnaAllocatee(unique_id(spec.name))


def _sensor_frames() -> Callable[..., list[can.Message]]:
    from devices.sensor_nodes import frames  # heavy optional: dronecan's DSDL, for sensor nodes only
    return frames


class CanNodes:
    """The emulated nodes on one bus: actuators (servo, esc) and sensors (devices/sensor_nodes.py).

    A node named in `real` is not emulated: the bench listens to the real node's actuator.Status
    instead and feeds its measured angle into the sim (servos). `sensors` draws the sensor
    nodes' readings; a bus without sensor nodes needs none."""

    def __init__(self, plant: Plant, bus: can.BusABC, fc_node_id: int = 10,
                 nodes: tuple[NodeSpec, ...] | None = None, timeout_s: float = 2.0,
                 real: tuple[str, ...] = (), sensors: SensorSource | None = None) -> None:
        params = plant.params
        nodes = nodes_from_params(params) if nodes is None else nodes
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
        if sensors is None and any(n.kind in SENSOR_KINDS for n in nodes):
            raise ValueError("CAN sensor nodes need the plant's sensor source")
        self.sensors = sensors
        self.last_sensors: SensorInstant | None = None  # what the sensor nodes last drew and sent
        self.real = {n.node_id: n for n in nodes if n.name in real}
        self.measured_tilt_rad: dict[int, float] = {}   # side (0 left, 1 right) -> angle reported by a real node
        actuator_period_us = round(1e6 / params.can.status_rate_hz)
        self.nodes = [_Node(n, dc.DroneCanCodec(n.node_id), round(1e6 / n.rate_hz) if n.rate_hz else actuator_period_us,
                            dna=_allocatee(n))
                      for n in nodes if n.name not in real]
        self._sensor_frames = _sensor_frames() if any(n.spec.kind in SENSOR_KINDS for n in self.nodes) else None
        self.rx = dc.DroneCanCodec(0)          # decoding side, shared by all emulated nodes
        self.command: dict[str, float] = {}    # actuator -> its last command, in its unit range
        # every frame read and sent, as recorded (dc.frame_record), taken by the bench
        self.frames_rx: list[bytes] = []
        self.frames_tx: list[bytes] = []
        self.commands_rx = 0                   # ArrayCommand and RawCommand transfers from the FC
        self.rx_transfers: dict[str, int] = {}  # "node:type" -> transfers heard from the other nodes
        self._queued: list[can.Message] = []      # service responses, sent at the next period start
        self._volt = params.wheel_motor.voltage_max_v
        self._cmd_timeout_us = round(params.can.command_timeout_s * 1e6)
        self.bus_off_until_us = -1             # the nodes' side of the bus is off until then
        self.last_rx = "nothing yet"

    @property
    def tilt_units(self) -> list[float]:
        """The servos' last commands, -1..1 (left, right)."""
        return [self.command.get("tilt_left", 0.0), self.command.get("tilt_right", 0.0)]

    @property
    def wheel_duty(self) -> list[float]:
        """The wheel drivers' last commands, -1..1 (left, right)."""
        return [self.command.get("wheel_left", 0.0), self.command.get("wheel_right", 0.0)]

    def drives(self) -> set[str]:
        """The actuators these nodes drive (the rest take the FC's HIL or SITL outputs)."""
        return {n.spec.name for n in self.nodes if n.spec.kind in ACTUATOR_KINDS} | {n.name for n in self.real.values()}

    def stats(self, window_s: float, bitrate: float = 1_000_000.0) -> dict:
        """Bus statistics since the last call: frames/s, load %, lost and bad transfers, error
        frames, and each node's frames/s."""
        rx = self.rx.stats
        per_node = {n.spec.name: n.codec.stats.frames_tx for n in self.nodes}
        tx_frames = sum(per_node.values())
        prev = getattr(self, "_prev", (0, 0, 0, {}, {}))
        d_rx, d_tx, d_bits = rx.frames_rx - prev[0], tx_frames - prev[1], rx.bits_rx - prev[2]
        self._prev = (rx.frames_rx, tx_frames, rx.bits_rx, per_node, dict(self.rx_transfers))
        # a node's own frames are on the bus too: count them at the FC's average frame size
        bits = d_bits + d_tx * dc.frame_bits(8)
        return {"frames_rx_per_s": d_rx / window_s, "frames_tx_per_s": d_tx / window_s,
                "bus_load_pct": 100.0 * bits / (bitrate * window_s), "lost_transfers": rx.lost_transfers,
                "bad_transfers": rx.bad_transfers, "error_frames": rx.error_frames,
                "node_frames_per_s": {k: (v - prev[3].get(k, 0)) / window_s for k, v in per_node.items()},
                # what the other nodes (the FC) sent, per node id and data type ("10:1030": RawCommand from 10)
                "rx_transfers_per_s": {k: (v - prev[4].get(k, 0)) / window_s for k, v in self.rx_transfers.items()},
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
        uptime runs on. An ESC keeps its last command for [can] command_timeout_s, then stops;
        a servo holds its angle."""
        self.bus_off_until_us = t_us + round(down_s * 1e6)
        self._now_us = t_us

    def _up(self, n: "_Node") -> bool:
        """Powered and booted."""
        return not n.silent and self._now_us >= n.down_until_us

    def _talks(self, n: "_Node") -> bool:
        """On the bus with a node id: up, not bus-off, and not waiting for its id."""
        return self._up(n) and self._now_us >= self.bus_off_until_us and (n.dna is None or n.dna.node_id is not None)

    # --- node -> bus ---------------------------------------------------------------------------
    def publish(self, t_us: int) -> None:
        """Send what each live node has due at this period start (or SITL frame)."""
        self._now_us = t_us
        sent: list[can.Message] = list(self._queued) if t_us >= self.bus_off_until_us else []
        self._queued.clear()
        gt = now = None
        for n in self.nodes:
            if n.dna is not None and n.dna.node_id is None and self._up(n) and t_us >= self.bus_off_until_us:
                sent += n.dna.frames(t_us)  # anonymous until the allocator gives it an id
            if not self._talks(n):
                continue
            if t_us >= n.next_node_status_us:
                n.next_node_status_us = t_us + 1_000_000
                health = dc.NodeStatus.HEALTH_ERROR if n.error else 0
                sent += n.codec.encode(dc.node_status((t_us - n.boot_us) // 1_000_000, health=health))
            if t_us >= n.next_status_us:
                n.next_status_us = t_us + n.status_period_us
                if n.spec.kind in ACTUATOR_KINDS:
                    gt = gt or self.plant.ground_truth()
                    if n.error:
                        n.error_count += 1
                    sent += n.codec.encode(self._status(n, gt))
                else:
                    assert self.sensors is not None and self._sensor_frames is not None
                    now = now or self.sensors.instant(t_us)
                    self.last_sensors = now
                    sent += self._sensor_frames(n.codec, n.spec.kind, n.spec.sensor_id, self.sensors, now)
        send_frames(self.bus, sent)
        self.frames_tx += [dc.frame_record(m) for m in sent]

    def _status(self, n: "_Node", gt) -> dc.ActuatorStatus | dc.EscStatus:
        side, out, cmd = n.spec.side, n.spec.output, self.command.get(n.spec.name, 0.0)
        assert out is not None
        if n.spec.kind == "servo":
            return dc.ActuatorStatus(actuator_id=out.index, position=gt.tilt_rad[side], force=0.0, speed=0.0,
                                     power_rating_pct=min(100, round(100 * abs(cmd))))
        if n.spec.name.startswith("thrust"):
            rpm, current_a = self._propeller(side, gt)
            return dc.EscStatus(error_count=n.error_count, voltage=self.plant.voltage_v, current=current_a,
                                temperature=298.15, rpm=rpm, power_rating_pct=min(100, round(100 * abs(cmd))),
                                esc_index=out.index)
        wm = self.plant.params.wheel_motor
        return dc.EscStatus(error_count=n.error_count, voltage=self._volt,
                            current=abs(gt.wheel_torque_nm[side]) / (wm.kt_nm_per_a * wm.gear_ratio),
                            temperature=298.15, rpm=round(gt.wheel_speed_rad_s[side] * 60 / (2 * math.pi) * wm.gear_ratio),
                            power_rating_pct=min(100, round(100 * abs(cmd))), esc_index=out.index)

    def esc_rpm(self, side: int) -> int:
        """A propeller ESC's rpm now, as its esc.Status reports it."""
        return self._propeller(side, self.plant.ground_truth())[0]

    def _propeller(self, side: int, gt) -> tuple[int, float]:
        """A propeller ESC's rpm (static thrust T = C_T rho n^2 D^4) and current (its branch's
        electrical power over the pack's voltage)."""
        p, d = self.plant.params.power, self.plant.params.propeller.diameter_m
        rev_s = math.sqrt(max(0.0, gt.thrust_n[side]) / (p.thrust_coefficient * p.air_density_kg_m3 * d ** 4))
        volts = self.plant.voltage_v
        return round(60.0 * rev_s), (self.plant.power.propeller_w[side] / volts if volts > 0 else 0.0)

    def _answer_node_info(self, r: dc.Received, t_us: int) -> None:
        for n in self.nodes:
            if n.spec.node_id == r.dest_node_id and self._talks(n):
                resp = dc.node_info_response(f"doublebee.{n.spec.name}", (t_us - n.boot_us) // 1_000_000,
                                             unique_id(n.spec.name))
                self._queued.extend(n.codec.encode_service_bytes(dc.DTID_GET_NODE_INFO, resp, r.source_node_id,
                                                                 request=False, transfer_id=r.transfer_id))

    # --- bus -> nodes ------------------------------------------------------------------------
    def take_commands(self, t_us: int, block: bool = True) -> None:
        """Read the FC's commands of this cycle (up to its RawCommand); raise CanTimeout.

        With block=False (real time, SITL frames) take whatever has arrived and keep the latest.
        While the nodes are bus-off the FC's frames are still read (lockstep needs them) but
        nobody hears them."""
        self._now_us = t_us
        live = {n.spec.name for n in self.nodes if self._talks(n) and not n.error}
        until = (self.fc_node_id, dc.DTID_RAW_COMMAND) if block else None
        transfers, frames, found = self.rx.take(self.bus, until, self.timeout_s if block else 0.0)
        self.frames_rx += frames
        for r in transfers:
            self._on_transfer(r, t_us, live)
        if block and not found:
            raise CanTimeout(f"CAN: no esc.RawCommand from FC node {self.fc_node_id} for time_usec={t_us} "
                             f"within {self.timeout_s} s on {self.bus.channel_info}; last CAN transfer: {self.last_rx}")
        self._watchdog(t_us)

    def _on_transfer(self, r: dc.Received, t_us: int, live: set[str]) -> None:
        """One transfer from the bus: a real node's status, a GetNodeInfo request, the FC's commands."""
        key = f"{r.source_node_id}:{r.data_type_id}{'s' if r.service else ''}"
        self.rx_transfers[key] = self.rx_transfers.get(key, 0) + 1
        if r.source_node_id in self.real:
            if r.data_type_id == dc.DTID_ACTUATOR_STATUS:
                self.measured_tilt_rad[self.real[r.source_node_id].side] = float(r.payload.position)
            return
        if r.source_node_id != self.fc_node_id:
            return
        if r.service:
            if r.request and r.data_type_id == dc.DTID_GET_NODE_INFO:
                self._answer_node_info(r, t_us)
            return
        if r.data_type_id == dc.DTID_ALLOCATION:  # the FC's node-ID allocator answering a node of ours
            self._on_allocation(r.payload, t_us)
            return
        self.last_rx = f"type {r.data_type_id} transfer {r.transfer_id}"
        if r.data_type_id == dc.DTID_ARRAY_COMMAND:
            self.commands_rx += 1
            by_id = {c.actuator_id: c.command_value for c in r.payload.commands}
            for n in self.nodes:
                if n.spec.kind == "servo" and n.spec.name in live and n.spec.output.index in by_id:
                    self.command[n.spec.name] = n.spec.output.unit(by_id[n.spec.output.index])
        elif r.data_type_id == dc.DTID_RAW_COMMAND:
            self.commands_rx += 1
            cmd = list(r.payload.cmd)
            for n in self.nodes:
                if n.spec.kind == "esc" and n.spec.name in live and n.spec.output.index < len(cmd):
                    self.command[n.spec.name] = n.spec.output.unit(cmd[n.spec.output.index])
                    n.last_cmd_us = t_us

    def _on_allocation(self, payload: bytes, t_us: int) -> None:
        for n in self.nodes:
            if n.dna is not None and self._up(n) and (node_id := n.dna.on_allocation(payload, t_us)) is not None:
                n.spec = dataclasses.replace(n.spec, node_id=node_id)
                n.codec = dc.DroneCanCodec(node_id)
                n.next_node_status_us = n.next_status_us = t_us

    def _watchdog(self, t_us: int) -> None:
        """An ESC that is off drives nothing (bus-off or not, its power stage is what counts);
        one that has heard no command for command_timeout_s stops (bus-off, an FC that went away)."""
        for n in self.nodes:
            if n.spec.kind == "esc" and (not self._up(n) or n.error or t_us - n.last_cmd_us > self._cmd_timeout_us):
                self.command[n.spec.name] = 0.0
