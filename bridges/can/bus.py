"""Open a python-can bus the way users already configure one.

`interface`, `channel` and `bitrate` as arguments; anything left out comes from python-can's
own configuration search (`~/.canrc`, `can.conf`, the `CAN_INTERFACE`, `CAN_CHANNEL`,
`CAN_BITRATE` environment variables), because `can.Bus` does that itself. So `can0` on
socketcan, slcan on a Cube Orange's second USB port (`interface=slcan,
channel=/dev/ttyACM1`), gs_usb, pcan or the loopback hub (`interface=hil_hub`, or python-can's
`socketcand`) all open the same way.
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

import can
from can.interfaces.socketcand.socketcand import SocketCanDaemonBus, convert_can_message_to_ascii_message

from .hub import HubBus
from .hub_client import HubClientBus


class CanConfigError(ValueError):
    """A CAN bus could not be opened; the message names the configuration tried."""


# python-can's socketcand handshake takes the server's `< ok >` to `< rawmode >` from one read and
# wants nothing after it; on a busy bus the first frames can arrive in that same read. Joining
# again is what a client can do about it.
_SOCKETCAND_HANDSHAKE_RACE = "got: '< ok >< "
HANDSHAKE_ATTEMPTS = 5


def open_bus(interface: str | None = None, channel: str | int | None = None, bitrate: int | None = None,
             **kwargs: Any) -> can.BusABC:
    given = {k: v for k, v in dict(interface=interface, channel=channel, bitrate=bitrate, **kwargs).items()
             if v is not None}
    attempt = 1
    while True:
        try:
            return can.Bus(**given)
        except (can.CanError, ValueError, OSError, ImportError, NotImplementedError) as exc:
            if isinstance(exc, can.CanError) and _SOCKETCAND_HANDSHAKE_RACE in str(exc) and attempt < HANDSHAKE_ATTEMPTS:
                attempt += 1
                continue
            cfg = ", ".join(f"{k}={v}" for k, v in given.items()) or "python-can defaults (can.conf, CAN_* env)"
            raise CanConfigError(f"CAN bus {cfg}: cannot open: {exc}") from exc


def parse_bus_spec(spec: str) -> dict[str, Any]:
    """`interface=socketcand,channel=can0,host=127.0.0.1,port=29536,tcp_tune=true` -> keyword arguments."""
    out: dict[str, Any] = {}
    for item in filter(None, spec.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise CanConfigError(f"CAN bus spec {spec!r}: {item!r} is not KEY=VALUE")
        v: Any = value
        if value.isdigit():
            v = int(value)
        elif value.lower() in ("true", "false"):
            v = value.lower() == "true"
        out[key.strip()] = v
    return out


def _socketcand_batch(bus: SocketCanDaemonBus, frames: Sequence[can.Message]) -> None:
    # socketcand's ASCII lines concatenate; its send() is one frame a sendall
    bus._tcp_send("".join(convert_can_message_to_ascii_message(m) for m in frames))


# buses that can take several frames in one write: on loopback TCP each write costs ~40 us
_BATCH_SENDERS: dict[type, Callable[[Any, Sequence[can.Message]], None]] = {
    SocketCanDaemonBus: _socketcand_batch, HubBus: HubBus.send_many, HubClientBus: HubClientBus.send_many}


def send_frames(bus: can.BusABC, frames: Sequence[can.Message]) -> None:
    """Send frames in order, in one write where the bus allows it (socketcand), else one by one."""
    if not frames:
        return
    batch = _BATCH_SENDERS.get(type(bus))
    if batch is not None:
        batch(bus, frames)
        return
    for m in frames:
        bus.send(m)
