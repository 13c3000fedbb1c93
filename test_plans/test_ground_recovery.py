"""Ground mode recovers from a large disturbance (paper section IV-C, Fig. "balancebot").

The robot is held on its wheels at about -20 deg pitch, the controller is started in ground
mode, and the robot is let go. The paper: the pitch overshoots once, then stays near 0 deg.
All figures are measured from sim ground truth, not from what the FC believes.

Also, not from the paper: in the steady balance the wheel torque must not buzz. Its part above
5 Hz (the balance itself is below 2 Hz) stays under 1 % of the motor's stall torque: more is a
motor a driver hears and current it wastes.
"""
import pytest

from hil import Mode, hf_rms, overshoot, pitch_deg, rms, settle_time_s, stand_up_and_arm, time_s, truth, window

pytestmark = pytest.mark.hil

RELEASE_PITCH_DEG = -20.0   # paper: "an initial pitch angle of around -20 deg"
BAND_DEG = 3.0              # "near 0 deg"
SETTLE_LIMIT_S = 3.0
STEADY_RMS_LIMIT_DEG = 3.0
RUN_S = 10.0
STEADY_WINDOW_S = 5.0
BUZZ_ABOVE_HZ = 5.0
WHEEL_STALL_TORQUE_NM = 1.37  # fixtures/vehicles/doublebee.toml [wheels]


def test_ground_recovery(bench, vehicle, measure):
    # held still at -20 deg while the FC calibrates its gyros and settles its attitude, armed, let go
    stand_up_and_arm(bench, vehicle, Mode.GROUND, pitch_deg=RELEASE_PITCH_DEG)
    t_release = time_s(bench)
    trace = bench.run_for(RUN_S, probe=lambda b: (pitch_deg(b), truth(b).wheel_torque_nm))
    t = [ti for ti, _ in trace]
    pitch = [p for _, (p, _) in trace]

    measure("settle_time_s", settle_time_s(t, pitch, BAND_DEG, t0=t_release), "s", high=SETTLE_LIMIT_S)
    measure("overshoot_deg", overshoot(pitch, RELEASE_PITCH_DEG), "deg", high=abs(RELEASE_PITCH_DEG))
    measure("steady_pitch_rms_deg", rms(window(t, pitch, t[-1] - STEADY_WINDOW_S)), "deg",
            high=STEADY_RMS_LIMIT_DEG)
    steady = [(ti, tq) for ti, (_, tq) in trace if ti >= t[-1] - STEADY_WINDOW_S]
    measure("wheel_torque_buzz_rms_nm", max(hf_rms([ti for ti, _ in steady], [tq[i] for _, tq in steady], BUZZ_ABOVE_HZ)
                                            for i in (0, 1)), "N m", high=0.01 * WHEEL_STALL_TORQUE_NM)
    assert vehicle.mode == Mode.GROUND and vehicle.armed, "the FC left ground mode during the plan"
