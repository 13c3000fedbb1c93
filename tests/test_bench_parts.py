"""The period's parts (hil/bench/), each tested without a bench or an FC around it: the clock,
the HIL link's schedule, the recording tap, the hand and the stand, and the GCS side's queue."""
import json
import math
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from sim_server.actuators import PlantControls
from sim_server.faults import SensorFaults
from sim_server.gps import GpsModel
from sim_server.plant import Plant
from sim_server.stand import StandConfig
from sim_server.vehicle import load_vehicle

from hil.bench.config import BenchConfig, Clock
from hil.bench.fc_link import FcLink
from hil.bench.gcs_side import GcsSide
from hil.bench.hand import Hand
from hil.bench.schedule import HIL_STATE_QUATERNION, HilSchedule
from hil.bench.tap import RecordingTap
from hil.record.runfile import iter_messages
from hil.targets.registry import make_target


def _plant(seed: int = 1) -> Plant:
    return Plant(load_vehicle(), seed)


def test_the_clock_counts_whole_periods_from_its_start_and_refuses_a_fractional_period():
    c = Clock(0.0025, 1, "v.toml")
    assert (c.period_us, c.start_us, c.now_us) == (2500, 2500, 2500)
    for _ in range(399):
        c.tick()
    assert c.now_us == 1_000_000  # 400 periods in, counted, never summed as floats
    with pytest.raises(ValueError, match=r"v.toml: \[physics\] control period 0.0025001 s is not a whole number"):
        Clock(0.0025001, 1, "v.toml")


def _schedule(plant: Plant) -> HilSchedule:
    params = plant.params
    return HilSchedule(params, plant, GpsModel(params, 1), SensorFaults(1), round(plant.physics.control_period_s * 1e6))


def _names(msgs: list) -> list[str]:
    return [m.get_type() for m in msgs]


def test_the_schedule_sends_hil_sensor_last_and_each_stream_at_its_rate():
    plant = _plant()
    sched = _schedule(plant)
    period_us = sched.period_us
    counts: dict[str, int] = {}
    for cycle in range(400):  # one second at 400 Hz
        t_us = (cycle + 1) * period_us
        s = plant.sense(t_us)
        msgs = sched.messages(t_us, cycle, s, frozenset({"accel", "gyro"}), True)
        assert _names(msgs)[-1] == "HIL_SENSOR" and msgs[-1].time_usec == t_us
        assert msgs[-1].fields_updated == hil.fields_updated({"accel", "gyro"})
        for n in _names(msgs):
            counts[n] = counts.get(n, 0) + 1
    p = plant.params
    assert counts["HIL_SENSOR"] == 400 and counts["HEARTBEAT"] == 1
    assert counts["HIL_GPS"] == round(p.sensors.gps.rate_hz)
    assert counts["DISTANCE_SENSOR"] == round(p.sensors.rangefinder.rate_hz)
    assert counts["WHEEL_DISTANCE"] == round(p.sensors.wheel_encoders.rate_hz)
    assert counts["BATTERY_STATUS"] == 10
    assert "HIL_STATE_QUATERNION" not in counts  # only when the FC asks for it


def test_a_stream_request_is_rounded_to_whole_periods_acked_and_stopped_by_minus_one():
    plant = _plant()
    sched = _schedule(plant)
    ask = lambda us: mavlink.MAVLink_command_long_message(1, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                          HIL_STATE_QUATERNION, us, 0, 0, 0, 0, 0)
    req = ask(6000.0)
    assert sched.is_stream_request(req)
    assert not sched.is_stream_request(mavlink.MAVLink_command_long_message(1, 0, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    ack, fields = sched.set_stream(req, now_us=2500)
    assert ack.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert fields == {"message": "HIL_STATE_QUATERNION", "asked_interval_us": 6000.0, "interval_us": 5000}
    sent = [c for c in range(40)
            if "HIL_STATE_QUATERNION" in _names(sched.messages((c + 1) * 2500, c, plant.sense((c + 1) * 2500),
                                                               frozenset(), False))]
    assert sent == list(range(0, 40, 2))  # every 5 ms: every second 2.5 ms period
    sched.set_stream(ask(-1.0), now_us=100_000)
    assert HIL_STATE_QUATERNION not in sched.streams


def _tap(tmp_path: Path, plant: Plant) -> tuple[RecordingTap, Clock]:
    clock = Clock(plant.physics.control_period_s, 1, "test")
    tap = RecordingTap(clock, plant.physics, plant.params.physics.control_rate_hz)
    tap.open(tmp_path, plant.params, {"plan": "parts"})
    return tap, clock


def test_the_tap_stamps_events_and_faults_with_the_clock_and_keeps_rows_for_the_flush(tmp_path):
    plant = _plant()
    tap, clock = _tap(tmp_path, plant)
    tap.event("place", pitch_rad=-0.5)
    clock.tick()
    tap.fault("sensor", phase="start", sensor="imu", kind="off")
    tap.keep("can_stats", clock.now_us * 1000, {"frames": 3})
    assert not list(iter_messages(tmp_path / "run.mcap", ["/can/stats"]))  # kept, not written yet
    tap.close()
    events = [(t, json.loads(d)) for _, t, d in iter_messages(tmp_path / "run.mcap", ["/hil/events"])]
    faults = [(t, json.loads(d)) for _, t, d in iter_messages(tmp_path / "run.mcap", ["/hil/faults"])]
    stats = [(t, json.loads(d)) for _, t, d in iter_messages(tmp_path / "run.mcap", ["/can/stats"])]
    assert [(t, e["event"]) for t, e in events] == [(2_500_000, "place"), (5_000_000, "fault")]
    assert faults == [(5_000_000, {"time_s": 0.005, "target": "sensor", "phase": "start", "sensor": "imu", "kind": "off"})]
    assert stats == [(5_000_000, {"time_s": 0.005, "frames": 3})]


def test_the_hand_holds_releases_carries_only_when_held_and_the_stand_lets_go_under_full_thrust(tmp_path):
    plant = _plant()
    tap, _ = _tap(tmp_path, plant)
    hand = Hand(plant, tap)
    with pytest.raises(ValueError, match="must be held"):
        next(hand.carry_path(0.0, 0.0, 0.0, 0.5, 10))
    hand.hold(math.radians(-20))
    assert plant.physics.held
    path = list(hand.carry_path(0.0, math.radians(-40), 0.0, 0.3, 4))
    assert len(path) == 4 and path[-1][0][2] == pytest.approx(0.3)
    hand.release()
    assert not plant.physics.held
    hand.stand(0.0, StandConfig())
    assert hand.on_stand
    hand.tick()  # no thrust: the stand holds on
    assert hand.on_stand
    t_s = plant.physics.time_s
    for k in range(200):  # full throttle, upright: the propellers lift it off the stand
        plant.actuate(PlantControls(throttle=(1.0, 1.0), tilt_units=(0.0, 0.0), wheel_duty=(0.0, 0.0)))
        plant.step(t_s + k * plant.physics.control_period_s)
        hand.tick()
        if not hand.on_stand:
            break
    assert not hand.on_stand
    tap.close()
    events = [json.loads(d) for _, _, d in iter_messages(tmp_path / "run.mcap", ["/hil/events"])]
    assert [e["event"] for e in events] == ["hold", "release", "stand", "stand"]
    assert events[-1]["phase"] != "hold"


def test_the_gcs_side_queues_on_the_hil_link_without_a_gcs_link_and_drops_all_while_the_fc_is_down(tmp_path):
    plant = _plant()
    clock = Clock(plant.physics.control_period_s, 1, "test")
    tap = RecordingTap(clock, plant.physics, 400.0)  # not opened: nothing recorded
    target = make_target("loopback", tmp_path)       # described, never started
    fc = FcLink(target, BenchConfig(out_dir=tmp_path), clock, tap, _schedule(plant), None)
    gcs = GcsSide(fc, tap)
    gcs.queue(mavlink.MAVLink_ping_message(1, 2, 0, 0))
    gcs.queue_raw(b"\xfd" * 12, 2)
    assert len(fc.queue) == 1  # no GCS link of its own: the HIL link carries it
    assert gcs.flush(fc_up=False) == []
    assert gcs.dropped_while_fc_down == 3 and fc.queue == []
