"""The CAN side of the period: the bench's emulated nodes (devices/) on the FC's CAN bus, and the
loopback hub when the bench serves that bus itself. On the loopback FC's bus they are its servo
and wheel nodes; on a real firmware's bus (ArduPilot's DroneCAN) its node map's: ESCs, servos
and sensors, served once per SITL frame."""
from __future__ import annotations

import time

import can

from bridges.can.hub import HubBus
from devices.can_nodes import CanNodes, CanTimeout
from devices.node_map import load_node_map
from devices.sensor_source import SensorSource
from sim_server.actuators import OutputMap, PlantControls
from sim_server.plant import Plant
from sim_server.vehicle import VehicleParams

from hil.bench.config import BenchConfig, Timing
from hil.bench.fc_link import FcLink
from hil.bench.tap import RecordingTap
from hil.targets.base import FcLinks


class CanSide:
    """Servo and wheel commands from the bus; the nodes' statuses onto it."""

    def __init__(self, plant: Plant, params: VehicleParams, outputs: OutputMap, config: BenchConfig, fc: FcLink,
                 tap: RecordingTap, timing: Timing, sensors: SensorSource) -> None:
        self.plant, self.params, self.outputs, self.config = plant, params, outputs, config
        self.fc, self.tap, self.timing, self.sensors = fc, tap, timing, sensors
        self.nodes: CanNodes | None = None       # emulated nodes, if on CAN
        self.hub: HubBus | None = None           # the bus, when the bench serves it (loopback)
        self._drives: set[str] = set()           # the actuators the nodes drive
        self._next_stats_us = 1_000_000

    def open(self, links: FcLinks) -> None:
        if links.can is not None:
            node_map = self.fc.target.can_node_map
            if node_map is None:  # the loopback FC's nodes: the vehicle file's [can]
                self.nodes = CanNodes(self.plant, links.can, timeout_s=self.config.fc_timeout_s,
                                      real=self.config.real_can_nodes)
            else:
                m = load_node_map(node_map)
                self.nodes = CanNodes(self.plant, links.can, m.fc_node, m.nodes, self.config.fc_timeout_s,
                                      self.config.real_can_nodes, self.sensors)
            self.nodes.bus_kwargs = links.can_join or {}
            self._drives = self.nodes.drives()
        # the bench's own hub moves only when the bench serves it; it also takes bus faults
        self.hub = links.can if isinstance(links.can, HubBus) else None

    def pump(self) -> None:
        """Move the served hub's frames (before the first period, while the FC boots)."""
        if self.hub is not None:
            self.hub.pump()

    def publish(self, t_us: int) -> None:
        """The nodes' statuses, in the FC's socket before HIL_SENSOR is written."""
        if self.nodes is not None:
            tc = time.perf_counter()
            self.nodes.publish(t_us)
            self.timing.can_tx_s += time.perf_counter() - tc

    def controls(self, t_us: int, fc_up: bool, block: bool, hil_controls: list[float]) -> PlantControls:
        """The plant's controls: from HIL, but what the CAN nodes drive from them (in lockstep,
        waiting for this cycle's commands)."""
        base = self.outputs.plant_controls(hil_controls)
        if self.nodes is None:
            return base
        tc = time.perf_counter()
        try:
            self.nodes.take_commands(t_us, block=block and fc_up)
        except (CanTimeout, OSError, can.CanError) as exc:
            raise self.fc.error(t_us, str(exc)) from exc
        self.timing.can_rx_s += time.perf_counter() - tc
        self._record(t_us)
        return self._merged(base)

    def frame_controls(self, t_us: int, sitl_controls: PlantControls) -> PlantControls:
        """One SITL frame (hil/targets/sitl_json.py): the nodes' messages due, the commands that
        have come (never waited for: SITL's CAN thread is not in its lockstep), SITL's own outputs
        for what no node drives (recorded either way)."""
        nodes = self.nodes
        assert nodes is not None
        self.publish(t_us)
        tc = time.perf_counter()
        try:
            nodes.take_commands(t_us, block=False)
        except (OSError, can.CanError) as exc:
            raise self.fc.error(t_us, str(exc)) from exc
        self.timing.can_rx_s += time.perf_counter() - tc
        self._record(t_us)
        return self._merged(sitl_controls)

    def _merged(self, base: PlantControls) -> PlantControls:
        nodes = self.nodes
        assert nodes is not None
        cmd, drives = dict(nodes.command), self._drives
        tilt_range = self.params.servo.range_rad
        for side, name in enumerate(("tilt_left", "tilt_right")):
            if side in nodes.measured_tilt_rad:  # a real servo's measured angle replaces the modelled servo's command
                cmd[name] = nodes.measured_tilt_rad[side] / tilt_range
        pick = lambda name, own: cmd.get(name, 0.0) if name in drives else own
        return PlantControls(
            throttle=(pick("thrust_left", base.throttle[0]), pick("thrust_right", base.throttle[1])),
            tilt_units=(pick("tilt_left", base.tilt_units[0]), pick("tilt_right", base.tilt_units[1])),
            wheel_duty=(pick("wheel_left", base.wheel_duty[0]), pick("wheel_right", base.wheel_duty[1])))

    def _record(self, t_us: int) -> None:
        """Every frame both ways at its period's (or SITL frame's) time; the bus statistics each second."""
        nodes = self.nodes
        assert nodes is not None
        if self.tap.active:
            t_ns = t_us * 1000
            for key, frames in (("can_rx", nodes.frames_rx), ("can_tx", nodes.frames_tx)):
                for f in frames:
                    self.tap.keep(key, t_ns, f)
            if t_us >= self._next_stats_us:
                self._next_stats_us = t_us + 1_000_000
                self.tap.keep("can_stats", t_ns, nodes.stats(1.0, self.params.can.bitrate))
        nodes.frames_rx.clear()
        nodes.frames_tx.clear()

    def close(self) -> None:
        if self.nodes is not None:
            self.nodes.bus.shutdown()
