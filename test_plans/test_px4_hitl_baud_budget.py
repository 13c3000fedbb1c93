"""PX4 HITL at 115200 baud: the baud is a data budget (../shared/px4-hitl/README.md). PX4's
mavlink gives a link baud/20 B/s and scales every stream to fit it: at 921600 the actuator
stream runs at 200 Hz, at 115200 at 0.13 of that (25.9 Hz measured by the README's probe, p99
38 ms between commands). The plan measures the stream on the stand, then what it does to the
hover of test_px4_hitl_bicopter_hover.py (`--fc px4-hitl`, with `baud=115200` added here).

What it does, measured: the stream ran at 28.8 Hz (p99 51 ms between commands); the hover held
its altitude (0.05-0.07 m) but its roll and pitch swung to 6 deg in this plan's 5 s hold, and to
29 deg in a 15 s one, against 0.7 deg at 921600; a landing once reached 35 deg. So the limits
here are not the hover's: altitude 0.5 m, attitude 45 deg (it flies, it does not flip), and it
lands on the stand. Fly HITL at 921600 (docs/hitl.md).
"""
import pytest

from hil import px4_hover_from_stand, time_s

pytestmark = [pytest.mark.hil, pytest.mark.firmware("px4"), pytest.mark.realtime,
              pytest.mark.fc_options(baud=115200)]

FULL_RATE_HZ = 200.0        # PX4's HIL_ACTUATOR_CONTROLS at 921600
BUDGET_SHARE = 115200 / 921600
STREAM_S = 5.0
ALTITUDE_LIMIT_M = 0.5
HOLD_S = 5.0               # the swing shows within a second or two of the hover
ATTITUDE_LIMIT_DEG = 45.0   # swings, but no flip


def test_px4_hitl_baud_budget(bench, vehicle, measure):
    link = bench.pacing
    bench.stand(0.0)
    bench.run_until(lambda: link.commands > 0, 10.0, "PX4's first HIL_ACTUATOR_CONTROLS")
    n0, t0 = link.commands, time_s(bench)
    bench.run_for(STREAM_S)
    rate_hz = (link.commands - n0) / (time_s(bench) - t0)
    # the README's 25.9 Hz, within a factor of 1.5 either way
    measure("actuator_rate_hz", rate_hz, "Hz", low=FULL_RATE_HZ * BUDGET_SHARE / 1.5,
            high=FULL_RATE_HZ * BUDGET_SHARE * 1.5)
    measure("actuator_gap_p99_ms", sorted(link.gaps_s)[int(0.99 * (len(link.gaps_s) - 1))] * 1e3, "ms")
    px4_hover_from_stand(bench, vehicle, measure, hold_s=HOLD_S, altitude_limit_m=ALTITUDE_LIMIT_M,
                         attitude_limit_deg=ATTITUDE_LIMIT_DEG, excursion_limit_deg=ATTITUDE_LIMIT_DEG)
