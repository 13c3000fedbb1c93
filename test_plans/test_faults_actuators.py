"""An actuator fault in a hover (injected in the sim, docs/faults.md): the left motor loses
15 % of its thrust. The FC has no actuator monitor, so there is nothing to detect; the plan
asserts that the attitude loops absorb it (roll stays small, the scripted pilot holds the
height). A stuck tilt servo is not survivable for a bicopter (pitch and yaw both need the
tilts): tried here, it rolled past 45 deg within 4 s; no plan pretends otherwise."""
import math

import pytest

from bridges.mavlink_hil import Mode
from hil.pilot import AltitudePilot, roll_pitch_deg

pytestmark = pytest.mark.hil

HOVER_M = 1.0


def _hover(bench, vehicle, pilot, seconds):
    truth = lambda: bench.physics.ground_truth()
    with bench.trace(lambda b: (roll_pitch_deg(b.physics.ground_truth()), b.physics.ground_truth().position_m[2])) as tr:
        t0 = bench.physics.time_s
        while bench.physics.time_s - t0 < seconds:
            vehicle.set_sticks(throttle=pilot.throttle(truth(), HOVER_M), **pilot.stop_drift(truth()))
            bench.step()
    return tr


def test_faults_actuators(bench, vehicle, measure):
    bench.hold_at_pitch(0.0)
    bench.run_for(1.2)
    vehicle.set_mode(Mode.GROUND)
    vehicle.arm()
    bench.release()
    bench.run_for(0.5)
    pilot = AltitudePilot(hover_throttle=vehicle.get_param("TRANS_T_HOVER"),
                          angle_max_rad=vehicle.get_param("PILOT_ANGLE_MAX"))
    vehicle.set_mode(Mode.AERIAL)
    t0 = bench.physics.time_s
    while bench.physics.time_s - t0 < 3.0:  # the takeoff ramp through the transition
        vehicle.set_sticks(throttle=0.8 * (bench.physics.time_s - t0) / 3.0)
        bench.step()
    _hover(bench, vehicle, pilot, 4.0)
    assert vehicle.mode == Mode.AERIAL

    bench.inject_actuator_fault(thrust_scale=(0.85, 1.0))
    tr = _hover(bench, vehicle, pilot, 5.0)
    late = [x for t, x in tr if t >= tr[0][0] + 2.0]
    measure("weak_motor_max_roll_deg", max(abs(a[0]) for _, (a, _) in tr), "deg", high=15.0)
    measure("weak_motor_late_roll_deg", max(abs(a[0]) for a, _ in late), "deg", high=3.0)
    measure("weak_motor_height_error_m", max(abs(z - HOVER_M) for _, z in late), "m", high=0.3)

    assert vehicle.armed and vehicle.mode == Mode.AERIAL
