"""The parts of one bench, each with one job, opened and closed together.

The period (hil/bench/period.py) steps them in order; faults (hil/bench/faults.py) act on them;
the facade (hil/bench/bench.py) builds them. Each is a module of this room.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

from bridges.signing import SigningConfig
from sim_server.actuators import OutputMap
from sim_server.faults import SensorFaults
from sim_server.plant import Plant
from sim_server.vehicle import VehicleParams

from hil.bench.can_side import CanSide
from hil.bench.config import BenchConfig, Clock, Timing
from hil.bench.fc_link import FcLink
from hil.bench.gcs_side import GcsSide
from hil.bench.hand import Hand
from hil.bench.life import FcLife
from hil.bench.pacing import Pacing
from hil.bench.schedule import HilSchedule
from hil.bench.tap import RecordingTap
from hil.targets.base import FcTarget


@dataclass
class Parts:
    config: BenchConfig
    params: VehicleParams
    clock: Clock
    timing: Timing
    plant: Plant                # sim_server/plant.py: actuators, physics, power, sensors
    sensor_faults: SensorFaults  # sim_server/faults.py: none until injected
    outputs: OutputMap          # which FC output drives which actuator
    target: FcTarget
    signing: SigningConfig | None
    tap: RecordingTap           # the recording
    schedule: HilSchedule       # the HIL link's frames of a period
    fc: FcLink                  # the HIL link
    gcs: GcsSide                # the ground-station side
    can: CanSide                # the CAN nodes
    pacing: Pacing              # lockstep or real time
    life: FcLife                # the FC's boot, kill and restart
    hand: Hand                  # the hand and the stand
    fc_stats: dict = field(default_factory=dict)  # what the FC left when it was closed

    def open(self, run: dict[str, str]) -> None:
        """The recording, the FC and its links, the pacing on them."""
        if self.config.record:
            self.tap.open(self.config.out_dir, self.params, run, self.config.view)
        links = self.target.open()
        # lockstep links sign with frame-counting timestamps, so a run replays byte for byte
        signing = self.signing.with_clock(not self.pacing.lockstep) if self.signing else None
        if links.hil is not None:
            self.fc.open(links.hil, signing)
        self.can.open(links)
        self.pacing.attach(self.plant, self.outputs, self.can)  # before any link fault: faults act on what it writes
        if links.gcs is not None:
            self.gcs.open(links.gcs, signing)
        self.fc.shared = links.gcs is None

    def connect(self) -> None:
        """The FC heard (its first HEARTBEAT), then the plan's ground station connected."""
        if self.target.heard_on_hil():
            self.life.await_heartbeat()
        self.target.link_up()
        assert self.gcs.client is not None
        self.gcs.client.connect()

    def close(self) -> None:
        """Every part closed whatever failed before it (callbacks run last-in, first-out):
        the client, the pacing, the CAN bus, the FC, then the recording."""
        with contextlib.ExitStack() as stack:
            stack.callback(self.tap.close_tlog)
            stack.callback(self.tap.close)
            stack.callback(self._close_target)
            stack.callback(self.can.close)
            stack.callback(self.pacing.close)
            if self.gcs.client is not None:
                stack.callback(self.gcs.client.close)

    def _close_target(self) -> None:
        self.fc_stats = self.target.close()
