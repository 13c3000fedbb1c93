"""Sensor and actuator faults, injected in the sim (never in the FC), as a real part fails:
the FC sees them only through what the sensors send and what the actuators do.

Sensors (`imu`, `mag`, `baro`, `range`, `gps`), one fault each at a time:
- `off`: not updated. Its measurements leave the set of fresh ones `apply` returns (on the
  wire, their HIL_SENSOR `fields_updated` bits are cleared) and its values are zero; a
  rangefinder that is off sends no reading at all, nor a GPS receiver a fix (GPS-denied).
- `stuck`: the last value before the fault, repeated (the GPS: its last fix's position).
- `noise`: extra white noise of standard deviation `value` (SI units of the sensor: m for the
  GPS's horizontal position), seeded.
- `bias`: `value` added to every axis (the GPS: `value` m north, a walked-off position).
Sensor faults act on the plant's flat sensor row (sim_server/plant.py SENSOR_LAYOUT), the GPS's
on its fix (`apply_gps`).
Actuator faults (a propeller motor's thrust times a factor, a tilt servo stuck at its set-point
when the fault began) act in the plant's drivers: `Plant.set_actuator_faults`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # for annotations: the fault layer loads no MuJoCo (`from hil import SensorFault`)
    from .gps import GpsFix
from .sensors import Row

SENSORS = ("imu", "mag", "baro", "range", "gps")
KINDS = ("off", "stuck", "noise", "bias")
# The measurements a sample can carry fresh (the rangefinder aside: it either sends a reading
# or not). A sensor that is off takes its own out of the fresh set.
MEASUREMENTS = frozenset({"accel", "gyro", "mag", "abs_pressure", "pressure_alt", "temperature"})
_MEASURES = {"imu": frozenset({"accel", "gyro"}), "mag": frozenset({"mag"}),
             "baro": frozenset({"abs_pressure", "pressure_alt"})}
# each sensor's fields in the plant's sensor row, in the order their extra noise is drawn
_one = lambda i: slice(i, i + 1)
_FIELDS = {"imu": (Row.ACCEL, Row.GYRO), "mag": (Row.MAG,), "baro": (_one(Row.PRESSURE), _one(Row.PRESSURE_ALT)),
           "range": (_one(Row.RANGE),)}


@dataclass(frozen=True)
class ActiveSensorFault:
    kind: str
    value: float = 0.0


class SensorFaults:
    def __init__(self, seed: int) -> None:
        self.active: dict[str, ActiveSensorFault] = {}
        self._rng = np.random.default_rng(seed + 7919)  # a stream of its own: no fault, same noise as before
        self._last: list[float] | None = None
        self._stuck: dict[str, list[float]] = {}
        self._last_fix: GpsFix | None = None
        self._stuck_fix: GpsFix | None = None

    def set(self, sensor: str, kind: str | None, value: float = 0.0) -> None:
        if sensor not in SENSORS:
            raise ValueError(f"sensor fault: unknown sensor {sensor!r} (one of {', '.join(SENSORS)})")
        if kind is None:
            self.active.pop(sensor, None)
            self._stuck.pop(sensor, None)
            if sensor == "gps":
                self._stuck_fix = None
            return
        if kind not in KINDS:
            raise ValueError(f"sensor fault: unknown kind {kind!r} (one of {', '.join(KINDS)})")
        self.active[sensor] = ActiveSensorFault(kind, float(value))
        if kind == "stuck" and sensor == "gps":
            self._stuck_fix = self._last_fix
        elif kind == "stuck" and self._last is not None:
            self._stuck[sensor] = self._last

    def apply_gps(self, fix: GpsFix) -> GpsFix | None:
        """The GPS fix as sent, or None when none goes out (the receiver off)."""
        f = self.active.get("gps")
        last, self._last_fix = self._last_fix, fix
        if f is None:
            return fix
        if f.kind == "off":
            return None
        if f.kind == "stuck":
            if self._stuck_fix is None:
                self._stuck_fix = last or fix
            s = self._stuck_fix
            return dataclasses.replace(fix, lat_deg=s.lat_deg, lon_deg=s.lon_deg, alt_m=s.alt_m)
        if f.kind == "noise":
            n = self._rng.standard_normal(2) * f.value
            return fix.moved(float(n[0]), float(n[1]))
        return fix.moved(f.value, 0.0)

    def apply(self, row: list[float]) -> tuple[list[float], frozenset[str], bool]:
        """The sensor row as sent (a new list when a fault acts), the set of its fresh
        measurements (a subset of `MEASUREMENTS`), and whether a rangefinder reading goes out."""
        fresh, send_range = MEASUREMENTS, True
        if not self.active:
            self._last = row
            return row, fresh, send_range
        out = list(row)
        for sensor, f in self.active.items():
            if sensor == "gps":  # its fix, not the row: apply_gps
                continue
            if f.kind == "off":
                if sensor == "range":
                    send_range = False
                else:
                    fresh = fresh - _MEASURES[sensor]
                    for sl in _FIELDS[sensor]:
                        out[sl] = [0.0] * (sl.stop - sl.start)
            elif f.kind == "stuck":
                ref = self._stuck.setdefault(sensor, self._last or row)
                for sl in _FIELDS[sensor]:
                    out[sl] = ref[sl]
            else:
                for sl in _FIELDS[sensor]:
                    n = sl.stop - sl.start
                    if n == 1 and math.isnan(row[sl.start]):
                        continue  # no range reading: nothing to disturb
                    extra = (self._rng.standard_normal(n) * f.value).tolist() if f.kind == "noise" else [f.value] * n
                    out[sl] = [a + b for a, b in zip(row[sl], extra)]
        self._last = row
        return out, fresh, send_range
