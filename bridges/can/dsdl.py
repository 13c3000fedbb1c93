"""DSDL values of the `dronecan` package as bytes and back: for the emulated nodes whose messages
have no native class (the sensor nodes, node-ID allocation), and as the tests' reference.

Framing stays `dronecan_codec`'s (`DroneCanCodec.encode_bytes`). Only what imports this module
parses dronecan's DSDL files, half a second of CPU: the emulated FC and a bench without sensor
nodes do not.
"""
from __future__ import annotations

from typing import Any

import dronecan
from dronecan.transport import bits_from_bytes, bytes_from_bits

uavcan = dronecan.uavcan


def dsdl_bytes(value: Any) -> bytes:
    """A dronecan CompoundValue's DSDL bytes (tail array optimisation on, as on classic CAN)."""
    return bytes(bytes_from_bits(value._pack(tao=True)))


def data_type_id(value: Any) -> int:
    """The default data type id of a dronecan CompoundValue's type (uavcan.equipment.gnss.Fix2: 1063)."""
    return dronecan.get_dronecan_data_type(value).default_dtid


def from_bytes(kind: Any, data: bytes, mode: str | None = None) -> Any:
    """A dronecan value of `kind` (a message, or a service's "request" or "response" by `mode`)
    from its DSDL bytes; ValueError or IndexError when they do not decode."""
    value = kind() if mode is None else kind(_mode=mode)
    value._unpack(bits_from_bytes(data), True)
    return value
