"""The glue between the wire's actuator channels and the plant's controls.

HIL_ACTUATOR_CONTROLS.controls[] carries the FC's outputs by the channel map in
bridges.mavlink_hil (`CH_THRUST`, `CH_TILT`, `CH_WHEEL`; docs/wire.md); the plant takes
`sim_server.actuators.PlantControls`. Neither layer knows the other, so the mapping lives here.
"""
from __future__ import annotations

from typing import Sequence

from bridges import mavlink_hil as hil
from sim_server.actuators import PlantControls


def hil_throttle(controls: Sequence[float]) -> tuple[float, float]:
    """The propellers' throttles (left, right) of HIL_ACTUATOR_CONTROLS.controls[], as sent."""
    return controls[hil.CH_THRUST[0]], controls[hil.CH_THRUST[1]]


def plant_controls(controls: Sequence[float]) -> PlantControls:
    """HIL_ACTUATOR_CONTROLS.controls[] (at least 6 channels) -> the plant's controls, values
    as sent (the actuator map saturates them)."""
    return PlantControls(
        throttle=hil_throttle(controls),
        tilt_units=(controls[hil.CH_TILT[0]], controls[hil.CH_TILT[1]]),
        wheel_duty=(controls[hil.CH_WHEEL[0]], controls[hil.CH_WHEEL[1]]),
    )
