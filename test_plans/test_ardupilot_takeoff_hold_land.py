"""Real ArduCopter (BiCopter frame) flies the DoubleBee model: take-off from the stand, ALT_HOLD
at 1 m for 15 s, LAND back onto the stand (docs/sitl.md). Run with `--fc ardupilot-sitl`.

ArduPilot's own firmware, built for SITL, runs its own estimator on the bench's IMU and pose
over its JSON backend; the plan drives it as a pilot does, with MANUAL_CONTROL sticks on its
own MAVLink port. Everything is measured from the sim's ground truth, with the aerial plan's
limits (test_aerial_takeoff_hover_land.py): hover within 0.2 m, attitude excursions within 15
deg, stick tracking within 3 deg. The landing must end in ArduPilot's land detector disarming
it, not its crash check. The same flight on DroneCAN: test_ardupilot_dronecan_takeoff_hold_land.py.
"""
import pytest

from hil import ardupilot_hold, ardupilot_land, ardupilot_take_off

pytestmark = [pytest.mark.hil, pytest.mark.firmware("ardupilot")]


def test_ardupilot_takeoff_hold_land(bench, vehicle, measure):
    ardupilot_take_off(bench, vehicle, measure)
    ardupilot_hold(bench, vehicle, measure)
    ardupilot_land(bench, vehicle, measure)
