"""The sim's side of the actuator interface: normalised FC outputs -> physical set-points.

This is where an ESC, a servo and a motor driver turn a -1..1 or 0..1 signal into thrust,
angle and voltage. Channel map in bridges.mavlink_hil and docs/wire.md.
"""
from __future__ import annotations

from bridges import mavlink_hil as hil

from .physics import ActuatorCommand
from .vehicle import VehicleParams


class ActuatorMap:
    def __init__(self, params: VehicleParams) -> None:
        self._thrust_max = params.propeller.thrust_max_n
        self._tilt_range = params.servo.range_rad
        self._volt_max = params.wheel_motor.voltage_max_v
        self._v_ref = params.power.thrust_reference_voltage_v

    def command(self, controls: list[float], battery_v: float | None = None) -> ActuatorCommand:
        """Throttle u gives thrust T_max (u V / V_ref)^2: thrust ~ rotor speed^2, and the speed
        follows the ESC's duty times the pack voltage V (estimate; V = V_ref if not given).
        Wheel drivers get duty times the driver's voltage, the pack clamped to the motor rating."""
        clamp = lambda v, lo, hi: lo if v < lo else hi if v > hi else v
        t = [clamp(controls[c], 0.0, 1.0) for c in hil.CH_THRUST]
        s = [clamp(controls[c], -1.0, 1.0) for c in hil.CH_TILT]
        w = [clamp(controls[c], -1.0, 1.0) for c in hil.CH_WHEEL]
        scale = 1.0 if battery_v is None else (battery_v / self._v_ref) ** 2
        volt = self._volt_max if battery_v is None else min(self._volt_max, battery_v)
        return ActuatorCommand(
            thrust_n=(self._thrust_max * scale * t[0] * t[0], self._thrust_max * scale * t[1] * t[1]),
            tilt_rad=(s[0] * self._tilt_range, s[1] * self._tilt_range),
            wheel_voltage_v=(w[0] * volt, w[1] * volt),
        )
