"""Real ArduCopter on DroneCAN: the left propeller's ESC node reboots in an ALT_HOLD hover
(0.5 s down, a brown-out's length). Run with `--fc ardupilot-sitl` (the plan adds `can=dronecan`).

A bicopter has no spare propeller: with one stopped it rolls over at once. ArduPilot has no
check on a DroneCAN ESC's presence (AP_DroneCAN keeps sending RawCommand to whoever listens),
so it learns of the loss only from the attitude: its crash check disarms once the attitude
error has stayed over 30 deg for 2 s while it lies still (ArduCopter crash_check.cpp, CRASH_CHECK_TRIGGER_SEC,
CRASH_CHECK_ANGLE_DEVIATION_DEG), "Crash: Disarming". The ESC itself is back after its reboot:
its esc.Status reaches ArduPilot's ESC telemetry again.
"""
import pytest

from hil import CanNodeFault, ardupilot_stream, ardupilot_take_off, attitude_deg, time_s

pytestmark = [pytest.mark.hil, pytest.mark.firmware("ardupilot"), pytest.mark.fc_options(can="dronecan")]

DOWN_S = 0.5
CRASH_ANGLE_DEG = 30.0          # CRASH_CHECK_ANGLE_DEVIATION_DEG
CRASH_TRIGGER_S = 2.0           # CRASH_CHECK_TRIGGER_SEC
SETTLE_S = 2.0                  # the count runs only once it lies still (acceleration under 3 m/s^2):
                                # the fall from 1 m and the tumble come first (3.5 s seen in all)


def test_ardupilot_dronecan_esc_reset(bench, vehicle, measure):
    ardupilot_take_off(bench, vehicle, measure)
    ardupilot_stream(vehicle, {"ESC_TELEMETRY_1_TO_4": 10.0})
    bench.run_for(2.0)
    texts = len(vehicle.status_texts)
    t0 = time_s(bench)
    bench.inject(CanNodeFault("thrust_left", "reset", down_s=DOWN_S))
    trace = bench.run_for(8.0, lambda b: (attitude_deg(b), vehicle.armed,
                                          vehicle.last["ESC_TELEMETRY_1_TO_4"].rpm[0]))
    over = next((t for t, (a, _, _) in trace if a > CRASH_ANGLE_DEG), None)
    assert over is not None, "the vehicle kept its attitude with one propeller stopped"
    measure("attitude_past_30deg_after_s", over - t0, "s", high=DOWN_S)
    disarmed = next((t for t, (_, armed, _) in trace if not armed), None)
    assert disarmed is not None, "ArduPilot did not disarm the crashed vehicle within 8 s"
    measure("crash_disarm_after_30deg_s", disarmed - over, "s", low=CRASH_TRIGGER_S,
            high=CRASH_TRIGGER_S + SETTLE_S)
    crash = [t for t in vehicle.status_texts[texts:] if t.startswith("Crash: Disarming")]
    measure("crash_check_disarms", len(crash), "count", low=1, high=1)
    esc_texts = [t for t in vehicle.status_texts[texts:] if "ESC" in t or "DroneCAN" in t]
    measure("esc_loss_reports", len(esc_texts), "count", high=0)
    back = [rpm for t, (_, armed, rpm) in trace if t > t0 + DOWN_S + 0.5 and armed and rpm > 0]
    measure("esc_telemetry_back_while_armed", len(back), "samples", low=1)
