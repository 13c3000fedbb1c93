"""The fault injector (hil/bench/faults.py): one protocol for every fault, checked at once,
schedulable in sim time, each start and end recorded alike on /hil/faults."""
import json

import pytest
from mcap.reader import make_reader

from hil import ActuatorFault, CanBusFault, CanNodeFault, FcRestart, LinkFault, LinkFaults, SensorFault

from conftest import ground_scenario


def _faults(b):
    b.close()
    with open(b.mcap_path, "rb") as f:
        return [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages(topics=["/hil/faults"])]


def test_faults_start_and_end_at_their_sim_times_and_are_recorded_alike(make_bench):
    b = make_bench("inject")
    ground_scenario(b, 0.1)
    t0 = b.physics.time_s
    noise = b.inject(SensorFault("imu", "noise", 0.02), at_s=t0 + 0.05, for_s=0.1)
    weak = b.inject(ActuatorFault(thrust_scale=(0.9, 1.0)))
    assert b.plant.actuator_faults[0] == (0.9, 1.0) and "imu" not in b.sensor_faults.active
    b.run_until(lambda: "imu" in b.sensor_faults.active, 0.2, "the scheduled start")
    assert b.physics.time_s == pytest.approx(t0 + 0.05 + b.physics.control_period_s, abs=1e-6)
    b.run_until(lambda: "imu" not in b.sensor_faults.active, 0.2, "the scheduled end")
    assert noise not in b.faults.active and weak in b.faults.active
    b.end_fault(weak)
    assert b.plant.actuator_faults[0] == (1.0, 1.0)
    with pytest.raises(ValueError, match="not active"):
        b.end_fault(weak)
    recs = _faults(b)
    assert [(r["target"], r["phase"]) for r in recs] == [("actuator", "start"), ("sensor", "start"),
                                                         ("sensor", "end"), ("actuator", "end")]
    sensor = [r for r in recs if r["target"] == "sensor"]
    assert [r["time_s"] for r in sensor] == pytest.approx([t0 + 0.05, t0 + 0.15], abs=b.physics.control_period_s)
    assert sensor[0]["sensor"] == "imu" and sensor[0]["kind"] == "noise" and sensor[0]["value"] == 0.02


@pytest.mark.parametrize("fault, why", [
    (SensorFault("lidar", "off"), "unknown 'lidar'"),
    (SensorFault("imu", "melted"), "unknown 'melted'"),
    (SensorFault("imu", "bias", float("nan")), "value must be finite"),
    (ActuatorFault(thrust_scale=(3.0, 1.0)), "thrust_scale"),
    (CanNodeFault("wheel_middle", "silent"), "unknown 'wheel_middle'"),
    (CanNodeFault("wheel_left", "on_fire"), "unknown 'on_fire'"),
    (CanBusFault("lightning"), "unknown 'lightning'"),
    (FcRestart(0.0), "down_s must be > 0"),
    (LinkFault("radio", LinkFaults()), "unknown 'radio'"),
])
def test_a_bad_fault_is_refused_at_once_and_changes_nothing(make_bench, fault, why):
    b = make_bench("refuse")
    ground_scenario(b, 0.05)
    with pytest.raises(ValueError, match=why):
        b.inject(fault)
    assert not b.faults.active and not b.sensor_faults.active and b.plant.actuator_faults[0] == (1.0, 1.0)
    assert b.life.up


def test_scheduling_in_the_past_or_for_no_time_is_refused(make_bench):
    b = make_bench("when")
    ground_scenario(b, 0.05)
    with pytest.raises(ValueError, match="in the past"):
        b.inject(SensorFault("mag", "off"), at_s=0.0)
    with pytest.raises(ValueError, match="for_s must be > 0"):
        b.inject(SensorFault("mag", "off"), for_s=0.0)


def test_a_new_fault_in_the_same_place_replaces_the_old(make_bench):
    b = make_bench("replace")
    ground_scenario(b, 0.05)
    first = b.inject(SensorFault("baro", "stuck"))
    second = b.inject(SensorFault("baro", "bias", 5.0))
    assert b.faults.active == [second] and b.sensor_faults.active["baro"].kind == "bias"
    with pytest.raises(ValueError, match="not active"):
        b.end_fault(first)


def test_a_restart_is_not_ended_by_hand(make_bench):
    b = make_bench("restart")
    ground_scenario(b, 0.05)
    r = b.inject(FcRestart(0.1))
    assert not b.life.up and r not in b.faults.active
    b.run_for(0.2)
    assert b.life.up


def test_gps_faults_act_on_the_fix_the_bench_sends(make_bench):
    """`off` sends no HIL_GPS (GPS-denied); `bias` moves the fix north by its metres; `stuck`
    repeats the position while time goes on; the end of a fault sends the truth's fix again."""
    import math
    from mcap.reader import make_reader
    from pymavlink.dialects.v20 import common as mavlink
    from hil import SensorFault
    from sim_server.gps import EARTH_RADIUS_M
    b = make_bench()
    b.hold_at_pitch(0.0)
    b.run_for(0.5)
    off = b.inject(SensorFault("gps", "off"), for_s=0.5)
    b.run_for(0.5)
    bias = b.inject(SensorFault("gps", "bias", 10.0), for_s=0.5)
    b.run_for(0.5)
    b.physics.move_hand((1.0, 0.0, 0.3), (1.0, 0.0, 0.0, 0.0))  # carried 1 m north while the fix is stuck
    b.inject(SensorFault("gps", "stuck"), for_s=0.5)
    b.run_for(0.5)
    b.run_for(0.5)
    b.close()
    assert off and bias
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    fixes = []
    with open(b.mcap_path, "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=["/hil/mavlink/tx"]):
            fixes += [(msg.log_time * 1e-9, m) for m in mav.parse_buffer(msg.data) or [] if m.get_type() == "HIL_GPS"]
    home = b.params.sensors.gps.home_lat_deg
    north = lambda m: math.radians(m.lat * 1e-7 - home) * EARTH_RADIUS_M
    phase = lambda lo, hi: [m for t, m in fixes if lo + 0.05 < t < hi - 0.05]
    assert len(phase(0.0, 0.5)) >= 3 and phase(0.5, 1.0) == []          # off: none sent
    assert all(8.0 < north(m) < 12.0 for m in phase(1.0, 1.5))            # bias: 10 m north (noise 0.3 m)
    stuck = phase(1.5, 2.0)
    assert len({m.lat for m in stuck}) == 1 and abs(north(stuck[0])) < 2.0  # stuck where it was, not 1 m on
    assert stuck[0].time_usec < stuck[-1].time_usec
    assert all(north(m) > 0.0 for m in phase(2.0, 2.5))                    # ended: the truth's 1 m north again
