"""What a bench is asked for (BenchConfig), what its period costs (Timing), and its clock."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from bridges.faults import LinkFaults
from sim_server.vehicle import DEFAULT_VEHICLE


@dataclass
class BenchConfig:
    out_dir: Path
    fc: str = "loopback"
    seed: int = 1
    vehicle_path: Path = DEFAULT_VEHICLE
    fc_timeout_s: float = 2.0       # wall time to wait for one FC reply before failing
    reply_window_s: float | None = None  # real time: how long a period waits for its own reply; None: the target's
    stall_timeout_s: float = 0.1    # real time: no reply for this long (wall = sim) and the FC is stalled
    connect_timeout_s: float = 30.0  # wall time for the FC's first HEARTBEAT: a loaded machine (a campaign's
                                     # workers beside two busy loops) took over 10 s to start the emulated FC
    record: bool = True
    real_can_nodes: tuple[str, ...] = ()  # CAN nodes that are real hardware: not emulated, measured
    gcs_client: str = "pymavlink"   # the plan's ground station: hil/gcs/clients.py
    plan: str = ""                  # the plan's name, for the recording's metadata
    signing_key: Path | None = None  # MAVLink 2 signing on the HIL and GCS links (bridges/signing.py)
    realtime: bool = False           # ask the target for wall-clock running even if it could lockstep
    hil_link_faults: LinkFaults | None = None  # faults between the HIL link and the bench (bridges/faults.py)
    gcs_urls: tuple[str, ...] = ()   # the FC's GCS links go to these ports, not to the bench (hil serve)
    view: str | None = None          # a live Rerun view: spawn[:PORT], grpc:URL, serve[:[HOST:]PORT] (hil/inspect/live.py)


@dataclass
class Timing:
    """Wall time spent per part of the control period, summed over the run.

    The endpoint's LinkStats split `send_s` and `reply_s` further into pack/write/read/parse.
    """
    cycles: int = 0
    sensors_s: float = 0.0     # sensor models
    send_s: float = 0.0        # build, pack and write the period's messages
    record_s: float = 0.0      # recorder, in the window where the FC computes
    reply_s: float = 0.0       # from the write to the reply in hand (includes record_s and parsing)
    apply_s: float = 0.0       # controls -> actuator set-points
    can_tx_s: float = 0.0      # emulated nodes: statuses encoded and sent
    can_rx_s: float = 0.0      # emulated nodes: reading and decoding the FC's CAN commands (inside reply_s)
    physics_s: float = 0.0     # mj_step x substeps
    wall_s: float = 0.0
    sim_s: float = 0.0
    cpu_s: list[float] = field(default_factory=list)  # the bench thread's CPU per period (waits cost none)

    def reset(self) -> None:
        """Zero every counter in place (the period's parts hold this object)."""
        for f in dataclasses.fields(self):
            setattr(self, f.name, f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default)

    @property
    def real_time_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else math.nan


class Clock:
    """The bench's clock: whole control periods from its start, in µs, an integer never rounded
    at each use (HIL_SENSOR.time_usec, log times, fault times)."""

    def __init__(self, period_s: float, start_periods: int, where: str) -> None:
        self.period_us = round(period_s * 1e6)
        if abs(self.period_us - period_s * 1e6) > 1e-6:
            raise ValueError(f"{where}: [physics] control period {period_s} s "
                             f"is not a whole number of microseconds (HIL_SENSOR.time_usec counts them)")
        self.start_us = start_periods * self.period_us
        self.cycle = 0   # periods stepped

    @property
    def now_us(self) -> int:
        return self.start_us + self.cycle * self.period_us

    def tick(self) -> None:
        self.cycle += 1
