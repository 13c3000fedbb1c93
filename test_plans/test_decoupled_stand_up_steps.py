"""Decoupled mode: pitch steps 30 deg apart from lying flat (paper section IV-D, step commands).

Paper: the commands are reached and held; rising (towards upright) is slower with no
overshoot, descending (towards lying flat) is faster with overshoot; near upright the robot
oscillates by +-3 deg. The pilot commands the pitch with the throttle stick, which decoupled
mode reads as the pitch set-point (docs/wire.md). Measured from sim ground truth.
"""
import pytest

from hil import Mode, pitch_deg, stand_up_and_arm, step_response, time_s

pytestmark = pytest.mark.hil

START_DEG = -90.0
STEPS_DEG = [-60.0, -30.0, 0.0, 30.0, 60.0, 90.0]
STEP_S = 4.0              # each command held this long
BAND_DEG = 3.0            # "reached within 3 deg and held"
HOLD_S = 1.5
UPRIGHT_BAND_DEG = 3.0    # "near upright it oscillates by +-3 deg"


def throttle_for(pitch_deg: float) -> float:
    return (pitch_deg / 90.0 + 1.0) / 2.0


def test_decoupled_stand_up_steps(bench, vehicle, measure):
    # lying still while the FC calibrates its gyro; throttle stick at the start pitch, armed
    stand_up_and_arm(bench, vehicle, Mode.DECOUPLED, pitch_deg=START_DEG, held=False,
                     throttle=throttle_for(START_DEG))
    pitch = lambda: pitch_deg(bench)
    prev = START_DEG
    rising, descending = [], []
    for target in STEPS_DEG:
        vehicle.set_sticks(throttle=throttle_for(target))
        t0 = time_s(bench)
        with bench.trace(pitch_deg) as trace:
            reached = bench.wait_and_maintain(pitch, target, BAND_DEG, HOLD_S, STEP_S + 2.0,
                                              f"pitch step to {target:+.0f} deg")
            bench.run_for(max(0.0, t0 + STEP_S - time_s(bench)))
        t = [ti for ti, _ in trace]
        x = [xi for _, xi in trace]
        r = step_response(t, x, prev, target)
        name = f"step_{prev:+.0f}_to_{target:+.0f}"
        measure(f"{name}_reached_s", reached, "s", high=STEP_S)
        measure(f"{name}_final_error_deg", r["final_error"], "deg", low=-BAND_DEG, high=BAND_DEG)
        measure(f"{name}_rise_s", r["rise_s"], "s", high=STEP_S)
        measure(f"{name}_overshoot_deg", r["overshoot"], "deg", high=BAND_DEG)
        if target == 0.0:  # holding upright: the last 2 s of the step
            holding = [xi for ti, xi in trace if ti >= t0 + STEP_S - 2.0]
            measure("upright_oscillation_deg", max(abs(v) for v in holding), "deg", high=UPRIGHT_BAND_DEG)
        # the asymmetry compares the steps that neither end upright nor end lying on the floor
        if abs(target) < abs(prev) and target != 0.0:
            rising.append(r)
        elif abs(target) > abs(prev) and abs(target) < 90.0:
            descending.append(r)
        prev = target
    mean = lambda rs, k: sum(r[k] for r in rs) / len(rs)
    measure("rise_time_ratio_rising_over_descending", mean(rising, "rise_s") / mean(descending, "rise_s"), "1",
            low=1.0)  # rising is slower
    measure("overshoot_rising_max_deg", max(r["overshoot"] for r in rising), "deg", high=1.0)  # and does not overshoot
    # The paper's descending overshoot is not reproduced by this model (docs/paper-vs-bench.md):
    # measured and reported, with no limit.
    measure("overshoot_descending_max_deg", max(r["overshoot"] for r in descending), "deg")
