"""A wheel driver drops off the CAN bus while balancing: the FC must notice and fail safe.

The bench's emulated left wheel node stops talking (a pulled connector). The FC reports the
lost node by STATUSTEXT on the GCS link within its CAN_NODE_TIMEOUT of the last NodeStatus
(1 Hz) and disarms. Measured from what the pilot's ground station receives.
"""
import pytest

from hil import CanNodeFault, stand_up_and_arm, time_s

pytestmark = pytest.mark.hil


def test_faults_can_node_lost(bench, vehicle, measure):
    stand_up_and_arm(bench, vehicle)
    bench.run_for(1.0)
    timeout_s = vehicle.get_param("CAN_NODE_TIMEOUT")
    bench.inject(CanNodeFault("wheel_left", "silent"))
    t0 = time_s(bench)
    node = bench.params.can.wheel_left_node
    bench.run_until(lambda: any(f"CAN node {node} lost" in t for t in vehicle.status_texts), timeout_s + 2.0,
                    "STATUSTEXT reporting the lost node")
    measure("node_loss_report_s", time_s(bench) - t0, "s", low=timeout_s - 1.0, high=timeout_s + 1.0)
    bench.run_until(lambda: not vehicle.armed, 0.1, "disarm after the node loss")
    measure("disarm_after_report_s", time_s(bench) - t0, "s", high=timeout_s + 1.1)
