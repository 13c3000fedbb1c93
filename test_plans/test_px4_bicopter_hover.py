"""Real PX4 flies DoubleBee's aerial mode: take-off from the stand in Position mode, a 15 s hover
at 1 m, PX4's LAND back onto the stand, disarmed by its land detector. Run with `--fc px4-sitl`
(docs/wire.md). The flight is `px4_hover_from_stand` (hil/plans/px4_flights.py), flown the same
in HITL by test_px4_hitl_bicopter_hover.py.

The airframe is fixtures/px4/doublebee_bicopter.params: PX4's control allocation for a
multirotor with tilting rotors (CA_AIRFRAME 8), two rotors on the axle's line, each on a tilt
servo that pitches and yaws (CA_SV_TLn_CT 3): a bicopter, as the paper's aerial mode flies it.
Roll is differential thrust, pitch common tilt, yaw differential tilt. Its outputs drive the
model through fixtures/px4/doublebee_bicopter_outputs.toml. Measured from the sim's ground truth
with the aerial plan's limits (test_aerial_takeoff_hover_land.py, as the ArduPilot plan):
altitude within 0.2 m, attitude within 15 deg while moving and 3 deg in the hover. In Position
mode PX4 holds where its GPS says it is, and a receiver's error wanders (0.3 m std, 30 s
correlation, the vehicle file's), so the hover stays within 5 of its std (1.5 m) of where it took
off: a working position loop wandered 0.37-0.78 m over seeds 1-6; without one (Altitude mode) it drifted 10 m
in 20 s.
"""
import pytest

from hil import px4_hover_from_stand

pytestmark = [pytest.mark.hil, pytest.mark.firmware("px4")]


def test_px4_bicopter_hover(bench, vehicle, measure):
    px4_hover_from_stand(bench, vehicle, measure)
