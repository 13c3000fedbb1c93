"""DroneCAN (UAVCAN v0) transfers over python-can messages, with the `dronecan` package.

`dronecan` provides the DSDL types and the transfer framing (`Transfer.to_frames` /
`from_frames`: tail bytes, toggle bits, transfer IDs, the multi-frame CRC). Its own
python-can driver is not used (it calls `flush_tx_buffer`, which most python-can buses do
not implement, and passes a timeout in ms where python-can wants s), so this module drives
python-can itself. Reassembly keeps the dronecan rules and adds what a bench must report:
bad frames and CRC failures counted and skipped, lost transfers from transfer-ID gaps.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from struct import error as struct_error
from typing import Any

import can
import dronecan
from dronecan.transport import Frame, Transfer, TransferError

uavcan = dronecan.uavcan

# data type ids (the brief: uavcan.equipment.*)
DTID_NODE_STATUS = 341
DTID_ARRAY_COMMAND = 1010
DTID_ACTUATOR_STATUS = 1011
DTID_RAW_COMMAND = 1030
DTID_ESC_STATUS = 1034


DTID_GET_NODE_INFO = 1     # service


@dataclass
class Received:
    source_node_id: int
    data_type_id: int
    transfer_id: int
    payload: Any            # dronecan CompoundValue
    frames: int
    service: bool = False
    request: bool = False
    dest_node_id: int | None = None


@dataclass
class CanStats:
    frames_rx: int = 0
    frames_tx: int = 0
    transfers_rx: int = 0
    transfers_tx: int = 0
    bad_transfers: int = 0      # CRC, toggle or tail errors: skipped
    lost_transfers: int = 0     # gaps in transfer IDs, per (source, type)
    error_frames: int = 0
    bits_rx: int = 0            # for bus load: approximate frame bits on the wire
    last_errors: list[str] = field(default_factory=list)


def frame_bits(dlc: int, extended: bool = True) -> int:
    """Approximate bits of a classic CAN frame on the wire (no stuffing): for bus load %."""
    return (67 if extended else 47) + 8 * dlc


class DroneCanCodec:
    """Encode messages from one node and reassemble transfers from any, counting problems."""

    def __init__(self, node_id: int, priority: int = 16) -> None:
        self.node_id = node_id
        self.priority = priority
        self.stats = CanStats()
        self._tx_tid: dict[int, int] = {}
        self._rx_tid: dict[tuple[int, int], int] = {}
        self._partial: dict[tuple[int, int], list[Frame]] = {}

    def encode(self, payload: Any) -> list[can.Message]:
        """One broadcast transfer of payload -> python-can frames, transfer ID advanced."""
        dtid = dronecan.get_dronecan_data_type(payload).default_dtid
        tid = self._tx_tid.get(dtid, 0)
        self._tx_tid[dtid] = (tid + 1) & 0x1F
        t = Transfer(transfer_id=tid, source_node_id=self.node_id, payload=payload,
                     transfer_priority=self.priority, service_not_message=False)
        out = [can.Message(arbitration_id=f.message_id, data=bytes(f.bytes), is_extended_id=True)
               for f in t.to_frames()]
        self.stats.frames_tx += len(out)
        self.stats.transfers_tx += 1
        return out

    def encode_service(self, payload: Any, dest_node_id: int, request: bool, transfer_id: int | None = None) -> list[can.Message]:
        """A service request (transfer ID advanced) or response (echoing the request's ID)."""
        dtid = dronecan.get_dronecan_data_type(payload).default_dtid
        if transfer_id is None:
            key = -1 - dtid  # separate counters from messages
            transfer_id = self._tx_tid.get(key, 0)
            self._tx_tid[key] = (transfer_id + 1) & 0x1F
        t = Transfer(transfer_id=transfer_id, source_node_id=self.node_id, dest_node_id=dest_node_id, payload=payload,
                     transfer_priority=self.priority, service_not_message=True, request_not_response=request)
        out = [can.Message(arbitration_id=f.message_id, data=bytes(f.bytes), is_extended_id=True)
               for f in t.to_frames()]
        self.stats.frames_tx += len(out)
        self.stats.transfers_tx += 1
        return out

    def _error(self, text: str) -> None:
        self.stats.bad_transfers += 1
        if len(self.stats.last_errors) < 20:
            self.stats.last_errors.append(text)

    def feed(self, msg: can.Message) -> Received | None:
        """Add one frame; return the transfer it completes, if any."""
        st = self.stats
        if msg.is_error_frame:
            st.error_frames += 1
            return None
        st.frames_rx += 1
        st.bits_rx += frame_bits(msg.dlc, msg.is_extended_id)
        if not msg.is_extended_id or not msg.data:
            self._error(f"frame {msg.arbitration_id:x}: not a DroneCAN frame")
            return None
        frame = Frame(msg.arbitration_id, msg.data)
        key = frame.transfer_key
        if frame.start_of_transfer:
            self._partial[key] = [frame]
        elif key in self._partial:
            self._partial[key].append(frame)
        else:
            self._error(f"frame {msg.arbitration_id:x}: continuation without a start")
            return None
        if not frame.end_of_transfer:
            if len(self._partial[key]) > 64:  # runaway: drop
                del self._partial[key]
                self._error(f"frame {msg.arbitration_id:x}: transfer too long")
            return None
        frames = self._partial.pop(key)
        t = Transfer()
        try:
            t.from_frames(frames)
        except (TransferError, KeyError, ValueError, IndexError, struct_error) as exc:
            self._error(f"transfer {msg.arbitration_id:x}: {exc}")
            return None
        st.transfers_rx += 1
        if t.service_not_message:
            return Received(t.source_node_id, t.data_type_id, t.transfer_id, t.payload, len(frames),
                            service=True, request=bool(t.request_not_response), dest_node_id=t.dest_node_id)
        src, dtid, tid = t.source_node_id, t.data_type_id, t.transfer_id
        prev = self._rx_tid.get((src, dtid))
        if prev is not None:
            st.lost_transfers += (tid - prev - 1) & 0x1F
        self._rx_tid[(src, dtid)] = tid
        return Received(src, dtid, tid, t.payload, len(frames))


# --- message builders -------------------------------------------------------------------
def array_command(positions: dict[int, float]) -> Any:
    """actuator.ArrayCommand with COMMAND_TYPE_UNITLESS values (-1..1) per actuator id."""
    cmds = []
    for aid, value in sorted(positions.items()):
        c = uavcan.equipment.actuator.Command()
        c.actuator_id = aid
        c.command_type = c.COMMAND_TYPE_UNITLESS
        c.command_value = float(value)
        cmds.append(c)
    m = uavcan.equipment.actuator.ArrayCommand()
    m.commands = cmds
    return m


def raw_command(values: list[float]) -> Any:
    """esc.RawCommand: -1..1 scaled to int14 (+-8191) per ESC index."""
    m = uavcan.equipment.esc.RawCommand()
    m.cmd = [max(-8191, min(8191, round(v * 8191))) for v in values]
    return m


def node_status(uptime_s: int, health: int = 0, mode: int = 0) -> Any:
    m = uavcan.protocol.NodeStatus()
    m.uptime_sec = uptime_s
    m.health = health
    m.mode = mode
    return m
