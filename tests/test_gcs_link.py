"""The FC's ground-station link as a GCS sees it: parameters, message intervals, sticks."""
import math

from pymavlink.dialects.v20 import common as mavlink

from bridges.mavlink_hil import Mode
from ci.params import PARAM_DEFS


def test_param_names_fit_mavlink_param_id():
    assert all(len(name) <= 16 for name in PARAM_DEFS)


def test_param_protocol_lists_reads_and_sets_live(make_bench):
    b = make_bench()
    v = b.vehicle
    b.run_for(0.1)
    params = v.list_params()
    assert set(params) == set(PARAM_DEFS)
    assert v.get_param("GND_KP") == PARAM_DEFS["GND_KP"][0]
    v.set_param("GND_KP", -9.5)
    assert v.get_param("GND_KP") == -9.5
    n = len(v.status_texts)
    b.gcs.queue(mavlink.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
    b.run_for(0.01)
    assert any("NO_SUCH_PARAM" in t for t in v.status_texts[n:])


def test_message_interval_and_request_message(make_bench):
    b = make_bench()
    v = b.vehicle
    count = {"n": 0}
    orig = v.on_message

    def counting(msg):
        if msg.get_type() == "ATTITUDE":
            count["n"] += 1
        orig(msg)

    v.on_message = counting
    b.run_for(1.0)
    default = count["n"]
    v.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 20_000)  # 50 Hz
    count["n"] = 0
    b.run_for(1.0)
    assert default in (10, 11) and count["n"] in (49, 50, 51)
    v.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, -1)  # off
    count["n"] = 0
    b.run_for(0.5)
    assert count["n"] == 0
    v.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_ATTITUDE)
    b.run_for(0.01)
    assert count["n"] == 1
    assert v.try_command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999) == mavlink.MAV_RESULT_UNSUPPORTED


def test_rc_override_drives_the_decoupled_pitch_set_point(make_bench):
    b = make_bench()
    v = b.vehicle
    b.place_at_pitch(-math.pi / 2)
    b.run_for(1.2)
    v.set_mode(Mode.DECOUPLED)
    v.arm()
    v.on_period = lambda t_us: None  # no MANUAL_CONTROL: the RC override alone holds the sticks
    # throttle channel 1500 us = mid stick = pitch set-point 0 deg (upright)
    b.gcs.queue(mavlink.MAVLink_rc_channels_override_message(1, 1, 1500, 1500, 1500, 1500, 0, 0, 0, 0))
    b.wait_and_maintain(lambda: math.degrees(b.physics.pitch_rad()), 0.0, 3.0, 1.0, 8.0, "upright on RC override")
    assert v.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


def test_the_paper_printed_thrust_rule_does_not_stand_the_robot_up(tmp_path):
    """Why DEC_TE_RULE defaults to the physical rule (docs/paper-notes.md)."""
    from hil.bench.bench import Bench, BenchConfig
    for rule, stands in ((1, False), (0, True)):
        b = Bench(BenchConfig(out_dir=tmp_path / f"rule{rule}", fc=f"loopback:DEC_TE_RULE={rule}", record=False))
        with b:
            b.place_at_pitch(-math.pi / 2)
            b.run_for(1.2)
            b.vehicle.set_sticks(throttle=(-60 / 90 + 1) / 2)  # set-point -60 deg
            b.vehicle.set_mode(Mode.DECOUPLED)
            b.vehicle.arm()
            b.run_for(4.0)
            reached = abs(math.degrees(b.physics.pitch_rad()) + 60) < 3
        assert reached == stands, f"rule {rule}"
