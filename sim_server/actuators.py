"""The sim's side of the actuator interface: normalised plant controls -> physical set-points.

This is where an ESC, a servo and a motor driver turn a -1..1 or 0..1 signal into thrust,
angle and voltage. The plant knows no wire: which HIL_ACTUATOR_CONTROLS channel (or SITL
output) carries which control is the glue's (hil/actuation.py, hil/sitl_json.py; docs/wire.md).
"""
from __future__ import annotations

from dataclasses import dataclass

from .physics import ActuatorCommand
from .vehicle import VehicleParams


@dataclass(frozen=True)
class PlantControls:
    """What the actuators are asked for, (left, right) each, in the drivers' own units:
    `throttle` 0..1 of the ESC, `tilt_units` -1..1 of the servo's range, `wheel_duty` -1..1 of
    the wheel driver's voltage. Out-of-range values are taken as given; `ActuatorMap.command`
    saturates them, as the drivers do."""
    throttle: tuple[float, float] = (0.0, 0.0)
    tilt_units: tuple[float, float] = (0.0, 0.0)
    wheel_duty: tuple[float, float] = (0.0, 0.0)


class ActuatorMap:
    def __init__(self, params: VehicleParams) -> None:
        self._thrust_max = params.propeller.thrust_max_n
        self._tilt_range = params.servo.range_rad
        self._volt_max = params.wheel_motor.voltage_max_v
        self._v_ref = params.power.thrust_reference_voltage_v

    def command(self, controls: PlantControls, battery_v: float | None = None) -> ActuatorCommand:
        """Throttle u gives thrust T_max (u V / V_ref)^2: thrust ~ rotor speed^2, and the speed
        follows the ESC's duty times the pack voltage V (estimate; V = V_ref if not given).
        Wheel drivers get duty times the driver's voltage, the pack clamped to the motor rating."""
        clamp = lambda v, lo, hi: lo if v < lo else hi if v > hi else v
        t = [clamp(v, 0.0, 1.0) for v in controls.throttle]
        s = [clamp(v, -1.0, 1.0) for v in controls.tilt_units]
        w = [clamp(v, -1.0, 1.0) for v in controls.wheel_duty]
        scale = 1.0 if battery_v is None else (battery_v / self._v_ref) ** 2
        volt = self._volt_max if battery_v is None else min(self._volt_max, battery_v)
        return ActuatorCommand(
            thrust_n=(self._thrust_max * scale * t[0] * t[0], self._thrust_max * scale * t[1] * t[1]),
            tilt_rad=(s[0] * self._tilt_range, s[1] * self._tilt_range),
            wheel_voltage_v=(w[0] * volt, w[1] * volt),
        )
