"""The sim's side of the actuator interface: the normalised controls the plant takes.

An ESC, a servo and a motor driver turn a -1..1 or 0..1 signal into thrust, angle and voltage;
that arithmetic runs natively each period (sim_server/plant.py `Plant.actuate`, native/src/
plant.rs). The plant knows no wire: which HIL_ACTUATOR_CONTROLS channel (or SITL
output) carries which control is the glue's (hil/actuation.py, hil/sitl_json.py; docs/wire.md).
"""
from __future__ import annotations

from dataclasses import dataclass

@dataclass(frozen=True)
class PlantControls:
    """What the actuators are asked for, (left, right) each, in the drivers' own units:
    `throttle` 0..1 of the ESC, `tilt_units` -1..1 of the servo's range, `wheel_duty` -1..1 of
    the wheel driver's voltage. Out-of-range values are taken as given; `Plant.actuate`
    saturates them, as the drivers do."""
    throttle: tuple[float, float] = (0.0, 0.0)
    tilt_units: tuple[float, float] = (0.0, 0.0)
    wheel_duty: tuple[float, float] = (0.0, 0.0)
