"""The ground-station clients by name (`--gcs-client NAME`, `pytest.mark.gcs_client`), as
python-can's interface table: each is built with the bench's port (hil.gcs.vehicle.BenchPort)."""
from __future__ import annotations

from typing import Callable

from hil.gcs.mavsdk_vehicle import MavsdkVehicle
from hil.gcs.router import GcsRouter
from hil.gcs.vehicle import BenchPort, GcsPeer, RecordedGroundStation, Vehicle

CLIENTS: dict[str, Callable[[BenchPort], GcsPeer]] = {
    "pymavlink": Vehicle,              # the bench's own codec
    "mavsdk": MavsdkVehicle,           # MAVSDK's C++ core (loaded on connect)
    "replayer": RecordedGroundStation,  # a recording's GCS frames again (hil replay)
    "router": GcsRouter,               # hil serve: a shared port's GCS frames to UDP and back
}


def make_client(name: str, port: BenchPort) -> GcsPeer:
    factory = CLIENTS.get(name)
    if factory is None:
        raise ValueError(f"ground-station client {name!r} unknown; known: {', '.join(sorted(CLIENTS))}")
    return factory(port)
