"""`interface=sitl_multicast`: ArduPilot SITL's CAN bus, UDP multicast, as a python-can bus.

ArduPilot SITL puts each of its CAN buses on a multicast group (`SIM_CAN_TYPE1 = MulticastUDP`,
libraries/AP_HAL_SITL/CAN_Multicast.cpp): bus N is 239.65.82.N, port 57732, and each frame is one
datagram, little-endian `<magic u16 = 0x2934><crc16 u16><flags u16><message_id u32><data>`: flag
0x0001 marks CAN FD, bit 31 of message_id an extended id, and the CRC is CRC-16/CCITT-FALSE
(init 0xFFFF) over flags, message_id and data. Every member hears every frame, so this bus drops
the datagrams it sent itself (multicast loop-back), as SITL does. A datagram that is too short,
has another magic or a bad CRC is counted in `bad_packets` and skipped.

`interface_address` picks the interface the group is joined on and sent from: 127.0.0.1 by
default, so the traffic stays on this machine. `socket_factory` makes the bus's two UDP sockets
(the default: in this process's network); a firmware's private network namespace hands out its
own (hil/targets/netns.py), so the bus is the one inside. A SITL of this ArduPilot (4.7.0-dev, 2598e9d4)
sends by the default route instead; later ones take `SITL_MULTICAST_IF_ADDR=127.0.0.1`
(docs/sitl.md).

Registered with python-can as an entry point (pyproject.toml), so
`can.Bus(interface="sitl_multicast", channel=0)` opens bus 0.
"""
from __future__ import annotations

import binascii
import select
import socket
import struct
import time
from typing import Callable

import can

MAGIC = 0x2934
PORT = 57732
GROUP_BASE = "239.65.82."
FLAG_CANFD = 0x0001
EXTENDED = 0x80000000
_HEADER = struct.Struct("<HHHI")


def encode_packet(msg: can.Message) -> bytes:
    """One frame as SITL's multicast datagram."""
    flags = FLAG_CANFD if msg.is_fd else 0
    body = struct.pack("<HI", flags, msg.arbitration_id | (EXTENDED if msg.is_extended_id else 0)) + bytes(msg.data)
    return struct.pack("<HH", MAGIC, binascii.crc_hqx(body, 0xFFFF)) + body


def decode_packet(data: bytes) -> can.Message | None:
    """A datagram -> the frame, or None if it is not a valid one."""
    if len(data) < _HEADER.size:
        return None
    magic, crc, flags, message_id = _HEADER.unpack_from(data)
    if magic != MAGIC or crc != binascii.crc_hqx(data[4:], 0xFFFF):
        return None
    return can.Message(timestamp=time.time(), arbitration_id=message_id & 0x1FFFFFFF,
                       is_extended_id=bool(message_id & EXTENDED), data=data[_HEADER.size:],
                       is_fd=bool(flags & FLAG_CANFD), is_rx=True)


class SitlMulticastBus(can.BusABC):
    def __init__(self, channel: int | str = 0, port: int = PORT, interface_address: str = "127.0.0.1",
                 socket_factory: Callable[[], socket.socket] | None = None, **kwargs: object) -> None:
        try:
            bus = int(channel)
        except (TypeError, ValueError):
            raise can.CanInitializationError(f"interface sitl_multicast: channel {channel!r} is not a bus number") from None
        if not 0 <= bus <= 9:
            raise can.CanInitializationError(f"interface sitl_multicast: channel {bus} is not a SITL bus (0-9)")
        self.group = (GROUP_BASE + str(bus), int(port))
        self.bad_packets = 0
        try:
            make = socket_factory or (lambda: socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
            self._rx = make()
            self._rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._rx.bind((self.group[0], self.group[1]))
            self._rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                                socket.inet_aton(self.group[0]) + socket.inet_aton(interface_address))
            self._tx = make()
            self._tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(interface_address))
            self._tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            self._tx.bind((interface_address, 0))
        except OSError as exc:
            raise can.CanInitializationError(
                f"interface sitl_multicast: group {self.group[0]}:{self.group[1]} on {interface_address}: {exc}") from exc
        self._own = self._tx.getsockname()
        self.channel_info = f"SITL CAN bus {bus} (udp multicast {self.group[0]}:{self.group[1]} on {interface_address})"
        super().__init__(channel=bus, **kwargs)

    def fileno(self) -> int:
        return self._rx.fileno()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self._tx.sendto(encode_packet(msg), self.group)
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: send failed: {exc}") from exc

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not select.select([self._rx], [], [], left)[0]:
                return None, False
            data, source = self._rx.recvfrom(128)
            if source == self._own:
                continue  # our own frame, looped back
            msg = decode_packet(data)
            if msg is None:
                self.bad_packets += 1
                continue
            msg.channel = self.channel_info
            return msg, False

    def shutdown(self) -> None:
        super().shutdown()
        self._rx.close()
        self._tx.close()
