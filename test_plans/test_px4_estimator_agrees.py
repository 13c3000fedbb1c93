"""Real PX4's estimator (EKF2) judges the bench's sensor models: a hand carries the robot
through roll and pitch of +-30 deg and a quarter yaw turn, and PX4's ATTITUDE, from its own
ground-station port, must agree with the sim's truth: roll and pitch within 1 deg once each
pose is held, the yaw turn and the heading within 5 deg. A unit, frame or sign error in the IMU, the
magnetometer, the barometer or HIL_GPS fails it. Run with `--fc px4-sitl` (docs/wire.md).

PX4 reports aviation angles (body FRD -> world NED); the truth is body FLU -> world NWU, so
roll agrees as it is, and pitch and yaw change sign. Without HIL_GPS, EKF2's only aiding is a
zero-velocity guess, and a carried 30 deg roll settled 2.4 deg off; with it, within 0.2 deg.
"""
import math

import pytest

from hil import roll_pitch_deg, truth

pytestmark = [pytest.mark.hil, pytest.mark.firmware("px4")]

ANGLE_LIMIT_DEG = 1.0
YAW_LIMIT_DEG = 5.0
MOVE_S = 2.0
HOLD_S = 4.0
POSES_DEG = [(30, 0), (-30, 0), (0, 30), (0, -30), (0, 0)]   # roll, pitch (the truth's signs)


def _yaw_deg(b) -> float:
    w, x, y, z = truth(b).quat_wxyz
    return math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def test_px4_estimator_agrees(bench, vehicle, measure):
    bench.hold_at_pitch(0.0)
    # PX4 boots while the sim runs free, for as long as its boot takes in wall time
    bench.run_until(lambda: vehicle.heartbeats > 0, 60.0, "PX4's HEARTBEAT on its ground-station port")
    bench.run_for(8.0)  # EKF2 aligns its tilt and heading and takes GPS
    bench.carry(0.0, 0.0, 0.0, 0.6, MOVE_S)  # up off the floor, level
    bench.run_for(HOLD_S)
    worst_roll = worst_pitch = 0.0
    for roll, pitch in POSES_DEG:
        bench.carry(math.radians(roll), math.radians(pitch), 0.0, 0.6, MOVE_S)
        bench.run_for(HOLD_S)
        r, p = roll_pitch_deg(truth(bench))
        att = vehicle.attitude
        worst_roll = max(worst_roll, abs(math.degrees(att.roll_rad) - r))
        worst_pitch = max(worst_pitch, abs(-math.degrees(att.pitch_rad) - p))
    measure("roll_error_deg", worst_roll, "deg", high=ANGLE_LIMIT_DEG)
    measure("pitch_error_deg", worst_pitch, "deg", high=ANGLE_LIMIT_DEG)

    yaw0_truth, yaw0_px4 = _yaw_deg(bench), -math.degrees(vehicle.attitude.yaw_rad)
    bench.carry(0.0, 0.0, math.radians(90.0), 0.6, 4.0)
    bench.run_for(HOLD_S)
    turned_truth = _yaw_deg(bench) - yaw0_truth
    turned_px4 = -math.degrees(vehicle.attitude.yaw_rad) - yaw0_px4
    err = (turned_px4 - turned_truth + 180.0) % 360.0 - 180.0
    measure("yaw_turn_truth_deg", turned_truth, "deg", low=85.0, high=95.0)
    measure("yaw_turn_error_deg", abs(err), "deg", high=YAW_LIMIT_DEG)
    # the heading itself: PX4 corrects its magnetometer by the declination of the world magnetic
    # model at the GPS position, which the vehicle file's field matches (Zurich, 2.7 deg east)
    heading = (-math.degrees(vehicle.attitude.yaw_rad) - _yaw_deg(bench) + 180.0) % 360.0 - 180.0
    measure("heading_error_deg", abs(heading), "deg", high=YAW_LIMIT_DEG)
