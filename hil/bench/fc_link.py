"""The FC's HIL link: its endpoint, the frames queued for it, what the FC sends on it besides
its commands, and the one-line error that names the link when the FC stops answering."""
from __future__ import annotations

from typing import Callable

from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.faults import FaultyLink
from bridges.link import Link, LinkClosedError
from bridges.signing import SigningConfig

from hil.bench.config import BenchConfig, Clock
from hil.bench.errors import FcLinkError
from hil.bench.schedule import HilSchedule
from hil.bench.tap import RecordingTap
from hil.targets.base import FcTarget


class FcLink:
    """The HIL link to one FC target (None for firmware that takes its physics another way)."""

    def __init__(self, target: FcTarget, config: BenchConfig, clock: Clock, tap: RecordingTap,
                 schedule: HilSchedule, signing: SigningConfig | None) -> None:
        self.target, self.config, self.clock, self.tap, self.schedule = target, config, clock, tap, schedule
        self.signing = signing
        self.endpoint: hil.MavlinkEndpoint | None = None
        self.queue: list[mavlink.MAVLink_message] = []  # for the next period: GCS frames on a shared link, acks
        self.faulty: dict[str, FaultyLink] = {}   # link name -> its fault layer, once a link fault was injected
        self.hil_link_other = 0   # FC frames on a HIL link of its own, neither commands nor requests
        # the ground station hears a shared link's GCS frames (wired by the bench: hil/bench/gcs_side.py)
        self.hear_shared: Callable[[list], None] = lambda frames: None
        self.shared = True        # the FC's GCS traffic shares this link (no GCS link of its own)

    def open(self, link: Link, signing: SigningConfig | None) -> None:
        self.endpoint = hil.MavlinkEndpoint(link, hil.SIM_SYSTEM_ID, hil.SIM_COMPONENT_ID, tap=self.tap.wire,
                                            signing=signing)

    def send(self, msgs: list, t_us: int) -> None:
        assert self.endpoint is not None
        try:
            self.endpoint.send(msgs)
        except LinkClosedError as exc:
            raise self.error(t_us, str(exc)) from exc

    def other(self, frame: hil.RxFrame) -> None:
        """An FC frame on the HIL link that is not its command. A request for a simulator stream
        is the bench's to answer, on this link. The rest is the ground station's when the FC
        shares this link with it (a Cube's USB port); on a HIL link of its own (PX4's simulator
        link, with its one HEARTBEAT on connect) it stays here, counted: a ground station must
        not see it."""
        msg = frame.msg
        if self.schedule.is_stream_request(msg):
            ack, fields = self.schedule.set_stream(msg, self.clock.now_us)
            self.queue.append(ack)
            self.tap.event("sim_stream", **fields)
        elif self.shared:
            self.hear_shared([frame])
        else:
            self.hil_link_other += 1

    def error(self, t_us: int, why: str) -> FcLinkError:
        """The FC stopped answering: an `fc_lost` event, and the error naming link and last frame."""
        health = self.target.health()
        detail = f"; {health}" if health and health not in why else ""
        self.tap.event("fc_lost", reason=why)
        if self.endpoint is None:
            return FcLinkError(f"flight controller {self.target.describe()}: waiting for its commands of the "
                               f"period at time_usec={t_us}: {why}{detail}")
        return FcLinkError(
            f"flight controller link {self.endpoint.link.url} ({self.target.describe()}): waiting for "
            f"HIL_ACTUATOR_CONTROLS time_usec={t_us}: {why}{detail}; last frame received: "
            f"{self.endpoint.stats.last_rx}")

    def set_fault_clock(self, now_s: float) -> None:
        """The link faults' sim time (their windows are sim times)."""
        for faulty in self.faulty.values():
            faulty.now_s = now_s
