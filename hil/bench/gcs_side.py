"""The ground-station side of the period: the plan's client, the FC's GCS link (or the HIL link,
when the FC shares one port), what is queued for the FC, and what the FC said back."""
from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.link import Link, PeerUnreachable
from bridges.signing import SigningConfig

from hil.bench.fc_link import FcLink
from hil.bench.tap import RecordingTap
from hil.gcs.vehicle import GcsPeer


class GcsSide:
    """Queues the ground station's frames to the next period and hands it the FC's."""

    def __init__(self, fc: FcLink, tap: RecordingTap) -> None:
        self.fc, self.tap, self.target = fc, tap, fc.target
        self.client: GcsPeer | None = None   # the plan's ground station (hil/gcs/clients.py)
        self.endpoint: hil.MavlinkEndpoint | None = None  # the FC's GCS link, if it has its own
        self._queue: list[mavlink.MAVLink_message] = []
        self._raw: list[tuple[bytes, int]] = []  # frames packed by another codec (MAVSDK, a router), relayed
        self.dropped_while_fc_down = 0   # ground-station messages sent into the void while the FC was down
        self.gcs_unheard = 0             # GCS messages sent before a late GCS port opened (FcTarget.gcs_late)

    def open(self, link: Link, signing: SigningConfig | None) -> None:
        self.endpoint = hil.MavlinkEndpoint(link, hil.GCS_SYSTEM_ID, hil.GCS_COMPONENT_ID,
                                            tap=lambda d, data: self.tap.wire("gcs_" + d, data), signing=signing)

    def queue(self, msg: mavlink.MAVLink_message) -> None:
        """To the FC at the start of the next period: on the GCS link, or on the HIL link if none."""
        (self._queue if self.endpoint is not None else self.fc.queue).append(msg)

    def queue_raw(self, data: bytes, frames: int) -> None:
        """Frames another client packed, relayed at the next period (GCS link, else the HIL link)."""
        self._raw.append((data, frames))

    def drain(self) -> list:
        """The FC's GCS frames readable now, without stepping (a client connecting early)."""
        return self.endpoint.drain() if self.endpoint is not None else []

    def flush(self, fc_up: bool) -> list:
        """Send what is queued for the GCS link now, before HIL_SENSOR, so the FC takes it into
        this cycle; return what goes on the HIL link with the period's frames."""
        if not fc_up:  # nobody at the other end of the links
            self.dropped_while_fc_down += len(self._queue) + len(self.fc.queue) + sum(n for _, n in self._raw)
            self._queue, self.fc.queue, self._raw = [], [], []
        if self._queue:
            gcs_msgs, self._queue = self._queue, []
            assert self.endpoint is not None
            try:
                self.endpoint.send(gcs_msgs)
            except PeerUnreachable:
                if not self.target.gcs_late:
                    raise
                self.gcs_unheard += len(gcs_msgs)  # its GCS port is not open yet
            self.tap.said(gcs_msgs)
        if self._raw:
            raw, self._raw = self._raw, []
            data = b"".join(d for d, _ in raw)
            ep = self.endpoint or self.fc.endpoint
            assert ep is not None
            ep.send_raw(data, sum(n for _, n in raw))
            self.tap.said(raw=data)
        msgs, self.fc.queue = self.fc.queue, []
        if msgs:
            self.tap.said(msgs)
        return msgs

    def hear(self, frames: list) -> None:
        """The FC's ground-station frames: to the plan's client, and decoded into the recording."""
        assert self.client is not None
        self.client.on_frames(frames)
        self.tap.heard(frames)

    def hear_cycle(self, fc_up: bool) -> None:
        """The FC's GCS traffic of this cycle, which it sent before its reply."""
        if self.endpoint is not None and fc_up:
            self.hear(self.boot_frames([]))

    def boot_frames(self, hil_frames: list) -> list:
        """The FC's GCS frames now (the HIL link's when it has no GCS link). A GCS port that
        comes up late (FcTarget.gcs_late) answers port-unreachable until it is open: not heard."""
        if self.endpoint is None:
            return hil_frames
        try:
            return self.endpoint.drain()
        except PeerUnreachable:
            if not self.target.gcs_late:
                raise
            return []
