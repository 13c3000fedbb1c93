"""The ground-station router of `hil serve` for a flight controller whose GCS traffic shares its
HIL port (a Cube's USB): every non-HIL frame goes between that port and the UDP links, as
mavlink-router would."""
from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from bridges.link import Link, PeerUnreachable, open_link

from hil.gcs.vehicle import BenchPort, GcsPeer

# frames that belong to the bench on a shared port, never routed to a ground station
_HIL_ONLY = {mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS, mavlink.MAVLINK_MSG_ID_HIL_SENSOR,
             mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, mavlink.MAVLINK_MSG_ID_HIL_GPS}


class GcsRouter(GcsPeer):
    """Routes ground-station frames between a shared FC port and UDP links (serial targets)."""

    def __init__(self, bench: BenchPort) -> None:
        self._bench = bench
        self.links: list[Link] = []
        self.routed_to_gcs = 0
        self.routed_to_fc = 0
        self.unheard = 0  # writes to a ground-station port nobody listens on (yet): dropped, as MAVProxy does

    def open(self, urls: list[str]) -> None:
        self.links = [open_link(u) for u in urls]

    def on_period(self, t_us: int) -> None:
        for link in self.links:
            try:
                while data := link.read(0.0):
                    self._bench.queue_raw(data, 1)
                    self.routed_to_fc += 1
            except PeerUnreachable:  # the ICMP of an earlier write to a closed port: nobody there
                self.unheard += 1

    def on_frames(self, frames: list) -> None:
        out = b"".join(f.raw for f in frames if f.msg.get_msgId() not in _HIL_ONLY)
        if out:
            for link in self.links:
                try:
                    link.write(out)
                except PeerUnreachable:
                    self.unheard += 1
            self.routed_to_gcs += len(frames)

    def close(self) -> None:
        for link in self.links:
            link.close()
