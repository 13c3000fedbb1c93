"""CAN bus trouble while balancing: a burst of error frames, then a bus-off of the actuator
nodes' side (docs/faults.md). The FC must count and report the error frames in the cycle
they arrive; through a bus-off shorter than CAN_NODE_TIMEOUT it must stay armed, and the
robot must ride out the wheel drivers' command watchdog stopping the wheels. Measured from
the FC's STATUSTEXT on the GCS link, the bench's bus statistics and sim ground truth."""
import math
import re

import pytest

from hil import CanBusFault, period_s, pitch_deg, stand_up_and_arm

pytestmark = pytest.mark.hil

BURST = 8
BUS_OFF_S = 0.5


def _reports(vehicle, since: int) -> list[tuple[int, int]]:
    """(new, total) of every `CAN1: N error frames (total M)` line since index `since`."""
    out = []
    for t in vehicle.status_texts[since:]:
        m = re.search(r"CAN1: (\d+) error frames \(total (\d+)\)", t)
        if m:
            out.append((int(m.group(1)), int(m.group(2))))
    return out


def test_faults_can_bus(bench, vehicle, measure):
    stand_up_and_arm(bench, vehicle)
    bench.run_for(2.0)
    period = period_s(bench)

    n = len(vehicle.status_texts)
    bench.inject(CanBusFault("error_frames", count=BURST))
    took = bench.run_until(lambda: _reports(vehicle, n), 0.5, "the FC reporting the error frames")
    measure("error_frames_reported_after_s", took, "s", high=2 * period)
    measure("error_frames_reported", _reports(vehicle, n)[0][0], "frames", low=BURST, high=BURST)
    bench.run_for(1.5)  # the FC reports at most once a second

    timeout_s = vehicle.get_param("CAN_NODE_TIMEOUT")  # asked first: the answer takes periods
    assert BUS_OFF_S < timeout_s  # the premise: the nodes come back before the FC gives them up
    n = len(vehicle.status_texts)
    seen_before = bench.can.nodes.rx.stats.error_frames
    bench.inject(CanBusFault("bus_off", down_s=BUS_OFF_S))
    with bench.trace(lambda b: (abs(pitch_deg(b)), list(b.can.nodes.wheel_duty))) as tr:
        took = bench.run_until(lambda: _reports(vehicle, n), 0.5, "the FC reporting the bus-off's error frames")
        bench.run_for(BUS_OFF_S + 2.5)
    measure("bus_off_errors_reported_after_s", took, "s", high=2 * period)
    measure("bus_off_errors_reported", _reports(vehicle, n)[0][0], "frames", low=CanBusFault.BUS_OFF_ERRORS,
            high=CanBusFault.BUS_OFF_ERRORS)
    measure("error_frames_seen_by_the_nodes", bench.can.nodes.rx.stats.error_frames - seen_before, "frames",
            low=CanBusFault.BUS_OFF_ERRORS, high=CanBusFault.BUS_OFF_ERRORS)
    # the wheel drivers' watchdog: driving until command_timeout_s, then stopped until the bus is back
    t_fault = tr[0][0] - period
    stopped = [t - t_fault for t, (_, duty) in tr if duty == [0.0, 0.0] and t - t_fault < BUS_OFF_S]
    wd = bench.params.can.command_timeout_s
    measure("wheels_stopped_after_s", stopped[0] if stopped else math.inf, "s", low=wd, high=wd + 2 * period)
    # 0.3 s with the wheels stopped: it leans, and must stay inside the 20 deg the balance
    # controller is shown to recover from (plan ground_recovery, the paper's ground test)
    measure("max_pitch_through_bus_off_deg", max(p for _, (p, _) in tr), "deg", high=20.0)
    measure("pitch_after_bus_off_deg", tr[-1][1][0], "deg", high=2.0)
    measure("armed_through_bus_off", float(vehicle.armed), "1", low=1.0)
    lost = [t for t in vehicle.status_texts[n:] if "lost" in t]
    measure("nodes_reported_lost", len(lost), "nodes", high=0)  # shorter than CAN_NODE_TIMEOUT
