"""The GPS receiver model: a fix from the true position and velocity, with noise.

The world's origin sits at the vehicle file's home (latitude, longitude, altitude); world NWU
metres become WGS-84 degrees on a local tangent plane (ample for a bench's few hundred metres).
Its noise has a random stream of its own (seed + seed_offset + GPS_STREAM), so the other
sensors draw what they always drew. Plant terms only: which wire carries the fix is not known here.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .physics import GroundTruth
from .vehicle import VehicleParams

EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial
GPS_STREAM = 7919


@dataclass(frozen=True)
class GpsFix:
    lat_deg: float
    lon_deg: float
    alt_m: float                            # above mean sea level
    vel_ned_m_s: tuple[float, float, float]
    eph_m: float                            # horizontal accuracy (1 sigma)
    epv_m: float
    satellites: int
    fix_type: int                           # 3: 3-D fix

    def moved(self, north_m: float, east_m: float) -> "GpsFix":
        """The same fix with its position moved by metres on the local tangent plane."""
        lat = self.lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return dataclasses.replace(self, lat_deg=lat, lon_deg=lon)


class GpsModel:
    """Fixes at the GPS's rate. The position error is a first-order Gauss-Markov process per axis
    (std noise_m, noise_alt_m; correlation time noise_correlation_s), as a receiver's error
    wanders; the velocity error is white."""

    def __init__(self, params: VehicleParams, seed: int) -> None:
        self.p = g = params.sensors.gps
        self._rng = np.random.default_rng(seed + params.sensors.seed_offset + GPS_STREAM)
        self._keep = math.exp(-1.0 / (g.rate_hz * g.noise_correlation_s))  # of the error, fix to fix
        self._std = np.array([g.noise_m, g.noise_m, g.noise_alt_m])
        self._error = self._rng.standard_normal(3) * self._std  # north, east, up: stationary from the start

    def fix(self, gt: GroundTruth) -> GpsFix:
        """The next fix (call once per fix period)."""
        g = self.p
        n = self._rng.standard_normal(6)
        self._error = self._keep * self._error + math.sqrt(1.0 - self._keep ** 2) * self._std * n[:3]
        north = gt.position_m[0] + self._error[0]
        east = -gt.position_m[1] + self._error[1]
        up = gt.position_m[2] + self._error[2]
        lat, lon, alt = self.geodetic(north, east, up)
        vx, vy, vz = gt.velocity_m_s
        vel = (vx + n[3] * g.vel_noise_m_s, -vy + n[4] * g.vel_noise_m_s, -vz + n[5] * g.vel_noise_m_s)
        return GpsFix(lat, lon, alt, vel, g.noise_m, g.noise_alt_m, g.satellites, 3)

    def true_position(self, gt: GroundTruth) -> tuple[float, float, float]:
        """Where the vehicle truly is: latitude, longitude (deg) and altitude above sea level (m),
        without the receiver's noise (ground truth for a firmware's log, never a fix)."""
        x, y, z = gt.position_m
        return self.geodetic(x, -y, z)

    def geodetic(self, north_m: float, east_m: float, up_m: float) -> tuple[float, float, float]:
        """Metres from home on the local tangent plane -> degrees and metres above sea level."""
        g = self.p
        lat = g.home_lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
        lon = g.home_lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(g.home_lat_deg))))
        return lat, lon, g.home_alt_m + up_m
