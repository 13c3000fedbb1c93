"""DroneCAN (UAVCAN v0) transfers over python-can messages, with the native codec.

The period's hot transfers (NodeStatus, actuator.ArrayCommand, actuator.Status,
esc.RawCommand, esc.Status) are encoded and reassembled by `hil_core` (native/src/dronecan.rs):
framing, transfer IDs, the multi-frame CRC, bad frames and CRC failures counted and skipped,
lost transfers from transfer-ID gaps. Their payloads are the native classes re-exported here.
Every other type `dronecan` knows is framed natively too, its base CRC from `dsdl_table`, its
payload DSDL bytes: `dsdl.py` packs and unpacks those with the `dronecan` package (the sensor
nodes' messages), and the GetNodeInfo response is packed and read here by hand. `dronecan` is
also the reference the native codec is tested against (tests/test_native_dronecan.py). This
module does not import it: its DSDL parse was most of an emulated FC's start. python-can stays the transport, for its breadth of real
adapters; `dronecan`'s own python-can driver is not used (it calls `flush_tx_buffer`, which
most python-can buses lack, and passes a timeout in ms where python-can wants s).
"""
from __future__ import annotations

import time
from typing import Any, Callable

import can
import hil_core

from .bus import send_frames
from .dsdl_table import TYPES
from .hub import HubBus
from .hub_client import HubClientBus

# the hot payloads (native)
NodeStatus = hil_core.NodeStatus
ActuatorCommand = hil_core.ActuatorCommand
ArrayCommand = hil_core.ArrayCommand
RawCommand = hil_core.RawCommand
ActuatorStatus = hil_core.ActuatorStatus
EscStatus = hil_core.EscStatus
Received = hil_core.Received
CanStats = hil_core.CanStats
frame_bits = hil_core.frame_bits   # approximate bits of a classic frame on the wire, for bus load %

DTID_NODE_STATUS = hil_core.DTID_NODE_STATUS
DTID_ARRAY_COMMAND = hil_core.DTID_ARRAY_COMMAND
DTID_ACTUATOR_STATUS = hil_core.DTID_ACTUATOR_STATUS
DTID_RAW_COMMAND = hil_core.DTID_RAW_COMMAND
DTID_ESC_STATUS = hil_core.DTID_ESC_STATUS
DTID_GET_NODE_INFO = 1     # service
DTID_ALLOCATION = 1        # uavcan.protocol.dynamic_node_id.Allocation, a message

# the cold types' base CRCs, so that their multi-frame transfers reassemble and count as good:
# a real firmware's bus carries many (ArduPilot's arming status, indications, node-ID allocation)
_COLD_CRCS = {key: crc for key, (_, crc) in TYPES.items()}


def type_name(data_type_id: int, service: bool = False) -> str:
    """A data type's DSDL name (uavcan.equipment.esc.RawCommand), or its number if unknown."""
    t = TYPES.get((data_type_id, service))
    return t[0] if t is not None else str(data_type_id)


# GetNodeInfo.Response: every field before the name is whole bytes: status (7: uptime_sec u32,
# health, mode and sub_mode in one byte, a vendor code u16), software_version (15: major, minor,
# flags, vcs_commit u32, image_crc u64), hardware_version's major, minor and unique_id (18), its
# certificate (a length byte and that many); the name is the rest (the tail array takes no
# length on classic CAN). Little-endian, as all of UAVCAN v0. Both checked against dronecan.
_NODE_INFO_CERT_AT = 7 + 15 + 18


def node_info_response(name: str, uptime_s: int, unique_id: bytes, software: tuple[int, int] = (0, 1),
                       hardware_major: int = 1) -> bytes:
    """A GetNodeInfo response's DSDL bytes: health OK, no certificate, no VCS commit or image CRC."""
    if len(unique_id) != 16 or len(name.encode()) > 80:
        raise ValueError(f"GetNodeInfo: a 16-byte unique id and a name of 80 bytes at most (got {len(unique_id)}, "
                         f"{name!r})")
    status = (uptime_s & 0xFFFFFFFF).to_bytes(4, "little") + bytes(3)
    version = bytes([software[0], software[1], 0]) + bytes(12)
    return status + version + bytes([hardware_major, 0]) + unique_id + b"\0" + name.encode()


def node_info_name(payload: bytes) -> str:
    """The node name in a GetNodeInfo response's DSDL bytes."""
    cert_len_at = _NODE_INFO_CERT_AT
    if len(payload) <= cert_len_at or len(payload) < cert_len_at + 1 + payload[cert_len_at]:
        raise ValueError(f"a GetNodeInfo response of {len(payload)} bytes ends before its name")
    name = payload[cert_len_at + 1 + payload[cert_len_at]:]
    if len(name) > 80:
        raise ValueError(f"a GetNodeInfo response's name of {len(name)} bytes is over 80")
    return name.decode(errors="replace")


# buses that frame and reassemble natively: a cycle's CAN is one call each way
_NATIVE_DRAIN: dict[type, Callable[[Any, hil_core.Codec], list[Received]]] = {HubClientBus: HubClientBus.drain}
_NATIVE_SEND: dict[type, Callable[[Any, hil_core.Codec, list[Any]], int]] = {HubClientBus: HubClientBus.send_payloads}
_NATIVE_TAKE: dict[type, Callable[..., tuple[list[Received], list[bytes], bool]]] = {HubBus: HubBus.take}


def frame_record(m: can.Message) -> bytes:
    """A CAN frame as recorded: u32 little-endian id (bit 31 = extended) then the data bytes."""
    return (m.arbitration_id | (0x80000000 if m.is_extended_id else 0)).to_bytes(4, "little") + bytes(m.data)


def _frames(raw: list[tuple[int, bytes]]) -> list[can.Message]:
    return [can.Message(arbitration_id=i, data=d, is_extended_id=True) for i, d in raw]


class DroneCanCodec:
    """Encode transfers from one node and reassemble transfers from any, counting problems."""

    def __init__(self, node_id: int, priority: int = 16) -> None:
        self.node_id = node_id
        self._native = hil_core.Codec(node_id, priority, extra_types=_COLD_CRCS)

    @property
    def stats(self) -> CanStats:
        return self._native.stats

    def encode(self, payload: Any) -> list[can.Message]:
        """One broadcast of a native payload -> python-can frames, transfer ID advanced."""
        return _frames(self._native.encode(payload))

    def encode_bytes(self, data_type_id: int, payload: bytes) -> list[can.Message]:
        """One broadcast of a type's DSDL bytes (any type in `dsdl_table`), transfer ID advanced."""
        return _frames(self._native.encode_raw(data_type_id, self._crc(data_type_id, False), payload))

    def encode_service_bytes(self, data_type_id: int, payload: bytes, dest_node_id: int, request: bool,
                             transfer_id: int | None = None) -> list[can.Message]:
        """A service request (transfer ID advanced) or response (echoing the request's ID) of a
        service's DSDL bytes (GetNodeInfo's request is empty)."""
        return _frames(self._native.encode_service(data_type_id, self._crc(data_type_id, True), payload,
                                                   dest_node_id, request, transfer_id))

    def feed(self, msg: can.Message) -> Received | None:
        """Add one frame; return the transfer it completes, if any."""
        return self._native.feed(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_error_frame)

    def drain(self, bus: can.BusABC) -> list[Received]:
        """The transfers completed by every frame readable on bus now, without waiting."""
        native = _NATIVE_DRAIN.get(type(bus))
        if native is None:
            out = []
            while (msg := bus.recv(0.0)) is not None:
                if (r := self.feed(msg)) is not None:
                    out.append(r)
            return out
        return native(bus, self._native)

    def take(self, bus: can.BusABC, until: tuple[int, int] | None,
             timeout_s: float) -> tuple[list[Received], list[bytes], bool]:
        """Read bus up to and including the first broadcast of data type until[1] from node
        until[0], waiting up to timeout_s for it (until None: every frame there now). Returns
        the transfers completed, every frame read as recorded (`frame_record`), and whether
        `until` came. Frames after it stay on the bus for the next read."""
        native = _NATIVE_TAKE.get(type(bus))
        if native is not None:
            return native(bus, self._native, until, timeout_s)
        deadline = time.monotonic() + timeout_s
        done, frames = [], []
        while (msg := bus.recv(max(0.0, deadline - time.monotonic()))) is not None:
            if not msg.is_error_frame:
                frames.append(frame_record(msg))
            r = self.feed(msg)
            if r is None:
                continue
            done.append(r)
            if until is not None and not r.service and (r.source_node_id, r.data_type_id) == until:
                return done, frames, True
        return done, frames, False

    def send(self, bus: can.BusABC, payloads: list[Any]) -> None:
        """Native payloads as this node's broadcasts, in order, in one write where the bus allows."""
        native = _NATIVE_SEND.get(type(bus))
        if native is None:
            send_frames(bus, [f for p in payloads for f in self.encode(p)])
        elif payloads:
            native(bus, self._native, payloads)

    def _crc(self, data_type_id: int, service: bool) -> int:
        crc = _COLD_CRCS.get((data_type_id, service))
        if crc is None:
            raise ValueError(f"no DroneCAN {'service' if service else 'message'} type {data_type_id} "
                             "in bridges/can/dsdl_table.py")
        return crc


# --- message builders -------------------------------------------------------------------
def array_command(positions: dict[int, float]) -> ArrayCommand:
    """actuator.ArrayCommand with COMMAND_TYPE_UNITLESS values (-1..1) per actuator id."""
    return ArrayCommand([ActuatorCommand(aid, ActuatorCommand.COMMAND_TYPE_UNITLESS, float(v))
                         for aid, v in sorted(positions.items())])


def raw_command(values: list[float]) -> RawCommand:
    """esc.RawCommand: -1..1 scaled to int14 (+-8191) per ESC index."""
    return RawCommand([max(-8191, min(8191, round(v * 8191))) for v in values])


def node_status(uptime_s: int, health: int = 0, mode: int = 0) -> NodeStatus:
    return NodeStatus(uptime_s, health, mode)
