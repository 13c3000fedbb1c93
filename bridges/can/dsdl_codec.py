"""DroneCAN transfers of any DSDL type as `dronecan` values: the sensor nodes' messages and the
services' payloads, packed and unpacked by the `dronecan` package on the native framing.

For the bench's emulated nodes and the tests; the emulated FC keeps to `dronecan_codec`, so that
its start does not parse every DSDL file.
"""
from __future__ import annotations

from typing import Any

import can
import dronecan
from dronecan.dsdl import CompoundType
from dronecan.transport import bits_from_bytes, bytes_from_bits

from .dronecan_codec import DroneCanCodec, Received

uavcan = dronecan.uavcan


def dsdl_bytes(payload: Any) -> bytes:
    """A dronecan CompoundValue's DSDL bytes (tail array optimisation on, as on classic CAN)."""
    return bytes(bytes_from_bits(payload._pack(tao=True)))


class DsdlCodec(DroneCanCodec):
    """A DroneCanCodec that takes and gives dronecan values for the types it has no native class for."""

    def encode_dsdl(self, payload: Any) -> list[can.Message]:
        """One broadcast of a dronecan CompoundValue (a sensor's message), transfer ID advanced."""
        return self.encode_bytes(dronecan.get_dronecan_data_type(payload).default_dtid, dsdl_bytes(payload))

    def encode_service(self, payload: Any, dest_node_id: int, request: bool,
                       transfer_id: int | None = None) -> list[can.Message]:
        """A service request or response of a dronecan CompoundValue (GetNodeInfo.Request(), .Response())."""
        dtid = dronecan.get_dronecan_data_type(payload).default_dtid
        return self.encode_service_bytes(dtid, dsdl_bytes(payload), dest_node_id, request, transfer_id)

    def _service(self, r: Received) -> Received | None:
        """A service transfer's DSDL decoded by dronecan; None (counted) if it does not decode."""
        # the native codec passed it, so its type is in dsdl_table, which is dronecan's (tested)
        kind = dronecan.DATATYPES[(r.data_type_id, CompoundType.KIND_SERVICE)]
        value = kind(_mode="request" if r.request else "response")
        try:
            value._unpack(bits_from_bytes(r.payload), True)
        except (ValueError, IndexError) as exc:
            self._native.count_bad_transfer(f"service {r.data_type_id} from node {r.source_node_id}: {exc}")
            return None
        r.payload = value
        return r
