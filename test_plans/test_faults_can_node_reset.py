"""A wheel driver reboots while balancing (0.2 s off the bus, then back with its uptime from
zero): shorter than CAN_NODE_TIMEOUT, so the FC must not disarm, but it must notice the
restart from the NodeStatus uptime, say so, and ask the node who it is again. The robot must
ride out the 0.2 s on one wheel. Measured from the GCS link and sim ground truth."""
import pytest

from hil import CanNodeFault, period_s, pitch_deg, stand_up_and_arm

pytestmark = pytest.mark.hil

DOWN_S = 0.2


def test_faults_can_node_reset(bench, vehicle, measure):
    stand_up_and_arm(bench, vehicle)
    bench.run_for(2.0)
    period = period_s(bench)
    node = bench.params.can.wheel_left_node
    n = len(vehicle.status_texts)
    bench.inject(CanNodeFault("wheel_left", "reset", DOWN_S))
    with bench.trace(lambda b: abs(pitch_deg(b))) as tr:
        took = bench.run_until(lambda: any(f"CAN node {node} restarted" in t for t in vehicle.status_texts[n:]),
                               DOWN_S + 1.0, "STATUSTEXT reporting the restart")
        bench.run_until(lambda: any(f"CAN node {node}: doublebee.wheel_left" in t for t in vehicle.status_texts[n:]),
                        0.5, "the node's name asked for again")
        bench.run_for(2.0)
    measure("restart_reported_after_s", took, "s", low=DOWN_S, high=DOWN_S + 2 * period)
    measure("armed_through_the_reset", float(vehicle.armed), "1", low=1.0)
    measure("max_pitch_through_the_reset_deg", max(p for _, p in tr), "deg", high=10.0)
