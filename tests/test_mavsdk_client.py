"""MAVSDK's C++ core as the plans' ground station: what it asks on connect is answered, nothing
times out, its commands, parameters, sticks and telemetry work, and lockstep still replays."""
import math

from mcap.reader import make_reader
from pymavlink.dialects.v20 import common as mavlink

from bridges.mavlink_hil import Mode
from hil.plans.pilot import stand_up_and_arm

MAVSDK_SYSID = 245  # MAVSDK's default system id as a ground station


def _frames(path, topic):
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    out = []
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=[topic]):
            out += [x for x in (parser.parse_buffer(m.data) or []) if x.get_type() != "BAD_DATA"]
    return out


def _events(path, name):
    import json
    with open(path, "rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/hil/events"])
                if json.loads(m.data)["event"] == name]


def test_mavsdk_connects_commands_params_telemetry_without_timeouts(make_bench):
    b = make_bench(gcs_client="mavsdk")
    v = b.vehicle
    b.hold_at_pitch(0.0)
    b.run_for(1.2)  # gyro calibration
    assert v.try_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_DENIED
    assert v.try_set_mode(Mode.AERIAL) == mavlink.MAV_RESULT_DENIED
    v.set_mode(Mode.GROUND)
    assert v.mode == Mode.GROUND
    v.arm()
    b.run_until(lambda: v.armed, 1.0, "MAVSDK telemetry: armed")
    assert v.get_param("GND_KP") != -7.25
    v.set_param("GND_KP", -7.25)
    assert v.get_param("GND_KP") == -7.25
    v.set_sticks(throttle=0.6)
    b.release()
    b.run_for(1.0)
    assert v.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    truth_pitch = b.physics.pitch_rad()
    # MAVSDK's Euler angles are aviation FRD->NED; upright, the paper's pitch and aviation pitch
    # both read about zero, within what the FC's filter and the telemetry period allow
    assert abs(v.attitude.pitch_rad) < math.radians(3) and abs(truth_pitch) < math.radians(3)
    assert not math.isnan(v.attitude.roll_rad)
    b.close()

    sent = _frames(b.mcap_path, "/gcs/mavlink/tx")     # what MAVSDK sent, relayed by the bench
    heard = _frames(b.mcap_path, "/gcs/mavlink/rx")    # what the FC answered
    assert all(m.get_srcSystem() == MAVSDK_SYSID for m in sent)
    requested = {int(m.param1) for m in sent if m.get_type() == "COMMAND_LONG"
                 and m.command == mavlink.MAV_CMD_REQUEST_MESSAGE}
    assert {mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, mavlink.MAVLINK_MSG_ID_HOME_POSITION} <= requested
    versions = [m for m in heard if m.get_type() == "AUTOPILOT_VERSION"]
    assert versions and versions[0].capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert any(m.get_type() == "HOME_POSITION" for m in heard)
    acks = [m for m in heard if m.get_type() == "COMMAND_ACK"]
    assert acks and all(a.target_system == MAVSDK_SYSID for a in acks)
    sticks = [m for m in sent if m.get_type() == "MANUAL_CONTROL"]
    assert sticks and sticks[-1].z == 600
    log = _events(b.mcap_path, "mavsdk_log")
    assert log, "MAVSDK's log is recorded"
    # lines from before the FC's first frame reached MAVSDK are its own start-up (hil/gcs/mavsdk_vehicle.py)
    bad = [e for e in log if not e.get("before_link") and (e["level"] in ("WARN", "ERROR")
           or "timeout" in e["text"].lower() or "again" in e["text"].lower())]
    assert not bad, f"MAVSDK complained: {bad}"


def _hil_and_truth(path):
    with open(path, "rb") as f:
        return [(ch.topic, m.log_time, m.data) for _, ch, m in make_reader(f).iter_messages(
            topics=["/hil/mavlink/tx", "/hil/mavlink/rx", "/sim/ground_truth", "/can/frames/rx"])]


def test_lockstep_replays_exactly_on_the_hil_link_with_mavsdk(make_bench):
    runs = []
    for name in ("a", "b"):
        b = make_bench(name, gcs_client="mavsdk", seed=3)
        stand_up_and_arm(b, pitch_deg=-20.0)
        b.vehicle.set_sticks(throttle=0.5)
        b.run_for(0.5)
        b.vehicle.set_mode(Mode.DECOUPLED)
        b.run_for(0.5)
        b.close()
        runs.append(_hil_and_truth(b.mcap_path))
    assert len(runs[0]) > 1000
    assert runs[0] == runs[1]
