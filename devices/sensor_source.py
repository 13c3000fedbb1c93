"""What the bench's sensor nodes draw their readings from: the plant's sensor models as the
faults leave them, one instant for every node due then. devices/sensor_nodes.py says them in
DSDL; this module stays clear of `dronecan`, so a bench without sensor nodes never loads it."""
from __future__ import annotations

from dataclasses import dataclass

from sim_server.faults import SensorFaults
from sim_server.gps import GpsFix, GpsModel
from sim_server.plant import Plant

SENSOR_KINDS = ("gnss", "compass", "baro", "rangefinder")


@dataclass
class SensorInstant:
    """The sensors at one instant, drawn once for every node due then: the plant's row as the
    faults leave it, which of its measurements are fresh, and whether a range reading goes out."""
    t_us: int
    row: list[float]
    fresh: frozenset[str]
    send_range: bool


class SensorSource:
    """Draws the sensors for the nodes: the plant's models, the sensor faults, the GPS model."""

    def __init__(self, plant: Plant, faults: SensorFaults, gps: GpsModel) -> None:
        self.plant, self.faults, self.gps = plant, faults, gps
        self.vel_noise_m_s = plant.params.sensors.gps.vel_noise_m_s
        self.last_fix: GpsFix | None = None  # the fix last sent (None while the receiver is off)

    def instant(self, t_us: int) -> SensorInstant:
        row, fresh, send_range = self.faults.apply(self.plant.sense(t_us))
        return SensorInstant(t_us, row, fresh, send_range)

    def fix(self) -> GpsFix | None:
        """The next fix (once per GNSS period), None when the receiver is off."""
        self.last_fix = self.faults.apply_gps(self.gps.fix(self.plant.ground_truth()))
        return self.last_fix
