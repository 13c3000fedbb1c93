"""The emulated FC against docs/firmware-contract.md: the machine-read block is the contract."""
import json
import re
from collections import Counter
from pathlib import Path

import can as pycan
import pytest
from mcap.reader import make_reader
from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.can import dronecan_codec as dc
from ci.params import PARAM_DEFS

from conftest import ground_scenario

DOC = Path(__file__).resolve().parent.parent / "docs" / "firmware-contract.md"


@pytest.fixture(scope="module")
def contract():
    block = re.search(r"```json\n(.*?)```", DOC.read_text(), re.S)
    return json.loads(block.group(1))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A 3 s loopback run; its recording, decoded."""
    from hil.bench.bench import Bench, BenchConfig
    b = Bench(BenchConfig(out_dir=tmp_path_factory.mktemp("contract"))).start()
    try:
        ground_scenario(b, 3.0)
        t_end = b.physics.time_s
    finally:
        b.close()
    mav = {k: mavlink.MAVLink(None, 1, 1) for k in ("hil_tx", "hil_rx", "gcs_rx")}
    for m in mav.values():
        m.robust_parsing = True
    out = {"hil_tx": [], "hil_rx": [], "gcs_rx": [], "can_rx": [], "t_end": t_end}
    topics = {"/hil/mavlink/tx": "hil_tx", "/hil/mavlink/rx": "hil_rx", "/gcs/mavlink/rx": "gcs_rx"}
    with open(b.mcap_path, "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages():
            if ch.topic in topics:
                key = topics[ch.topic]
                out[key] += [(msg.log_time * 1e-9, m) for m in mav[key].parse_buffer(msg.data) or []]
            elif ch.topic == "/can/frames/rx":
                out["can_rx"].append((msg.log_time * 1e-9, msg.data))
    return out


def test_static_parts_match_the_code(contract):
    assert contract["channels"] == {"thrust": list(hil.CH_THRUST), "tilt": list(hil.CH_TILT), "wheel": list(hil.CH_WHEEL)}
    from sim_server.vehicle import load_vehicle
    outputs = load_vehicle().outputs  # the bench reads the emulated FC's outputs by the vehicle file's map
    for name, chans in contract["channels"].items():
        assert [outputs.index_of(f"{name}_{side}") for side in ("left", "right")] == chans
    from hil.bench.schedule import SIM_STREAMS
    assert set(contract["hil_link"]["sim_streams_on_request"]) == set(SIM_STREAMS.values())
    assert contract["modes"] == {m.name: int(m) for m in hil.Mode}
    assert contract["mavlink"]["fc_compid"] == hil.FC_COMPONENT_ID and contract["mavlink"]["sim_compid"] == hil.SIM_COMPONENT_ID
    assert contract["hil_link"]["fields_updated"] == hil.FIELDS_ALL_SIM
    c = contract["can"]
    assert c["fc_node_id"] == PARAM_DEFS["CAN_NODE"][0]
    assert c["array_command_hz"] == PARAM_DEFS["CAN_SRV_RT"][0] and c["raw_command_hz"] == PARAM_DEFS["CAN_ESC_RT"][0]
    assert c["node_timeout_s"] == PARAM_DEFS["CAN_NODE_TIMEOUT"][0]
    fs = contract["failsafes"]
    assert fs["gcs_lost_after_s"] == PARAM_DEFS["FS_GCS_TIMEOUT"][0]
    assert fs["battery_critical_v"] == PARAM_DEFS["BATT_CRT_VOLT"][0]
    assert fs["battery_critical_after_s"] == PARAM_DEFS["BATT_CRT_TIME"][0]
    assert fs["hil_lost_after_s"] == PARAM_DEFS["FS_HIL_TIMEOUT"][0]
    assert fs["sensor_lost_after_s"] == PARAM_DEFS["FS_SENS_TIMEOUT"][0]
    assert fs["sensor_stuck_after_samples"] == PARAM_DEFS["FS_STUCK_SAMPLES"][0]
    assert fs["servo_stuck_error_rad"] == PARAM_DEFS["SRV_MON_ERR"][0]
    assert fs["servo_stuck_after_s"] == PARAM_DEFS["SRV_MON_TIME"][0]


def test_one_reply_per_hil_sensor_with_its_time_and_the_lockstep_flag(contract, run):
    sensors = [m for _, m in run["hil_tx"] if m.get_type() == "HIL_SENSOR"]
    assert sensors[0].time_usec == contract["hil_link"]["first_time_usec"]  # 0 is "no time yet" to PX4
    replies = [m for _, m in run["hil_rx"] if m.get_type() == contract["hil_link"]["fc_replies_per_hil_sensor"]]
    assert [m.time_usec for m in replies] == [m.time_usec for m in sensors]
    bit = 1 << contract["hil_link"]["lockstep_flag_bit"]
    assert all(m.flags & bit for m in replies)
    for name, (lo, hi) in contract["channel_ranges"].items():
        for ch in contract["channels"][name]:
            assert all(lo <= m.controls[ch] <= hi for m in replies)
    flags = 0
    for f in contract["hil_link"]["fc_base_mode_flags"]:
        flags |= getattr(mavlink, f)
    assert all(m.mode & flags == flags for m in replies)
    assert {m.get_type() for _, m in run["hil_tx"]} == set(contract["hil_link"]["bench_sends"])


def _rate(items, t_end, t_from=0.5):
    return sum(1 for t, _ in items if t >= t_from) / (t_end - t_from)


def test_heartbeat_and_telemetry_rates(contract, run):
    t_end = run["t_end"]
    hb = [(t, m) for t, m in run["hil_rx"] if m.get_type() == "HEARTBEAT"]
    # periodic at 1 Hz plus one per mode or arming change (two in the scenario)
    assert abs(_rate(hb, t_end) - contract["hil_link"]["fc_heartbeat_hz"]) <= 1.0
    by_type: dict[str, list] = {}
    for t, m in run["gcs_rx"]:
        by_type.setdefault(m.get_type(), []).append((t, m))
    for name, hz in contract["gcs_link"]["telemetry_hz"].items():
        got = _rate(by_type.get(name, []), t_end)
        assert abs(got - hz) <= max(1.0, 0.1 * hz), f"{name}: {got:.1f} Hz, contract {hz} Hz"


def test_can_rates_and_order(contract, run):
    c = contract["can"]
    dec = dc.DroneCanCodec(0)
    transfers = []
    for t, data in run["can_rx"]:
        can_id = int.from_bytes(data[:4], "little") & 0x1FFFFFFF
        r = dec.feed(pycan.Message(arbitration_id=can_id, data=data[4:], is_extended_id=True))
        if r is not None and r.source_node_id == c["fc_node_id"] and not r.service:
            transfers.append((t, r.data_type_id))
    counts = Counter(d for t, d in transfers if t >= 0.5)
    span = run["t_end"] - 0.5
    assert abs(counts[dc.DTID_RAW_COMMAND] / span - c["raw_command_hz"]) <= 0.02 * c["raw_command_hz"]
    assert abs(counts[dc.DTID_ARRAY_COMMAND] / span - c["array_command_hz"]) <= 0.02 * c["array_command_hz"]
    assert abs(counts[dc.DTID_NODE_STATUS] / span - c["node_status_hz"]) <= 1.0
    # within a cycle (one sim time stamp) the order is NodeStatus, ArrayCommand, RawCommand
    names = {dc.DTID_NODE_STATUS: "NodeStatus", dc.DTID_ARRAY_COMMAND: "ArrayCommand", dc.DTID_RAW_COMMAND: "RawCommand"}
    by_cycle: dict[float, list[str]] = {}
    for t, d in transfers:
        by_cycle.setdefault(t, []).append(names[d])
    order = c["order_per_cycle"]
    for seq in by_cycle.values():
        assert seq == [n for n in order if n in seq] and seq[-1] == "RawCommand"


def test_connect_requests_commands_and_ping(contract, make_bench):
    """What a ground station asks on connect is answered; every listed command is acknowledged
    (accepted or refused, never UNSUPPORTED), to its sender; a ping request is echoed."""
    g = contract["gcs_link"]
    b = make_bench()
    v = b.vehicle
    heard = []
    orig = v.on_message
    v.on_message = lambda m: (heard.append(m), orig(m))
    b.run_for(0.1)
    for name in g["connect_requests"]:
        v.command(mavlink.MAV_CMD_REQUEST_MESSAGE, getattr(mavlink, f"MAVLINK_MSG_ID_{name}"))
    v.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    b.gcs.queue(mavlink.MAVLink_ping_message(123456, 7, 0, 0))
    b.run_for(0.01)
    got = {m.get_type() for m in heard}
    assert set(g["connect_requests"]) <= got
    versions = [m for m in heard if m.get_type() == "AUTOPILOT_VERSION"]
    caps = 0
    for c in g["autopilot_capabilities"]:
        caps |= getattr(mavlink, c)
    assert len(versions) == 2 and all(m.capabilities == caps for m in versions)
    pings = [m for m in heard if m.get_type() == "PING"]
    assert pings and (pings[0].time_usec, pings[0].seq, pings[0].target_system) == (123456, 7, hil.GCS_SYSTEM_ID)
    commands = {getattr(mavlink, c) for c in g["commands"]}
    args = {mavlink.MAV_CMD_COMPONENT_ARM_DISARM: (1,), mavlink.MAV_CMD_DO_SET_MODE: (1, 1),
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: (mavlink.MAVLINK_MSG_ID_ATTITUDE, 100_000),
            mavlink.MAV_CMD_REQUEST_MESSAGE: (mavlink.MAVLINK_MSG_ID_HEARTBEAT,),
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: (1,)}
    assert set(args) == commands
    for cmd in commands:
        assert v.try_command(cmd, *args[cmd]) != mavlink.MAV_RESULT_UNSUPPORTED, cmd
    acks = [m for m in heard if m.get_type() == "COMMAND_ACK"]
    assert acks and all((a.target_system, a.target_component) == (hil.GCS_SYSTEM_ID, hil.GCS_COMPONENT_ID)
                        for a in acks)


def test_hil_gps_at_its_rate_from_home_with_the_truth_in_its_units(contract, run):
    from sim_server.vehicle import load_vehicle
    g = load_vehicle().sensors.gps
    fixes = [(t, m) for t, m in run["hil_tx"] if m.get_type() == "HIL_GPS"]
    assert _rate(fixes, run["t_end"]) == pytest.approx(contract["hil_link"]["hil_gps_hz"], rel=0.05)
    for _, m in fixes:  # balancing near the origin: home within the noise and the drift, in degE7, mm and cm/s
        assert abs(m.lat * 1e-7 - g.home_lat_deg) * 111_320 < 5 * g.noise_m + 0.5
        assert abs(m.alt / 1000 - g.home_alt_m) < 5 * g.noise_alt_m + 0.3
        assert m.fix_type == 3 and m.satellites_visible == g.satellites and abs(m.vn) < 100


def test_hil_state_quaternion_on_request_in_frd_ned_at_whole_periods(make_bench):
    """A firmware's SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION on the HIL link (PX4 sends it
    on connect, at 5000 us, to component 0) starts the stream at whole periods, acked on the HIL
    link; -1 stops it. The real PX4 taking it as its ground truth: tests/test_px4.py."""
    import math
    b = make_bench()
    b.hold_at_pitch(math.radians(30.0))
    ask = lambda us: mavlink.MAVLink_command_long_message(0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                          mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, us, 0, 0, 0, 0, 0)
    b.fc.other(hil.RxFrame(ask(5000.0), b""))
    b.run_for(0.1)
    b.fc.other(hil.RxFrame(ask(-1.0), b""))
    t_stop = b.clock.now_us
    b.run_for(0.05)
    b.close()
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    sent = []
    with open(b.mcap_path, "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages(topics=["/hil/mavlink/tx"]):
            sent += [m for m in mav.parse_buffer(msg.data) or [] if m.get_type() in ("HIL_STATE_QUATERNION", "COMMAND_ACK")]
    hsq = [m for m in sent if m.get_type() == "HIL_STATE_QUATERNION"]
    acks = [m for m in sent if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 2 and all(a.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and a.result == 0 for a in acks)
    times = [m.time_usec for m in hsq]
    assert len(times) == 20 and set(b - a for a, b in zip(times, times[1:])) == {5000} and times[-1] < t_stop
    w, x, y, z = hsq[-1].attitude_quaternion  # body FRD -> NED: held at 30 deg nose-up
    pitch_ned = math.degrees(math.asin(2 * (w * y - z * x)))
    roll_ned = math.degrees(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
    # the paper's pitch is minus the aviation pitch (docs/frames.md), as PX4's estimate has it
    assert abs(pitch_ned + 30.0) < 0.2 and abs(roll_ned) < 0.2
    assert abs(hsq[-1].lat * 1e-7 - b.params.sensors.gps.home_lat_deg) < 1e-6  # at home, no GPS noise
