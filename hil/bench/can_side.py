"""The CAN side of the period: the bench's emulated servo and wheel nodes (devices/) on the FC's
actuator bus, and the loopback hub when the bench serves that bus itself."""
from __future__ import annotations

import time

import can

from bridges.can.hub import HubBus
from devices.can_nodes import ActuatorNodes, CanTimeout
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
                 tap: RecordingTap, timing: Timing) -> None:
        self.plant, self.params, self.outputs, self.config = plant, params, outputs, config
        self.fc, self.tap, self.timing = fc, tap, timing
        self.nodes: ActuatorNodes | None = None  # emulated servo and wheel nodes, if on CAN
        self.hub: HubBus | None = None           # the bus, when the bench serves it (loopback)
        self._next_stats_us = 1_000_000

    def open(self, links: FcLinks) -> None:
        if links.can is not None:
            self.nodes = ActuatorNodes(self.plant, links.can, timeout_s=self.config.fc_timeout_s,
                                       real=self.config.real_can_nodes)
            self.nodes.bus_kwargs = links.can_join or {}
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
        """The plant's controls: thrust from HIL; the servos and wheels from their CAN nodes when
        there is a bus (in lockstep, waiting for this cycle's commands)."""
        nodes = self.nodes
        if nodes is None:
            return self.outputs.plant_controls(hil_controls)
        tc = time.perf_counter()
        try:
            nodes.take_commands(t_us, block=block and fc_up)
        except (CanTimeout, OSError, can.CanError) as exc:
            raise self.fc.error(t_us, str(exc)) from exc
        self.timing.can_rx_s += time.perf_counter() - tc
        tilt_range = self.params.servo.range_rad
        measured = (nodes.measured_tilt_rad.get(0), nodes.measured_tilt_rad.get(1))
        controls = PlantControls(
            throttle=self.outputs.plant_controls(hil_controls).throttle,
            # a real servo's measured angle replaces the modelled servo's command
            tilt_units=(nodes.tilt_units[0] if measured[0] is None else measured[0] / tilt_range,
                        nodes.tilt_units[1] if measured[1] is None else measured[1] / tilt_range),
            wheel_duty=(nodes.wheel_duty[0], nodes.wheel_duty[1]))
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
        return controls

    def close(self) -> None:
        if self.nodes is not None:
            self.nodes.bus.shutdown()
