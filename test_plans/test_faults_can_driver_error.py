"""A wheel driver trips while balancing (an over-current fault: the node keeps talking, says
health ERROR, counts errors in esc.Status and drives nothing). The FC must notice from the
node's own report within one esc.Status period, say which node and why, disarm (a balance
bot cannot stand on one wheel), and then refuse to arm or to enter another ground mode.
Measured from the FC's STATUSTEXT, HEARTBEAT and COMMAND_ACKs on the GCS link."""
import pytest

from hil import CanNodeFault, MavCmd, MavResult, Mode, period_s, stand_up_and_arm, time_s

pytestmark = pytest.mark.hil


def test_faults_can_driver_error(bench, vehicle, measure):
    stand_up_and_arm(bench, vehicle)
    bench.run_for(2.0)
    period = period_s(bench)
    node = bench.params.can.wheel_left_node
    status_period_s = 1.0 / bench.params.can.status_rate_hz
    n = len(vehicle.status_texts)
    t0 = time_s(bench)
    bench.inject(CanNodeFault("wheel_left", "error"))
    bench.run_until(lambda: any(f"CAN node {node} reports" in t and "disarming" in t for t in vehicle.status_texts[n:]),
                    1.0, "the FC reporting the driver's error")
    measure("driver_error_reported_after_s", time_s(bench) - t0, "s", high=status_period_s + 2 * period)
    bench.run_until(lambda: not vehicle.armed, 0.1, "disarm after the driver's error")
    measure("disarmed_after_s", time_s(bench) - t0, "s", high=status_period_s + 3 * period)
    bench.hold_at_pitch(0.0)  # a hand catches it
    bench.run_for(0.5)
    m = len(vehicle.status_texts)
    arm = vehicle.try_command(MavCmd.COMPONENT_ARM_DISARM, 1)
    mode = vehicle.try_set_mode(Mode.DECOUPLED)
    why = vehicle.status_texts[m:]
    measure("arm_refused", float(arm == MavResult.DENIED and "Arm: a wheel driver has failed" in why), "1",
            low=1.0)
    measure("decoupled_refused", float(mode == MavResult.DENIED
                                       and "DECOUPLED: a wheel driver has failed" in why), "1", low=1.0)
    measure("still_disarmed", float(not vehicle.armed), "1", low=1.0)
