"""Actuator faults in a hover (injected in the sim, docs/faults.md).

1. The left motor loses 15 % of its thrust. The FC has no motor monitor, so there is nothing
   to detect; the attitude loops must absorb it (roll stays small, the scripted pilot holds
   the height).
2. Then the left tilt servo sticks where it is. The FC's servo monitor compares each servo's
   actuator.Status angle with where its command should have taken it (slew-rate model) and
   must name the stuck servo within a second and start the landing failsafe, with no false
   alarm before (takeoff, transition and hover all move the servos). A stuck tilt servo is
   not survivable for a bicopter (pitch and yaw both need the tilts): it still ends on the
   ground lying flat, and no limit here pretends otherwise."""

import pytest

from hil import ActuatorFault, AltitudePilot, Mode, roll_pitch_deg, stand_up_and_arm, time_s, truth

pytestmark = pytest.mark.hil

HOVER_M = 1.0


def _hover(bench, vehicle, pilot, seconds):
    with bench.trace(lambda b: (roll_pitch_deg(truth(b)), truth(b).position_m[2])) as tr:
        t0 = time_s(bench)
        while time_s(bench) - t0 < seconds:
            vehicle.set_sticks(throttle=pilot.throttle(truth(bench), HOVER_M), **pilot.stop_drift(truth(bench)))
            bench.step()
    return tr


def test_faults_actuators(bench, vehicle, measure):
    stand_up_and_arm(bench, vehicle)
    bench.run_for(0.5)
    pilot = AltitudePilot(hover_throttle=vehicle.get_param("TRANS_T_HOVER"),
                          angle_max_rad=vehicle.get_param("PILOT_ANGLE_MAX"))
    vehicle.set_mode(Mode.AERIAL)
    t0 = time_s(bench)
    while time_s(bench) - t0 < 3.0:  # the takeoff ramp through the transition
        vehicle.set_sticks(throttle=0.8 * (time_s(bench) - t0) / 3.0)
        bench.step()
    _hover(bench, vehicle, pilot, 4.0)
    assert vehicle.mode == Mode.AERIAL

    weak = bench.inject(ActuatorFault(thrust_scale=(0.85, 1.0)))
    tr = _hover(bench, vehicle, pilot, 5.0)
    late = [x for t, x in tr if t >= tr[0][0] + 2.0]
    measure("weak_motor_max_roll_deg", max(abs(a[0]) for _, (a, _) in tr), "deg", high=15.0)
    measure("weak_motor_late_roll_deg", max(abs(a[0]) for a, _ in late), "deg", high=3.0)
    measure("weak_motor_height_error_m", max(abs(z - HOVER_M) for _, z in late), "m", high=0.3)

    assert vehicle.armed and vehicle.mode == Mode.AERIAL

    bench.end_fault(weak)  # the motor is whole again
    _hover(bench, vehicle, pilot, 1.0)
    measure("servo_false_alarms", sum("stuck" in t for t in vehicle.status_texts), "count", high=0)
    n = len(vehicle.status_texts)
    t0 = time_s(bench)
    bench.inject(ActuatorFault(servo_stuck=(True, False)))
    node = bench.params.can.tilt_left_node
    stuck = lambda: any(f"Servo 0 (node {node}) stuck" in t for t in vehicle.status_texts[n:])
    while not stuck() and time_s(bench) - t0 < 2.0:
        _hover(bench, vehicle, pilot, 0.0025)
    measure("stuck_servo_named_after_s", time_s(bench) - t0, "s",
            low=vehicle.get_param("SRV_MON_TIME"), high=1.0)
    measure("attitude_at_detection_deg", max(abs(a) for a in roll_pitch_deg(truth(bench))), "deg")
    bench.run_until(lambda: any("Failsafe: tilt servo stuck" in t for t in vehicle.status_texts[n:]), 0.01,
                    "the landing failsafe")
