"""Real PX4 in HITL flies DoubleBee's aerial mode over a serial port, in real time: the SITL
hover plan's flight (`px4_hover_from_stand`: take-off from the stand in Position mode, 15 s at
1 m, PX4's LAND back onto the stand) with the same limits (altitude 0.2 m, position 1.5 m,
roll and pitch 3 deg), flown by the Cube's code path: HIL_SENSOR at 250 Hz, PX4's commands
streamed at its own 200 Hz, the latest applied each period (`--fc px4-hitl`, docs/hitl.md).
"""
import pytest

from hil import px4_hover_from_stand

pytestmark = [pytest.mark.hil, pytest.mark.firmware("px4"), pytest.mark.realtime]


def test_px4_hitl_bicopter_hover(bench, vehicle, measure):
    px4_hover_from_stand(bench, vehicle, measure)
