"""The native MAVLink wire (hil_core.MavlinkCodec, native/src/mavlink.rs) against pymavlink as the
reference: frames byte for byte, signing, decoding both ways, and the receive rules and counts."""
import hashlib
import math
import os
import struct

import hil_core
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.signing import SigningConfig

# a bounded run here; a longer one with HYPOTHESIS_PROFILE=long (as tests/test_hostile_input.py)
FUZZ = settings(max_examples=20_000 if os.environ.get("HYPOTHESIS_PROFILE") == "long" else 200, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])
KEY = hashlib.sha256(b"native mavlink").digest()


class _Sink:
    """A Link double: keeps what is written, reads what is queued."""
    url = "sink:test"

    def __init__(self) -> None:
        self.data = b""
        self.queue: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.data += data

    def read(self, timeout_s, wait=None) -> bytes:
        return self.queue.pop(0) if self.queue else b""


class _File:
    def __init__(self) -> None:
        self.data = b""

    def write(self, data: bytes) -> None:
        self.data += data


def _pymav(sysid: int, compid: int, key: bytes | None = None, link_id: int = 0, timestamp: int = 0) -> mavlink.MAVLink:
    """A pymavlink codec writing to a buffer, with pymavlink's own signing when given a key."""
    mav = mavlink.MAVLink(_File(), sysid, compid)
    if key is not None:
        s = mav.signing
        s.secret_key, s.link_id, s.timestamp, s.sign_outgoing = key, link_id, timestamp, True
        s.allow_unsigned_callback = lambda m, msg_id: False  # the bench's rule: unsigned is rejected
    return mav


def _codec(sysid: int = 1, compid: int = 1) -> hil_core.MavlinkCodec:
    return hil_core.MavlinkCodec(sysid, compid, hil.DIALECT, mavlink.MAVLink(None).decode, name="test:link")


def _endpoint(sysid: int = 1, compid: int = 51, signing: SigningConfig | None = None) -> hil.MavlinkEndpoint:
    return hil.MavlinkEndpoint(_Sink(), sysid, compid, signing=signing)


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


# field values: zeros (which MAVLink 2 truncates off the end of a payload), exact float32s
# (inf, nan, -0.0 included), any double in float32 range (rounded), and the integer ranges
_f32 = st.one_of(st.just(0.0), st.floats(width=32), st.floats(min_value=-3.4e38, max_value=3.4e38))
_u64 = st.one_of(st.just(0), st.integers(0, 2 ** 64 - 1))
_u32 = st.one_of(st.just(0), st.integers(0, 2 ** 32 - 1))
_u8 = st.one_of(st.just(0), st.integers(0, 255))
_sensor_args = st.tuples(_u64, *([_f32] * 13), _u32, _u8)
_controls_args = st.tuples(_u64, st.lists(_f32, min_size=16, max_size=16), _u8, _u64)


def _native_and_pymavlink(kind: str, args: tuple):
    if kind == "sensor":
        return hil_core.HilSensor(*args), mavlink.MAVLink_hil_sensor_message(*args)
    return hil_core.HilActuatorControls(*args), mavlink.MAVLink_hil_actuator_controls_message(*args)


# --- frames out ------------------------------------------------------------------------------
@FUZZ
@given(st.one_of(st.tuples(st.just("sensor"), st.lists(_sensor_args, min_size=1, max_size=4)),
                 st.tuples(st.just("controls"), st.lists(_controls_args, min_size=1, max_size=4))),
       st.integers(0, 255), _u8, _u8)
def test_hot_frames_are_byte_identical_to_pymavlinks(messages, seq0, sysid, compid):
    kind, many = messages
    pairs = [_native_and_pymavlink(kind, a) for a in many]
    mav = _pymav(sysid, compid)
    mav.seq = seq0  # the frames cross the wrap at 256 when seq0 is near it
    for _, p in pairs:
        mav.send(p)
    codec = _codec(sysid, compid)
    codec.seq = seq0
    assert codec.encode([n for n, _ in pairs]) == mav.file.data
    assert codec.seq == mav.seq == (seq0 + len(pairs)) % 256


def test_sequence_numbers_wrap_at_256_as_pymavlink_sends_them():
    mav = _pymav(1, 51)
    ep = _endpoint()
    msgs = [hil.hil_sensor(i, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0), (0.2, 0.0, 0.4), 1013.0, 0.0, 25.0) for i in range(600)]
    for m in msgs:
        mav.send(mavlink.MAVLink_hil_sensor_message(*(getattr(m, f) for f in m.fieldnames)))
    for i in range(0, 600, 50):
        ep.send(msgs[i:i + 50])
    assert ep.link.data == mav.file.data
    assert [f[4] for f in _split(ep.link.data)][250:262] == [250, 251, 252, 253, 254, 255, 0, 1, 2, 3, 4, 5]


def _split(data: bytes) -> list[bytes]:
    out, i = [], 0
    while i < len(data):
        size = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        out.append(data[i:i + size])
        i += size
    return out


@FUZZ
@given(_sensor_args, _controls_args, st.binary(min_size=32, max_size=32), _u8, st.integers(0, 2 ** 47))
def test_signed_frames_are_byte_identical_to_pymavlinks(sensor, controls, key, link_id, timestamp):
    mav = _pymav(1, 1, key, link_id, timestamp)
    codec = _codec(1, 1)
    codec.set_signing(key, link_id, timestamp)
    ns, ps = _native_and_pymavlink("sensor", sensor)
    nc, pc = _native_and_pymavlink("controls", controls)
    hb = mavlink.MAVLink_heartbeat_message(2, 8, 0x81, 3, 4, 3)
    for p in (ps, pc, hb):
        mav.send(p)
    hb.pack(mavlink.MAVLink(None))
    ours = codec.encode([ns, nc, (0, hb.get_payload())])
    assert ours == mav.file.data
    assert codec.signing_timestamp == mav.signing.timestamp == timestamp + 3


def test_native_message_pack_with_a_pymavlink_codec_is_pymavlinks_pack():
    """`msg.pack(mav)`, which tests and tools use with a pymavlink codec object: same bytes."""
    args = (5, 0.1, 0.2, -9.8, 0, 0, 0.5, 0.2, 0, 0.4, 1013.25, 0.0, 12.0, 21.5, 0x1BFF, 0)
    n, p = _native_and_pymavlink("sensor", args)
    for signed in (False, True):
        a = _pymav(1, 51, KEY if signed else None, 3, 77)
        b = _pymav(1, 51, KEY if signed else None, 3, 77)
        assert n.pack(a) == p.pack(b) and a.signing.timestamp == b.signing.timestamp
        assert n.get_srcComponent() == 51 and bytes(n.get_msgbuf()) == bytes(p.get_msgbuf())
        assert n.get_payload() == bytes(p.get_payload()) and n.get_crc() == p.get_crc()
    assert n.pack(_pymav(1, 51), force_mavlink1=True) == p.pack(_pymav(1, 51), force_mavlink1=True)


# --- frames in -------------------------------------------------------------------------------
@FUZZ
@given(_sensor_args, _controls_args)
def test_pymavlink_decodes_native_frames_and_native_decodes_pymavlinks(sensor, controls):
    for kind, args in (("sensor", sensor), ("controls", controls)):
        native, ref = _native_and_pymavlink(kind, args)
        # native frame -> pymavlink
        frame = _codec(1, 51).encode([native])
        theirs = mavlink.MAVLink(None).decode(bytearray(frame))
        # pymavlink frame -> native
        mav = _pymav(1, 51)
        mav.send(ref)
        ((raw, ours),) = _codec().feed(mav.file.data)
        assert raw == frame == mav.file.data
        assert type(ours) is type(native) and ours.get_type() == theirs.get_type()
        assert (ours.get_msgId(), ours.get_srcSystem(), ours.get_srcComponent(), ours.get_seq()) == \
               (theirs.get_msgId(), theirs.get_srcSystem(), theirs.get_srcComponent(), theirs.get_seq())
        assert bytes(ours.get_msgbuf()) == bytes(theirs.get_msgbuf()) and ours.get_crc() == theirs.get_crc()
        # (not get_payload(): pymavlink's decode cuts it at offset 6, the MAVLink 1 header, also for MAVLink 2)
        a, b = ours.to_dict(), theirs.to_dict()
        assert a.keys() == b.keys()
        for k in a:
            x, y = a[k], b[k]
            if isinstance(x, list):
                assert len(x) == len(y) and all(_same(u, v) for u, v in zip(x, y)), k
            elif isinstance(x, float):
                assert _same(x, y), k
            else:
                assert x == y, k


def test_mavlink1_frames_are_read():
    for msg in (mavlink.MAVLink_heartbeat_message(2, 8, 0, 3, 4, 3),
                mavlink.MAVLink_hil_sensor_message(9, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 0x1BFF, 0)):
        frame = msg.pack(_pymav(1, 1), force_mavlink1=True)
        assert frame[0] == 0xFE
        ((raw, got),) = _codec().feed(frame)
        assert raw == frame and got.get_type() == msg.get_type() and got.get_seq() == 0


COLD = [mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_GENERIC, 0x81, 2, 4, 3),
        mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 2, 0, 0, 0, 0, 0),
        mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_WARNING, b"Arm: only in GROUND or DECOUPLED", 0, 0),
        mavlink.MAVLink_param_value_message(b"GND_KP", 12.5, mavlink.MAV_PARAM_TYPE_REAL32, 40, 3)]


@pytest.mark.parametrize("signed", [False, True])
def test_cold_messages_round_trip_through_two_endpoints(signed):
    cfg = SigningConfig(KEY, link_id=2, wall_clock=False) if signed else None
    tx, rx = _endpoint(255, 190, cfg), _endpoint(1, 1, cfg)
    mav = _pymav(255, 190, KEY if signed else None, 2, 0)
    for m in COLD:
        mav.send(m)
    tx.send(COLD)
    assert tx.link.data == mav.file.data  # pymavlink's payload, framed natively: the same frames
    rx.link.queue = [tx.link.data]
    got = rx.receive(0.0)
    ref = mavlink.MAVLink(None)
    assert [f.msg for f in got] == [ref.decode(bytearray(f.raw)) for f in got]  # pymavlink's __eq__: fields, ids, seq, CRC
    assert [f.msg.get_type() for f in got] == ["HEARTBEAT", "COMMAND_LONG", "STATUSTEXT", "PARAM_VALUE"]
    assert got[2].msg.text == "Arm: only in GROUND or DECOUPLED" and got[3].msg.param_value == 12.5
    assert all(f.msg.get_signed() == signed and f.msg.get_link_id() == (2 if signed else None) for f in got)
    assert rx.stats.frames_rx == 4 and rx.stats.bad_frames == 0


# --- the receive rules: every frame judged and counted as pymavlink judges and counts it --------
_op = st.tuples(
    st.sampled_from(["good", "good", "good", "wrong_key", "unsigned", "replay", "bad_crc", "mavlink1"]),
    st.sampled_from(["HIL_SENSOR", "HEARTBEAT"]),
    st.integers(0, 1),      # link id
    st.integers(1, 2),      # system id
    st.sampled_from([0, 1, 2, 250, 6_000_000, 6_000_001, 10 ** 9, 10 ** 9 + 5, 2 ** 40]),  # timestamp steps
)


def _frame(kind: str, msg_kind: str, link_id: int, sysid: int, ts: int) -> bytes:
    msg = (mavlink.MAVLink_hil_sensor_message(ts, 0.1, 0.2, -9.8, 0, 0, 0, 0.2, 0, 0.4, 1013, 0, 0, 25, 0x1BFF, 0)
           if msg_kind == "HIL_SENSOR" else mavlink.MAVLink_heartbeat_message(2, 8, 0, ts % 100, 4, 3))
    key = hashlib.sha256(b"another key").digest() if kind == "wrong_key" else KEY
    signed = kind not in ("unsigned", "mavlink1")
    mav = _pymav(sysid, 1, key if signed else None, link_id, ts)
    frame = bytearray(msg.pack(mav, force_mavlink1=kind == "mavlink1"))
    if kind == "bad_crc":
        frame[12] ^= 0x40
    return bytes(frame)


@FUZZ
@given(st.lists(_op, min_size=1, max_size=25), st.sampled_from([0, 10 ** 9]))
def test_signed_receive_accepts_rejects_and_counts_as_pymavlink(ops, our_timestamp):
    ref = _pymav(1, 51, KEY, 0, our_timestamp)
    codec = _codec(1, 51)
    codec.set_signing(KEY, 0, our_timestamp)
    sent: list[bytes] = []
    for kind, msg_kind, link_id, sysid, ts in ops:
        if kind == "replay":
            if not sent:
                continue
            frame = sent[ts % len(sent)]
        else:
            frame = _frame(kind, msg_kind, link_id, sysid, ts)
            sent.append(frame)
        try:
            ref.decode(bytearray(frame))
            accepted = True
        except mavlink.MAVError:
            accepted = False
        # zeros after the frame: a start byte inside a rejected frame cannot wait for more
        got = [bytes(m.get_msgbuf()) for m in _accepted(codec, frame)]
        assert got == ([frame] if accepted else []), kind
        s = ref.signing
        assert (codec.unsigned_rejected, codec.badsig_rejected) == (s.reject_count - s.badsig_count, s.badsig_count)
        assert codec.goodsig == s.goodsig_count and codec.signed_frames == s.sig_count
        assert codec.stream_timestamps == s.stream_timestamps
        assert codec.signing_timestamp == s.timestamp


def test_the_endpoint_rejects_and_counts_unsigned_badly_signed_and_replayed_frames():
    ep = _endpoint(1, 1, SigningConfig(KEY, wall_clock=False))
    good = _frame("good", "HEARTBEAT", 0, 1, 100)
    ep.link.queue = [good, _frame("unsigned", "HEARTBEAT", 0, 1, 0), _frame("mavlink1", "HEARTBEAT", 0, 1, 0),
                     _frame("wrong_key", "HEARTBEAT", 1, 1, 500), good, _frame("good", "HEARTBEAT", 0, 1, 90),
                     _frame("good", "HIL_SENSOR", 0, 1, 101)]
    got = []
    while ep.link.queue:
        got += ep.receive(0.0)
    st_ = ep.stats
    assert [f.raw for f in got] == [good, _frame("good", "HIL_SENSOR", 0, 1, 101)]
    assert (st_.unsigned_rejected, st_.badsig_rejected) == (2, 3)  # the replay and the older one: bad signatures
    assert st_.bad_frames == 5 and st_.frames_rx == 2


def _accepted(codec: hil_core.MavlinkCodec, frame: bytes) -> list:
    """The messages a lone frame gives (zeros after it: nothing of it is left waiting)."""
    return [m for _, m in codec.feed(frame + bytes(300)) if m is not None]


def test_a_new_stream_more_than_a_minute_behind_our_clock_is_rejected():
    codec = _codec()
    codec.set_signing(KEY, 0, 10_000_000)
    assert not _accepted(codec, _frame("good", "HEARTBEAT", 0, 1, 4_000_000 - 1))
    assert _accepted(codec, _frame("good", "HEARTBEAT", 1, 1, 4_000_000))
    assert codec.badsig_rejected == 1 and codec.signing_timestamp == 10_000_000


def test_without_a_key_signed_frames_are_taken_unchecked():
    codec = _codec()
    (msg,) = _accepted(codec, _frame("wrong_key", "HIL_SENSOR", 0, 1, 5))
    assert not msg.get_signed() and codec.signed_frames == 1


# --- the stream framer -----------------------------------------------------------------------
def _sensor_stream(n: int) -> bytes:
    ep = _endpoint()
    ep.send([hil.hil_sensor(i, (0, 0, -9.8), (0, 0, 0), (0.2, 0, 0.4), 1013, 0, 25) for i in range(n)])
    return ep.link.data


def test_a_corrupted_frame_costs_its_own_bytes_and_no_good_frame():
    data = bytearray(_sensor_stream(50))
    data[20 * 74 + 30] ^= 0xFF
    found = _codec().feed(bytes(data))
    good = [m.time_usec for _, m in found if m is not None]
    assert good == [i for i in range(50) if i != 20]
    bad = [raw for raw, m in found if m is None]
    assert bad == [bytes(data[20 * 74:21 * 74])]  # one piece of bad data: the damaged frame's bytes


def test_garbage_between_frames_is_one_bad_piece_and_a_split_frame_waits():
    data = _sensor_stream(3)
    codec = _codec()
    junk = b"\x00\x11\xfd\x05\x22"  # a start byte with a short length in it: no frame there
    found = codec.feed(data[:74] + junk + data[74:100])
    assert [(raw, m is None) for raw, m in found] == [(data[:74], False), (junk, True)]
    assert codec.buffered == 26
    found = codec.feed(data[100:])
    assert [raw for raw, _ in found] == [data[74:148], data[148:]] and codec.buffered == 0
    assert codec.offset == len(data) + len(junk)


def test_an_unknown_message_id_is_bad_data():
    frame = bytearray(_sensor_stream(1))
    frame[7:10] = (12345).to_bytes(3, "little")  # not in the dialect: no CRC_EXTRA to check it with
    (found,) = _codec().feed(bytes(frame))
    assert found == (bytes(frame), None)


# --- the classes and their errors --------------------------------------------------------------
def test_native_messages_quack_like_pymavlinks():
    m = hil.hil_actuator_controls(7, [0.5, 0.25], mavlink.MAV_MODE_FLAG_HIL_ENABLED, lockstep=True)
    assert (m.get_type(), m.get_msgId(), m.get_srcSystem(), m.get_srcComponent()) == ("HIL_ACTUATOR_CONTROLS", 93, 0, 0)
    assert m.controls == [0.5, 0.25] + [0.0] * 14 and m.flags == hil.FLAG_LOCKSTEP and bytes(m.get_msgbuf()) == b""
    assert m.to_dict() == {"mavpackettype": "HIL_ACTUATOR_CONTROLS", "time_usec": 7, "controls": m.controls,
                           "mode": mavlink.MAV_MODE_FLAG_HIL_ENABLED, "flags": 1}
    assert str(m).startswith("HIL_ACTUATOR_CONTROLS {time_usec : 7, controls : [0.5, 0.25")
    s = hil.hil_sensor(1, (1, 2, 3), (4, 5, 6), (7, 8, 9), 10, 11, 12)
    assert s.fieldnames == mavlink.MAVLink_hil_sensor_message.fieldnames
    assert hil_core.HilActuatorControls.fieldnames == mavlink.MAVLink_hil_actuator_controls_message.fieldnames
    ep = _endpoint(1, 1)
    ep.send([m])
    assert m.get_srcComponent() == 1 and bytes(m.get_msgbuf()) == ep.link.data  # as pymavlink's pack leaves it


def test_errors_name_the_link_the_message_and_the_field():
    codec = _codec()
    with pytest.raises(OverflowError, match=r"test:link: HIL_SENSOR\.ygyro: 1e39 is too large for a float32 field"):
        codec.encode([hil_core.HilSensor(1, 0.0, 1.0, 0.0, 0.0, 1e39, 0, 0, 0, 0, 0, 0, 0, 0, 0)])
    with pytest.raises(ValueError, match="test:link: message id 12345 is not in the dialect"):
        codec.encode([(12345, b"\x01")])
    with pytest.raises(ValueError, match="controls: 15 values, the message has 16"):
        hil_core.HilActuatorControls(0, [0.0] * 15, 0, 0)
    bad = dict(hil.DIALECT)
    bad[107] = (bad[107][0], 64)
    with pytest.raises(ValueError, match=r"HIL_SENSOR \(107\): the dialect's payload is 64 bytes, the native layout 65"):
        hil_core.MavlinkCodec(1, 1, bad, mavlink.MAVLink(None).decode, name="x")
    with pytest.raises(ValueError, match="signing key of 5 bytes"):
        codec.set_signing(b"short", 0, 0)


def test_crc_is_pymavlinks_x25():
    for data in (b"", b"\x00", b"123456789", bytes(range(256))):
        assert hil_core.mavlink_x25(data) == mavlink.x25crc(data).crc
    assert struct.pack("<H", hil_core.mavlink_x25(b"123456789")) == struct.pack("<H", 0x6F91)  # CRC-16/MCRF4XX check value
