"""Dynamic node-ID allocation, the node's side (UAVCAN v0, uavcan.protocol.dynamic_node_id.Allocation):
a bench node with no static id asks the bus's allocator (ArduPilot's DNA server) for one, as a
node fresh from the factory does.

The node is anonymous until then: single-frame message transfers from node 0, whose CAN id
carries a 14-bit discriminator (here the payload's CRC) and the type id's low 2 bits. It sends
its 16-byte unique id in three parts (6, 6, 4 bytes), each after the allocator has echoed what
it has so far; an echo that is not a prefix of its own id (another node's) starts it over after
a pause. The allocator's last echo, the whole id, carries the node id. Times are sim time.
"""
from __future__ import annotations

import binascii
from dataclasses import dataclass

import can

from bridges.can.dronecan_codec import DTID_ALLOCATION
from bridges.can.dsdl import dsdl_bytes, from_bytes, uavcan

Allocation = uavcan.protocol.dynamic_node_id.Allocation
PART_BYTES = 6                      # unique-id bytes in one anonymous frame (1 byte node id, 1 tail)
PRIORITY = 30                       # the spec's: allocation requests go at low priority
REQUEST_PERIOD_US = 1_000_000       # the spec's 600-1000 ms; the upper end, deterministic
FOLLOWUP_US = 10_000                # the next part soon after the echo (the spec allows 0-400 ms)


@dataclass
class DnaAllocatee:
    unique_id: bytes                 # 16 bytes
    preferred_id: int = 0            # 0: any
    confirmed: int = 0               # unique-id bytes the allocator has echoed
    next_send_us: int = REQUEST_PERIOD_US
    transfer_id: int = 0
    node_id: int | None = None       # once allocated

    def frames(self, t_us: int) -> list[can.Message]:
        """The request due now, if any (one anonymous frame)."""
        if self.node_id is not None or t_us < self.next_send_us:
            return []
        self.next_send_us = t_us + REQUEST_PERIOD_US  # no echo by then: start over
        part = self.unique_id[self.confirmed:self.confirmed + PART_BYTES]
        msg = Allocation(node_id=self.preferred_id, first_part_of_unique_id=self.confirmed == 0,
                         unique_id=list(part))
        payload = dsdl_bytes(msg)
        tail = 0xC0 | (self.transfer_id & 0x1F)  # start and end of a single-frame transfer
        self.transfer_id += 1
        discriminator = binascii.crc_hqx(payload, 0xFFFF) & 0x3FFF  # the payload's CRC-16/CCITT
        can_id = PRIORITY << 24 | discriminator << 10 | (DTID_ALLOCATION & 0x3) << 8  # service bit 0, source 0
        return [can.Message(arbitration_id=can_id, data=payload + bytes([tail]), is_extended_id=True)]

    def on_allocation(self, payload: bytes, t_us: int) -> int | None:
        """The allocator's Allocation message: the node id once the whole unique id is echoed."""
        if self.node_id is not None:
            return None
        msg = from_bytes(Allocation, payload)
        echoed = bytes(msg.unique_id)
        if not echoed or self.unique_id[:len(echoed)] != echoed:
            self.confirmed, self.next_send_us = 0, t_us + REQUEST_PERIOD_US  # another node's: wait
            return None
        if len(echoed) == len(self.unique_id):
            self.node_id = int(msg.node_id)
            return self.node_id
        self.confirmed, self.next_send_us = len(echoed), t_us + FOLLOWUP_US
        return None
