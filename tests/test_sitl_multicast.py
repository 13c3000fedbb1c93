"""`interface=sitl_multicast` (bridges/can/sitl_multicast.py), ArduPilot SITL's CAN over UDP
multicast, on loopback: the datagram layout and CRC of libraries/AP_HAL_SITL/CAN_Multicast.cpp,
a multi-frame DroneCAN transfer encoded by the `dronecan` package carried between two buses and
reassembled by the bench's codec, bad datagrams counted, a bus's own frames not heard back."""
import binascii
import socket
import struct

import can
import dronecan
import pytest
from dronecan.transport import Transfer

from bridges.can import dronecan_codec as dc
from bridges.can.sitl_multicast import MAGIC, decode_packet, encode_packet

uavcan = dronecan.uavcan


@pytest.fixture
def buses():
    made = []

    def make(channel=7):
        b = can.Bus(interface="sitl_multicast", channel=channel)
        made.append(b)
        return b
    yield make
    for b in made:
        b.shutdown()


def test_the_crc_is_ccitt_false_and_the_datagram_is_sitls_layout():
    assert binascii.crc_hqx(b"123456789", 0xFFFF) == 0x29B1  # CRC-16/CCITT-FALSE's check value
    pkt = encode_packet(can.Message(arbitration_id=0x1401550A, data=b"\x10\x20\x30", is_extended_id=True))
    magic, crc, flags, message_id = struct.unpack_from("<HHHI", pkt)
    assert (magic, flags, message_id, pkt[10:]) == (0x2934, 0, 0x1401550A | 0x80000000, b"\x10\x20\x30")
    assert crc == binascii.crc_hqx(pkt[4:], 0xFFFF) and len(pkt) == 13
    back = decode_packet(pkt)
    assert (back.arbitration_id, back.is_extended_id, bytes(back.data)) == (0x1401550A, True, b"\x10\x20\x30")


def test_a_dronecan_transfer_crosses_between_two_buses(buses):
    fc, node = buses(), buses()
    msg = uavcan.equipment.actuator.ArrayCommand(commands=[
        uavcan.equipment.actuator.Command(actuator_id=3, command_type=0, command_value=0.25),
        uavcan.equipment.actuator.Command(actuator_id=4, command_type=0, command_value=-0.5)])
    t = Transfer(transfer_id=7, source_node_id=10, payload=msg, transfer_priority=16, service_not_message=False)
    frames = t.to_frames()
    assert len(frames) > 1  # multi-frame: the transfer CRC and toggles cross too
    for f in frames:
        fc.send(can.Message(arbitration_id=f.message_id, data=bytes(f.bytes), is_extended_id=True))
    codec, got = dc.DroneCanCodec(0), []
    while (m := node.recv(1.0)) is not None:
        if (r := codec.feed(m)) is not None:
            got.append(r)
            break
    assert len(got) == 1 and got[0].source_node_id == 10 and got[0].data_type_id == dc.DTID_ARRAY_COMMAND
    assert [(c.actuator_id, c.command_value) for c in got[0].payload.commands] == [(3, 0.25), (4, -0.5)]
    assert fc.recv(0.1) is None  # its own frames are not heard back


def test_bad_datagrams_are_counted_and_skipped(buses):
    node = buses(channel=6)  # not the crossing test's bus 7: xdist runs the two at once, and each would hear the other
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    good = encode_packet(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
    bad_crc = good[:2] + bytes([good[2] ^ 1]) + good[3:]
    for d in (b"\x34\x29", struct.pack("<HHHI", 0x1234, 0, 0, 1), bad_crc, good):
        raw.sendto(d, node.group)
    m = node.recv(1.0)
    assert m is not None and (m.arbitration_id, m.is_extended_id, bytes(m.data)) == (0x123, False, b"\x01")
    assert node.bad_packets == 3 and MAGIC == 0x2934
    raw.close()


def test_a_bad_channel_is_refused():
    with pytest.raises(can.CanInitializationError, match="channel 12 is not a SITL bus"):
        can.Bus(interface="sitl_multicast", channel=12)
