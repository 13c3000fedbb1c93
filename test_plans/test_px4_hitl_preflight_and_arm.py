"""Real PX4 in HITL over a serial port, in real time: HIL on, EKF2 aligned, the pre-arm checks
passing, armed in Stabilized with MANUAL_CONTROL, and disarmed again (`--fc px4-hitl`,
docs/hitl.md). The limits are ../shared/px4-hitl/README.md's figures with margin, counted from
the bench's first period (PX4 booted for about 1.2 s before it, to its first HEARTBEAT):
- EKF2's attitude at 3.1-3.8 s of PX4's boot (ekf2 starts 1 s after the first IMU sample);
- "Ready for takeoff" at 3.9-4.3 s;
- COMMAND_ACK 6 ms after the arm command, SAFETY_ARMED in HIL_ACTUATOR_CONTROLS after 8 ms.
The robot stands upright on the take-off stand; at zero throttle it never leaves it.
"""
import pytest

from hil import Px4Mode, px4_prearm_ok

pytestmark = [pytest.mark.hil, pytest.mark.firmware("px4"), pytest.mark.realtime]

HIL_ENABLED = 32           # MAV_MODE_FLAG_HIL_ENABLED, in HEARTBEAT.base_mode and HIL_ACTUATOR_CONTROLS.mode
SAFETY_ARMED = 128         # MAV_MODE_FLAG_SAFETY_ARMED
ESTIMATOR_ATTITUDE = 1     # ESTIMATOR_STATUS.flags: the attitude estimate is good
BOOT_LIMIT_S = 10.0        # README: aligned by 3.8 s of boot, ready by 4.3 s; twice that and more
ARM_LIMIT_S = 0.1          # README: armed in the stream 8 ms after the command; a period's grain and the queue's


def test_px4_hitl_preflight_and_arm(bench, vehicle, measure):
    bench.stand(0.0)
    link = bench.pacing
    bench.run_until(lambda: "HEARTBEAT" in vehicle.last and link.commands > 0, 10.0, "PX4's HEARTBEAT and commands")
    measure("heartbeat_hil_flag", vehicle.last["HEARTBEAT"].base_mode & HIL_ENABLED, "", low=HIL_ENABLED)
    measure("actuator_stream_hil_flag", link.last_mode & HIL_ENABLED, "", low=HIL_ENABLED)
    measure("autopilot", vehicle.autopilot, "", low=12, high=12)  # MAV_AUTOPILOT_PX4

    aligned_s = bench.run_until(lambda: "ESTIMATOR_STATUS" in vehicle.last
                                and vehicle.last["ESTIMATOR_STATUS"].flags & ESTIMATOR_ATTITUDE, 30.0,
                                "EKF2's attitude (ESTIMATOR_STATUS)")
    measure("ekf2_attitude_after_s", aligned_s, "s", high=BOOT_LIMIT_S)
    measure("preflight_ok_after_s", bench.time_s + px4_prearm_ok(bench, vehicle), "s", high=BOOT_LIMIT_S)

    vehicle.set_sticks(throttle=0.0)  # MANUAL_CONTROL: PX4 arms in a manual mode only with it
    vehicle.set_mode(Px4Mode.STABILIZED)
    t0 = bench.time_s
    vehicle.arm()
    bench.run_until(lambda: link.last_mode & SAFETY_ARMED, 1.0, "SAFETY_ARMED in HIL_ACTUATOR_CONTROLS")
    measure("armed_in_stream_after_s", bench.time_s - t0, "s", high=ARM_LIMIT_S)
    bench.run_until(lambda: vehicle.armed, 2.0, "armed (HEARTBEAT)")
    measure("motors_at_zero_throttle", max(link.last_controls[:2]), "1", high=0.2)
    measure("on_the_stand_armed", 1.0 if bench.on_stand else 0.0, "1", low=1.0)

    vehicle.disarm()
    bench.run_until(lambda: not link.last_mode & SAFETY_ARMED, 1.0, "disarmed in HIL_ACTUATOR_CONTROLS")
    bench.run_until(lambda: not vehicle.armed, 2.0, "disarmed (HEARTBEAT)")
    measure("disarmed_mode_hil_flag", link.last_mode & HIL_ENABLED, "", low=HIL_ENABLED)
