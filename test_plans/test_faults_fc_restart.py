"""The flight controller dies while balancing (its process killed, as by a watchdog reset or
a brown-out) and boots again 1 s later on the same links (docs/faults.md). The bench must
step on alone and not lose the recording; the actuators must do what real ones do with no
FC (wheel drivers stop after their command watchdog); the FC must come back disarmed in
IDLE, learn its CAN nodes again, and balance once the pilot arms it again. Measured from the
ground station (HEARTBEAT, STATUSTEXT), the CAN nodes and sim ground truth."""
import math

import pytest

from hil import FcRestart, Mode, period_s, pitch_deg, rms, stand_up_and_arm, time_s

pytestmark = pytest.mark.hil

DOWN_S = 1.0
CAUGHT_AFTER_S = 0.6


def test_faults_fc_restart(bench, vehicle, measure):
    stand_up_and_arm(bench, vehicle)
    bench.run_for(2.0)
    period = period_s(bench)
    node = bench.params.can.wheel_left_node
    n = len(vehicle.status_texts)
    t0 = time_s(bench)
    bench.inject(FcRestart(DOWN_S))
    pitch = lambda b: abs(pitch_deg(b))
    with bench.trace(lambda b: (list(b.can.nodes.wheel_duty), pitch(b))) as tr:
        bench.run_for(CAUGHT_AFTER_S)
        bench.hold_at_pitch(0.0)  # a hand catches it and holds it upright while the FC boots
        bench.run_until(lambda: vehicle.last_heartbeat_s > t0, DOWN_S + 1.0, "the restarted FC's HEARTBEAT")
    stopped = [t - t0 for t, (duty, _) in tr if duty == [0.0, 0.0]]
    wd = bench.params.can.command_timeout_s
    measure("wheels_stopped_after_s", stopped[0] if stopped else math.inf, "s", low=wd, high=wd + 2 * period)
    fell = max(p for t, (_, p) in tr if t - t0 <= CAUGHT_AFTER_S)
    # balanced it stays within 0.2 deg; with nobody driving the wheels it must be falling, by
    # five times that at least (how far depends on how it leant at the kill: 1.7-47 deg, seeds 1-6)
    measure("max_pitch_before_caught_deg", fell, "deg", low=1.0)
    measure("armed_after_restart", float(vehicle.armed), "1", high=0.0)
    measure("mode_after_restart", float(vehicle.mode), "mode", low=float(Mode.IDLE), high=float(Mode.IDLE))
    took = bench.run_until(lambda: any(f"CAN node {node}: doublebee.wheel_left" in t for t in vehicle.status_texts[n:]),
                           1.5, "the restarted FC naming its CAN nodes again")
    measure("can_nodes_relearned_after_s", took, "s", high=1.0 + 2 * period)  # NodeStatus is 1 Hz

    stand_up_and_arm(bench, vehicle)  # the new FC calibrates its gyro, then the pilot arms
    with bench.trace(pitch_deg) as tr2:
        bench.run_for(3.0)
    measure("pitch_rms_after_rearm_deg", rms([p for _, p in tr2[len(tr2) // 3:]]), "deg", high=1.0)
