"""`interface=hil_hub`: a python-can bus on a socketcand server, with the framing native.

The emulated FC's CAN link to the bench's loopback hub (bridges/can/hub.py). It speaks the
same socketcand raw mode as python-can's `socketcand` interface, which stays the way to any
other socketcand server; here the client is `hil_core.CanClient` (native/src/canclient.rs),
because the FC meets its CAN every control cycle: `drain(codec)` and `send_payloads(codec,
payloads)` are one native call each (bridges/can/dronecan_codec.py uses them), where
python-can's client parses and builds a `can.Message` per frame in Python. `send`/`recv` are
python-can's frame API on the same connection, for tools.

Registered with python-can as an entry point (pyproject.toml, `can.interface`), so
`can.Bus(interface="hil_hub", channel="can0", host="127.0.0.1", port=N)` opens it.
"""
from __future__ import annotations

import time

import can
import hil_core


class HubClientBus(can.BusABC):
    def __init__(self, channel: str = "can0", host: str = "127.0.0.1", port: int | None = None,
                 timeout_s: float = 5.0, **kwargs: object) -> None:
        if port is None:
            raise ValueError("interface hil_hub: port= is required (the hub's TCP port)")
        try:
            self.client = hil_core.CanClient(str(host), int(port), str(channel), float(timeout_s))
        except ConnectionError as exc:
            raise can.CanInitializationError(str(exc)) from exc
        self.channel_info = self.client.name
        super().__init__(channel=channel, **kwargs)

    def fileno(self) -> int:
        return self.client.fileno()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.send_many((msg,))

    def send_many(self, msgs) -> None:
        """Several frames in order, in one write."""
        try:
            self.client.send([(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in msgs])
        except ConnectionError as exc:
            raise can.CanOperationError(str(exc)) from exc

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            got = self.client.recv(timeout)
        except ConnectionError as exc:
            raise can.CanOperationError(str(exc)) from exc
        if got is None:
            return None, False
        can_id, data, extended, error = got
        return can.Message(timestamp=time.time(), arbitration_id=can_id, data=data, is_extended_id=extended,
                           is_error_frame=error, channel=self.channel_info, is_rx=True), False

    def drain(self, codec: hil_core.Codec) -> list[hil_core.Received]:
        """Every frame readable now into codec: the transfers completed (one native call)."""
        try:
            return self.client.drain(codec)
        except ConnectionError as exc:
            raise can.CanOperationError(str(exc)) from exc

    def send_payloads(self, codec: hil_core.Codec, payloads: list) -> int:
        """Native payloads as broadcasts of codec's node, in one write; the number of frames."""
        try:
            return self.client.send_payloads(codec, payloads)
        except ConnectionError as exc:
            raise can.CanOperationError(str(exc)) from exc

    def shutdown(self) -> None:
        super().shutdown()
        self.client.close()
