"""Sensor and actuator faults, injected in the sim (never in the FC), as a real part fails:
the FC sees them only through what the sensors send and what the actuators do.

Sensors (`imu`, `mag`, `baro`, `range`), one fault each at a time:
- `off`: not updated. Its measurements leave the set of fresh ones `apply` returns (on the
  wire, their HIL_SENSOR `fields_updated` bits are cleared) and its values are zero; a
  rangefinder that is off sends no reading at all.
- `stuck`: the last value before the fault, repeated.
- `noise`: extra white noise of standard deviation `value` (SI units of the sensor), seeded.
- `bias`: `value` added to every axis.
Actuators: a propeller motor's thrust times a factor (`thrust_scale`), a tilt servo stuck at
its set-point when the fault began (`servo_stuck`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .physics import ActuatorCommand
from .sensors import SensorSample

SENSORS = ("imu", "mag", "baro", "range")
KINDS = ("off", "stuck", "noise", "bias")
# The measurements of a SensorSample that a sample can carry fresh (the rangefinder aside: it
# either sends a reading or not). A sensor that is off takes its own out of the fresh set.
MEASUREMENTS = frozenset({"accel", "gyro", "mag", "abs_pressure", "pressure_alt", "temperature"})
_MEASURES = {"imu": frozenset({"accel", "gyro"}), "mag": frozenset({"mag"}),
             "baro": frozenset({"abs_pressure", "pressure_alt"})}


@dataclass(frozen=True)
class ActiveSensorFault:
    kind: str
    value: float = 0.0


class SensorFaults:
    def __init__(self, seed: int) -> None:
        self.active: dict[str, ActiveSensorFault] = {}
        self._rng = np.random.default_rng(seed + 7919)  # a stream of its own: no fault, same noise as before
        self._last: SensorSample | None = None
        self._stuck: dict[str, SensorSample] = {}

    def set(self, sensor: str, kind: str | None, value: float = 0.0) -> None:
        if sensor not in SENSORS:
            raise ValueError(f"sensor fault: unknown sensor {sensor!r} (one of {', '.join(SENSORS)})")
        if kind is None:
            self.active.pop(sensor, None)
            self._stuck.pop(sensor, None)
            return
        if kind not in KINDS:
            raise ValueError(f"sensor fault: unknown kind {kind!r} (one of {', '.join(KINDS)})")
        self.active[sensor] = ActiveSensorFault(kind, float(value))
        if kind == "stuck" and self._last is not None:
            self._stuck[sensor] = self._last

    def apply(self, s: SensorSample) -> tuple[SensorSample, frozenset[str], bool]:
        """The sample as sent, the set of its fresh measurements (a subset of `MEASUREMENTS`),
        and whether a rangefinder reading goes out."""
        fresh, send_range = MEASUREMENTS, True
        if not self.active:
            self._last = s
            return s, fresh, send_range
        out = {}
        for sensor, f in self.active.items():
            if f.kind == "off":
                if sensor == "range":
                    send_range = False
                else:
                    fresh = fresh - _MEASURES[sensor]
                    out.update(_zero(sensor))
            elif f.kind == "stuck":
                ref = self._stuck.setdefault(sensor, self._last or s)
                out.update(_values(sensor, ref))
            else:
                cur = _values(sensor, s)
                for k, v in cur.items():
                    if v is None:
                        continue
                    n = len(v) if isinstance(v, tuple) else 1
                    extra = (self._rng.standard_normal(n) * f.value).tolist() if f.kind == "noise" else [f.value] * n
                    cur[k] = tuple(a + b for a, b in zip(v, extra)) if isinstance(v, tuple) else v + extra[0]
                out.update(cur)
        self._last = s
        return dataclasses.replace(s, **out), fresh, send_range


def _values(sensor: str, s: SensorSample) -> dict:
    if sensor == "imu":
        return {"accel_frd_m_s2": s.accel_frd_m_s2, "gyro_frd_rad_s": s.gyro_frd_rad_s}
    if sensor == "mag":
        return {"mag_frd_gauss": s.mag_frd_gauss}
    if sensor == "baro":
        return {"abs_pressure_hpa": s.abs_pressure_hpa, "pressure_alt_m": s.pressure_alt_m}
    return {"range_m": s.range_m}


def _zero(sensor: str) -> dict:
    if sensor == "imu":
        return {"accel_frd_m_s2": (0.0, 0.0, 0.0), "gyro_frd_rad_s": (0.0, 0.0, 0.0)}
    if sensor == "mag":
        return {"mag_frd_gauss": (0.0, 0.0, 0.0)}
    return {"abs_pressure_hpa": 0.0, "pressure_alt_m": 0.0}


@dataclass
class ActuatorFaults:
    thrust_scale: tuple[float, float] = (1.0, 1.0)
    servo_stuck: tuple[bool, bool] = (False, False)
    _held_tilt: list[float | None] = dataclasses.field(default_factory=lambda: [None, None])

    def apply(self, cmd: ActuatorCommand, last_tilt_rad: tuple[float, float]) -> ActuatorCommand:
        if not any(self.servo_stuck) and self.thrust_scale == (1.0, 1.0):  # no fault: every period
            self._held_tilt = [None, None]
            return cmd
        tilt = list(cmd.tilt_rad)
        for i in range(2):
            if self.servo_stuck[i]:
                if self._held_tilt[i] is None:
                    self._held_tilt[i] = last_tilt_rad[i]
                tilt[i] = self._held_tilt[i]  # type: ignore[assignment]
            else:
                self._held_tilt[i] = None
        return dataclasses.replace(cmd, thrust_n=(cmd.thrust_n[0] * self.thrust_scale[0],
                                                  cmd.thrust_n[1] * self.thrust_scale[1]), tilt_rad=tuple(tilt))
