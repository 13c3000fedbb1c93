"""MAVLink HIL codec: round trips through pymavlink's generated codec, and robust parsing."""
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil


class _Sink:
    """A Link double that keeps what is written (the pty tests cover the real link)."""
    url = "sink:"

    def __init__(self):
        self.data = b""

    def write(self, data):
        self.data += data


def _parse(data: bytes):
    mav = mavlink.MAVLink(None, 1, 1)
    mav.robust_parsing = True
    return mav.parse_buffer(data) or []


def test_hil_sensor_round_trip_and_fields_updated():
    ep = hil.MavlinkEndpoint(_Sink(), hil.SIM_SYSTEM_ID, hil.SIM_COMPONENT_ID)
    msg = hil.hil_sensor(123456, (0.5, -0.25, -9.8), (0.01, -0.02, 0.03), (0.21, 0.01, 0.43), 1013.0, 2.5, 25.0)
    ep.send([msg])
    data = ep.link.data
    assert data[0] == 0xFD and len(data) == 74  # MAVLink 2, as the brief measures
    (out,) = _parse(data)
    assert out.get_type() == "HIL_SENSOR" and out.time_usec == 123456
    assert out.zacc == pytest.approx(-9.8) and out.ygyro == pytest.approx(-0.02) and out.xmag == pytest.approx(0.21)
    assert out.abs_pressure == pytest.approx(1013.0) and out.pressure_alt == pytest.approx(2.5)
    bits = out.fields_updated
    assert bits & 0x1FF == 0x1FF                # accel, gyro, mag
    assert bits & (1 << 9) and bits & (1 << 11) and bits & (1 << 12)
    assert not bits & (1 << 10)                 # no airspeed sensor: diff_pressure not updated
    assert not bits & (1 << 31)                 # not a full reset
    assert out.get_srcSystem() == hil.SIM_SYSTEM_ID and out.get_srcComponent() == hil.SIM_COMPONENT_ID


def test_actuator_controls_round_trip_with_lockstep_flag():
    ep = hil.MavlinkEndpoint(_Sink(), hil.FC_SYSTEM_ID, hil.FC_COMPONENT_ID)
    controls = [0.5, 0.25, -0.1, 0.1, 0.75, -0.75]
    ep.send([hil.hil_actuator_controls(42, controls, mavlink.MAV_MODE_FLAG_HIL_ENABLED, lockstep=True)])
    (out,) = _parse(ep.link.data)
    assert out.time_usec == 42 and out.flags & hil.FLAG_LOCKSTEP
    assert out.controls[:6] == pytest.approx(controls) and out.controls[6:] == [0.0] * 10
    ep.link.data = b""
    ep.send([hil.hil_actuator_controls(43, controls, 0, lockstep=False)])
    assert not _parse(ep.link.data)[0].flags & hil.FLAG_LOCKSTEP


def test_distance_sensor_reports_no_target_above_max():
    seen = hil.distance_sensor(5_000, 0.42, 0.1, 12.0)
    lost = hil.distance_sensor(5_000, None, 0.1, 12.0)
    ep = hil.MavlinkEndpoint(_Sink(), 1, 51)
    ep.send([seen, lost])
    a, b = _parse(ep.link.data)
    assert a.current_distance == 42 and a.signal_quality == 100
    assert a.orientation == mavlink.MAV_SENSOR_ROTATION_PITCH_270
    assert b.current_distance > b.max_distance and b.signal_quality == 1


def test_wheel_distance_round_trip():
    ep = hil.MavlinkEndpoint(_Sink(), 1, 51)
    ep.send([hil.wheel_distance(7, (1.25, -0.5))])
    (out,) = _parse(ep.link.data)
    assert out.count == 2 and out.distance[:2] == pytest.approx([1.25, -0.5])


def test_one_corrupted_byte_costs_one_frame():
    tx = hil.MavlinkEndpoint(_Sink(), 1, 51)
    tx.send([hil.hil_sensor(i, (0, 0, -9.8), (0, 0, 0), (0.2, 0, 0.4), 1013, 0, 25) for i in range(50)])
    data = bytearray(tx.link.data)
    data[20 * 74 + 30] ^= 0xFF  # inside the payload of frame 20
    out = _parse(bytes(data))
    good = [m for m in out if m.get_type() == "HIL_SENSOR"]
    assert [m.time_usec for m in good] == [i for i in range(50) if i != 20]
    assert any(m.get_type() == "BAD_DATA" for m in out)
