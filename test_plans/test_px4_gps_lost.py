"""Real PX4 loses its GPS in Position mode (HIL_GPS stops: a receiver unplugged, GPS-denied), and
its failsafe reaction is measured. Run with `--fc px4-sitl` (docs/wire.md).

Armed in Position on the take-off stand (COM_DISARM_PRFLT -1, so the landed vehicle is not
disarmed first), the bench stops sending HIL_GPS. EKF2 dead-reckons for EKF2_NOAID_TOUT, then
drops its position; PX4 must leave Position for Altitude (its failsafe's fallback for a
position mode without a position), stay armed, and not move the robot. The reaction is read from PX4's 1 Hz
HEARTBEAT, so its limits are EKF2_NOAID_TOUT, as PX4 reports it (less one GPS period: the
timeout runs from the last fix), to that plus 2 s.
"""
import pytest

from hil import Px4Mode, SensorFault, arm_when_ready, truth

pytestmark = [pytest.mark.hil, pytest.mark.firmware("px4")]

PREARM_CHECK = 0x10000000   # SYS_STATUS: MAV_SYS_STATUS_PREARM_CHECK
HEARTBEAT_S = 1.0


def test_px4_gps_lost(bench, vehicle, measure):
    bench.stand(0.0)
    bench.run_until(lambda: "SYS_STATUS" in vehicle.last
                    and vehicle.last["SYS_STATUS"].onboard_control_sensors_health & PREARM_CHECK, 60.0,
                    "PX4's pre-arm checks passing (SYS_STATUS)")
    vehicle.set_param("COM_DISARM_PRFLT", -1.0)
    noaid_s = vehicle.get_param("EKF2_NOAID_TOUT") * 1e-6
    arm_when_ready(bench, vehicle, Px4Mode.POSCTL, timeout_s=30.0)
    bench.run_until(lambda: vehicle.armed and vehicle.custom_mode == Px4Mode.POSCTL, 3.0, "armed in Position")
    bench.run_for(2.0)
    x0 = truth(bench).position_m

    lost = bench.inject(SensorFault("gps", "off"))
    t_lost = bench.time_s
    bench.run_until(lambda: vehicle.custom_mode != Px4Mode.POSCTL, 30.0, "PX4 leaving Position without GPS")
    # its timeout runs from the last fix, up to one GPS period before the loss; the HEARTBEAT adds up to 1 s
    last_fix_s = 1.0 / bench.params.sensors.gps.rate_hz
    measure("position_mode_left_after_s", bench.time_s - t_lost, "s", low=noaid_s - last_fix_s,
            high=noaid_s + 2 * HEARTBEAT_S)
    measure("fallback_is_altitude_mode", float(vehicle.custom_mode == Px4Mode.ALTCTL), "", low=1.0)
    bench.run_for(5.0)
    measure("armed_after_gps_loss", float(vehicle.armed), "", low=1.0)
    x1 = truth(bench).position_m
    measure("moved_m", sum((a - b) ** 2 for a, b in zip(x0, x1)) ** 0.5, "m", high=0.05)
    bench.end_fault(lost)
    measure("hil_gps_sent_while_lost", float(bench.sensor_faults.active.get("gps") is not None), "", high=0.0)
