"""The native DroneCAN codec (native/src/dronecan.rs) against the `dronecan` package, the
reference: the same frames, byte for byte, for the five hot types and the GetNodeInfo service;
the same values decoded; multi-frame transfers, transfer IDs and bad CRCs alike."""
import math
import struct

import can
import dronecan
import hil_core
import pytest
from dronecan.transport import Frame, Transfer, TransferError, f16_from_f32, f32_from_f16
from hypothesis import given, settings, strategies as st

from bridges.can import dronecan_codec as dc, dsdl_table
from bridges.can.dsdl import dsdl_bytes, from_bytes

uavcan = dronecan.uavcan
f16 = st.floats(width=32, allow_nan=False) | st.sampled_from([0.0, -0.0, 1e-8, 6.1e-5, 65504.0, 65520.0, 1e9, -1e9,
                                                             math.inf, -math.inf])


def _reference_frames(payload, node_id: int, tid: int, priority: int = 16) -> list[tuple[int, bytes]]:
    t = Transfer(transfer_id=tid, source_node_id=node_id, payload=payload, transfer_priority=priority,
                 service_not_message=False)
    return [(f.message_id, bytes(f.bytes)) for f in t.to_frames()]


def _reference_decode(frames: list[tuple[int, bytes]]):
    t = Transfer()
    t.from_frames([Frame(i, d) for i, d in frames])
    return t.payload


def _same_float(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


@pytest.mark.parametrize("dtid", [dc.DTID_NODE_STATUS, dc.DTID_ARRAY_COMMAND, dc.DTID_ACTUATOR_STATUS,
                                  dc.DTID_RAW_COMMAND, dc.DTID_ESC_STATUS])
def test_the_signature_crcs_are_dronecans(dtid):
    # a frame of each type encoded natively decodes in dronecan only with the right CRC seed:
    # checked below per type; here the table itself, through a multi-frame transfer
    dt = dronecan.DATATYPES[(dtid, dronecan.dsdl.CompoundType.KIND_MESSAGE)]
    frames = hil_core.Codec(5).encode_raw(dtid, dt.base_crc, bytes(range(20)))
    ref = Transfer(transfer_id=0, source_node_id=5, transfer_priority=16, service_not_message=False)
    ref.payload, ref.data_type_id, ref.data_type_crc = bytes(range(20)), dtid, dt.base_crc
    assert [(i, bytes(d)) for i, d in frames] == [(f.message_id, bytes(f.bytes)) for f in ref.to_frames()]


@settings(max_examples=300, deadline=None)
@given(st.floats(width=32, allow_nan=True, allow_infinity=True))
def test_float16_conversion_is_libuavcans(x):
    ours = struct.unpack("<H", bytes(hil_core.Codec(1).encode(dc.ActuatorStatus(0, x, 0.0, 0.0, 0))[0][1][3:5]))[0]
    sat = max(-65504.0, min(65504.0, x)) if not math.isnan(x) else x
    assert ours == f16_from_f32(sat)
    assert _same_float(hil_core.ActuatorStatus(position=f32_from_f16(ours)).position, f32_from_f16(ours))


@settings(max_examples=150, deadline=None)
@given(uptime=st.integers(0, 2**32 - 1), health=st.integers(0, 3), mode=st.integers(0, 7),
       sub=st.integers(0, 7), vssc=st.integers(0, 65535), tid=st.integers(0, 40))
def test_node_status_frames_and_values_match(uptime, health, mode, sub, vssc, tid):
    codec = hil_core.Codec(42)
    for _ in range(tid):  # transfer ids wrap at 32
        codec.encode(dc.NodeStatus())
    ours = codec.encode(dc.NodeStatus(uptime, health, mode, sub, vssc))
    ref = uavcan.protocol.NodeStatus(uptime_sec=uptime, health=health, mode=mode, sub_mode=sub,
                                     vendor_specific_status_code=vssc)
    assert [(i, bytes(d)) for i, d in ours] == _reference_frames(ref, 42, tid & 0x1F)
    got = hil_core.Codec(1).feed(*ours[0])
    assert (got.payload.uptime_sec, got.payload.health, got.payload.mode, got.payload.sub_mode,
            got.payload.vendor_specific_status_code) == (uptime, health, mode, sub, vssc)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 255), st.integers(0, 4), f16), min_size=0, max_size=15))
def test_array_command_frames_and_values_match(cmds):
    ours = hil_core.Codec(10).encode(dc.ArrayCommand([dc.ActuatorCommand(a, t, v) for a, t, v in cmds]))
    ref = uavcan.equipment.actuator.ArrayCommand()
    for a, t, v in cmds:
        c = uavcan.equipment.actuator.Command()
        c.actuator_id, c.command_type, c.command_value = a, t, v
        ref.commands.append(c)
    frames = _reference_frames(ref, 10, 0)
    assert [(i, bytes(d)) for i, d in ours] == frames
    dec = hil_core.Codec(99)
    got = [dec.feed(i, d) for i, d in ours][-1]
    want = _reference_decode(frames)
    assert [(c.actuator_id, c.command_type) for c in got.payload.commands] == \
        [(c.actuator_id, c.command_type) for c in want.commands]
    assert all(_same_float(a.command_value, b.command_value) for a, b in zip(got.payload.commands, want.commands))
    assert got.frames == len(frames) and dec.stats.bad_transfers == 0


@settings(max_examples=150, deadline=None)
@given(st.lists(st.integers(-20000, 20000), min_size=0, max_size=20))
def test_raw_command_frames_and_values_match(cmd):
    ours = hil_core.Codec(10).encode(dc.RawCommand(cmd))
    ref = uavcan.equipment.esc.RawCommand()
    ref.cmd = cmd
    frames = _reference_frames(ref, 10, 0)
    assert [(i, bytes(d)) for i, d in ours] == frames
    dec = hil_core.Codec(99)
    got = [dec.feed(i, d) for i, d in ours][-1]
    assert list(got.payload.cmd) == list(_reference_decode(frames).cmd)


@settings(max_examples=150, deadline=None)
@given(aid=st.integers(0, 255), pos=f16, force=f16, speed=f16, pct=st.integers(-5, 200))
def test_actuator_status_frames_and_values_match(aid, pos, force, speed, pct):
    ours = hil_core.Codec(11).encode(dc.ActuatorStatus(aid, pos, force, speed, pct))
    ref = uavcan.equipment.actuator.Status(actuator_id=aid, position=pos, force=force, speed=speed,
                                           power_rating_pct=max(0, min(127, pct)))
    frames = _reference_frames(ref, 11, 0)
    assert [(i, bytes(d)) for i, d in ours] == frames
    dec = hil_core.Codec(99)
    got = [dec.feed(i, d) for i, d in ours][-1].payload
    want = _reference_decode(frames)
    assert got.actuator_id == want.actuator_id and got.power_rating_pct == want.power_rating_pct
    assert all(_same_float(getattr(got, k), getattr(want, k)) for k in ("position", "force", "speed"))


@settings(max_examples=150, deadline=None)
@given(err=st.integers(0, 2**32 - 1), volt=f16, cur=f16, temp=f16, rpm=st.integers(-300000, 300000),
       pct=st.integers(0, 127), idx=st.integers(0, 31))
def test_esc_status_frames_and_values_match(err, volt, cur, temp, rpm, pct, idx):
    ours = hil_core.Codec(13).encode(dc.EscStatus(err, volt, cur, temp, rpm, pct, idx))
    ref = uavcan.equipment.esc.Status(error_count=err, voltage=volt, current=cur, temperature=temp, rpm=rpm,
                                      power_rating_pct=pct, esc_index=idx)
    frames = _reference_frames(ref, 13, 0)
    assert len(frames) == 3 and [(i, bytes(d)) for i, d in ours] == frames
    dec = hil_core.Codec(99)
    got = [dec.feed(i, d) for i, d in ours][-1].payload
    want = _reference_decode(frames)
    assert (got.error_count, got.rpm, got.power_rating_pct, got.esc_index) == \
        (want.error_count, want.rpm, want.power_rating_pct, want.esc_index)
    assert all(_same_float(getattr(got, k), getattr(want, k)) for k in ("voltage", "current", "temperature"))


def test_frames_from_dronecan_decode_natively():
    ref = uavcan.equipment.esc.Status(error_count=3, voltage=22.2, current=1.5, temperature=300.0, rpm=-1200,
                                      power_rating_pct=10, esc_index=1)
    dec = hil_core.Codec(99)
    got = [dec.feed(i, d) for i, d in _reference_frames(ref, 20, 7)]
    assert got[:2] == [None, None] and got[2].source_node_id == 20 and got[2].transfer_id == 7
    assert got[2].payload.rpm == -1200 and got[2].payload.voltage == pytest.approx(22.2, abs=0.02)


def test_a_bad_crc_is_rejected_by_both_and_counted():
    frames = _reference_frames(uavcan.equipment.actuator.ArrayCommand(commands=[
        uavcan.equipment.actuator.Command(actuator_id=0, command_value=0.25),
        uavcan.equipment.actuator.Command(actuator_id=1, command_value=-0.5)]), 10, 3)
    bad = bytearray(frames[0][1])
    bad[0] ^= 0x01  # the CRC's low byte
    frames[0] = (frames[0][0], bytes(bad))
    with pytest.raises(TransferError, match="CRC"):
        _reference_decode(frames)
    dec = hil_core.Codec(99)
    assert [dec.feed(i, d) for i, d in frames] == [None, None]
    assert dec.stats.bad_transfers == 1 and "CRC mismatch" in dec.stats.last_errors[0]


@pytest.mark.parametrize("mangle, why", [
    (lambda f: [f[1]], "continuation without a start"),
    (lambda f: [f[0], (f[1][0], f[1][1][:-1] + bytes([f[1][1][-1] ^ 0x20]))], "Toggle"),
    (lambda f: [(f[0][0], b"")], "not a DroneCAN frame"),
])
def test_broken_multi_frame_transfers_are_counted_and_the_next_gets_through(mangle, why):
    enc, dec = hil_core.Codec(10), hil_core.Codec(99)
    frames = enc.encode(dc.array_command({0: 0.25, 1: -0.5}))
    assert all(dec.feed(i, d) is None for i, d in mangle(frames))
    assert dec.stats.bad_transfers >= 1 and any(why in e for e in dec.stats.last_errors)
    ok = [dec.feed(i, d) for i, d in enc.encode(dc.array_command({0: 0.1}))]
    assert ok[-1] is not None and ok[-1].payload.commands[0].command_value == pytest.approx(0.1, abs=1e-3)


def test_get_node_info_service_frames_match_dronecan():
    resp = uavcan.protocol.GetNodeInfo.Response()
    resp.name = "doublebee.tilt_left"
    resp.status.uptime_sec = 12
    ours = dc.DroneCanCodec(11).encode_service_bytes(dc.DTID_GET_NODE_INFO, dsdl_bytes(resp), 10, request=False,
                                                     transfer_id=5)
    t = Transfer(transfer_id=5, source_node_id=11, dest_node_id=10, payload=resp, transfer_priority=16,
                 service_not_message=True, request_not_response=False)
    assert [(m.arbitration_id, bytes(m.data)) for m in ours] == [(f.message_id, bytes(f.bytes)) for f in t.to_frames()]
    dec = dc.DroneCanCodec(10)
    got = [dec.feed(m) for m in ours][-1]
    assert got.service and not got.request and got.dest_node_id == 10 and got.source_node_id == 11
    value = from_bytes(uavcan.protocol.GetNodeInfo, got.payload, mode="response")
    assert bytes(value.name).decode() == "doublebee.tilt_left" and value.status.uptime_sec == 12
    assert dc.node_info_name(got.payload) == "doublebee.tilt_left"  # the emulated FC's reading, without dronecan
    request = dc.DroneCanCodec(10).encode_service_bytes(dc.DTID_GET_NODE_INFO, b"", 11, request=True)
    t = Transfer(transfer_id=0, source_node_id=10, dest_node_id=11, payload=uavcan.protocol.GetNodeInfo.Request(),
                 transfer_priority=16, service_not_message=True, request_not_response=True)
    assert [(m.arbitration_id, bytes(m.data)) for m in request] == [(f.message_id, bytes(f.bytes)) for f in t.to_frames()]


@settings(max_examples=60, deadline=None)
@given(name=st.text(st.characters(codec="ascii"), max_size=80), cert=st.binary(max_size=255),
       uid=st.binary(min_size=16, max_size=16), commit=st.integers(0, 2**32 - 1), uptime=st.integers(0, 2**32 - 1))
def test_the_node_name_read_without_dronecan_is_the_one_dronecan_packed(name, cert, uid, commit, uptime):
    resp = uavcan.protocol.GetNodeInfo.Response()
    resp.name, resp.status.uptime_sec, resp.software_version.vcs_commit = name, uptime, commit
    resp.hardware_version.unique_id, resp.hardware_version.certificate_of_authenticity = list(uid), list(cert)
    payload = dsdl_bytes(resp)
    assert dc.node_info_name(payload) == name
    with pytest.raises(ValueError, match="ends before its name"):
        dc.node_info_name(payload[:40 + len(cert)])


@settings(max_examples=60, deadline=None)
@given(name=st.text(st.characters(codec="ascii"), max_size=80), uid=st.binary(min_size=16, max_size=16),
       uptime=st.integers(0, 2**32 - 1), major=st.integers(0, 255), minor=st.integers(0, 255),
       hw=st.integers(0, 255))
def test_the_node_info_packed_without_dronecan_is_dronecans(name, uid, uptime, major, minor, hw):
    """What the bench's nodes answer a GetNodeInfo request with, against dronecan's packing."""
    resp = uavcan.protocol.GetNodeInfo.Response()
    resp.name, resp.status.uptime_sec, resp.hardware_version.unique_id = name, uptime, list(uid)
    resp.software_version.major, resp.software_version.minor, resp.hardware_version.major = major, minor, hw
    assert dc.node_info_response(name, uptime, uid, software=(major, minor), hardware_major=hw) == dsdl_bytes(resp)
    with pytest.raises(ValueError, match="16-byte unique id"):
        dc.node_info_response(name, uptime, uid[:15])


def test_the_dsdl_table_is_the_installed_dronecans():
    """bridges/can/dsdl_table.py stands in for `import dronecan` where only names and CRCs are
    wanted; `python -m bridges.can.dsdl_table` writes it again if this fails after an upgrade."""
    assert dsdl_table.TYPES == dsdl_table.from_dronecan()
    assert dc.type_name(1030) == "uavcan.equipment.esc.RawCommand" and dc.type_name(1, service=True) == \
        "uavcan.protocol.GetNodeInfo" and dc.type_name(30000) == "30000"


def test_an_unknown_type_and_an_error_frame_are_counted():
    dec = dc.DroneCanCodec(99)
    assert dec.feed(can.Message(arbitration_id=(16 << 24) | (30000 << 8) | 5, data=b"\x01\xc0")) is None
    assert dec.feed(can.Message(is_error_frame=True)) is None
    assert dec.stats.bad_transfers == 1 and "Unrecognised message type ID 30000" in dec.stats.last_errors[0]
    assert dec.stats.error_frames == 1


def test_encoding_a_foreign_object_names_it():
    with pytest.raises(ValueError, match="cannot encode str"):
        hil_core.Codec(1).encode("hello")
