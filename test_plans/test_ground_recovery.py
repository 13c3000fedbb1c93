"""Ground mode recovers from a large disturbance (paper section IV-C, Fig. "balancebot").

The robot is held on its wheels at about -20 deg pitch, the controller is started in ground
mode, and the robot is let go. The paper: the pitch overshoots once, then stays near 0 deg.
All figures are measured from sim ground truth, not from what the FC believes.
"""
import pytest

from hil import Mode, overshoot, pitch_deg, rms, settle_time_s, stand_up_and_arm, time_s, window

pytestmark = pytest.mark.hil

RELEASE_PITCH_DEG = -20.0   # paper: "an initial pitch angle of around -20 deg"
BAND_DEG = 3.0              # "near 0 deg"
SETTLE_LIMIT_S = 3.0
STEADY_RMS_LIMIT_DEG = 3.0
RUN_S = 10.0
STEADY_WINDOW_S = 5.0


def test_ground_recovery(bench, vehicle, measure):
    # held still at -20 deg while the FC calibrates its gyros and settles its attitude, armed, let go
    stand_up_and_arm(bench, vehicle, Mode.GROUND, pitch_deg=RELEASE_PITCH_DEG)
    t_release = time_s(bench)
    trace = bench.run_for(RUN_S, probe=pitch_deg)
    t = [ti for ti, _ in trace]
    pitch = [p for _, p in trace]

    measure("settle_time_s", settle_time_s(t, pitch, BAND_DEG, t0=t_release), "s", high=SETTLE_LIMIT_S)
    measure("overshoot_deg", overshoot(pitch, RELEASE_PITCH_DEG), "deg", high=abs(RELEASE_PITCH_DEG))
    measure("steady_pitch_rms_deg", rms(window(t, pitch, t[-1] - STEADY_WINDOW_S)), "deg",
            high=STEADY_RMS_LIMIT_DEG)
    assert vehicle.mode == Mode.GROUND and vehicle.armed, "the FC left ground mode during the plan"
