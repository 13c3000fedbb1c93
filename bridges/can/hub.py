"""A socketcand-compatible CAN hub on 127.0.0.1, so several processes share one virtual bus.

The loopback target's bus is a hub in the bench's own process (`CanHub(local=True)`), served
by the bench as it reads the bus: its nodes are the hub's local end (`HubBus`, a python-can
bus), and the emulated FC, and any tool that joins (`bridges.can.play_node`), connect over
TCP with python-can's `socketcand` interface. Nobody waits in a poll on the hub's sockets, so
a frame costs its sender one write and wakes no process; a frame the local end sends is in
every client's socket when `send` returns, so no echo is needed to keep lockstep. Frames
between other clients are relayed when the bench next reads the bus (every period). `python
-m bridges.can.hub` serves the same hub in a process of its own, for buses without a bench.

This kernel has no vcan, and python-can's `virtual` bus lives in one process. python-can's
`socketcand` interface speaks a small ASCII protocol over TCP; this hub implements the server
side of its raw mode (`< hi >`, `< open CH >`, `< rawmode >`, `< send ID LEN B.. >` in,
`< frame ID SECS.USECS DATA >` out, ids of more than 3 hex digits extended, 8 digits out) and
broadcasts every frame to every other client, as a bus does. Malformed commands are counted
(`malformed`) and answered `< error unknown command >`; a client that disconnects is dropped
and the others go on. Everything one read of a client carried goes out as one write per
receiver. TCP_NODELAY on every socket: without it a round trip takes ~44 ms.

The server, `CanHub`, is native (hil_core, native/src/hub.rs): it relays every frame of every
control period, so its cost is in every period; it never holds the GIL while it waits. No
package serves the server side of socketcand.

`CanHub(host="127.0.0.1", port=0, scale=None, local=False)`: `port` is the bound one; `frames`,
`error_frames` and `malformed` count live. Served by its owner (`local=True`, the bench):
`pump(timeout_s)` serves once, `local_send`/`local_recv` are the local end (`HubBus` wraps
them), `inject_error_frames(count, class)` puts error frames on the bus. Served by a thread
(a hub without a local end): `start()` serves in a native background thread (returns the
hub), `serve_forever(parent_pid=None)` in the calling thread until stop() or until
`parent_pid` is no longer the parent process (no orphan hubs; Ctrl-C or a signal handler's
exception ends it). `stop()` joins the thread, if any, and closes every socket.

`scale=(DTID, FACTOR)` is the fault injection "corrupt the command on the bus": every
actuator.ArrayCommand (1010) command_value or esc.RawCommand (1030) cmd is scaled in flight,
the transfer collected per sender, reassembled, re-framed with its transfer id and a new CRC;
other frames pass untouched (`--fc loopback:hub_scale=1030:0.5`, docs/can.md).

For the clients of a hub served by a thread, where no local end sees the bus: a client that
opens channel `<name>+echo` also gets each of its own frames back, after the hub has written
it to every other client (on loopback TCP a written frame is in the peer's socket buffer, so
the echo tells the sender its frames are there to be read), and a client that says
`< control >` instead of `< open CH >` drives the bus itself (`HubControl`): `< errors N CLASS >`
puts N error frames on the bus, which every raw client reads as socketcand's
`< error CLASS SECS.USECS >` (python-can: a Message with is_error_frame), echo clients last,
answered `< ok >` once they are written to every client. Error frames cannot be put on a real
bus from software; that needs a bus disruptor.
"""
from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path
from typing import Sequence

import can
import hil_core

CanHub = hil_core.CanHub

# SocketCAN error classes (linux/can/error.h), as a receiving controller reports them
CAN_ERR_PROT = 0x08       # a protocol violation (bit, form, stuff error)
CAN_ERR_BUSERROR = 0x80


def parse_scale(text: str) -> tuple[int, float]:
    """`DTID:FACTOR` (the scale fault, e.g. `1030:0.5`) -> (dtid, factor); ValueError if not."""
    dtid, sep, factor = text.partition(":")
    try:
        if sep:
            return int(dtid), float(factor)
    except ValueError:
        pass
    raise ValueError("expected DTID:FACTOR, e.g. 1030:0.5")


class HubBus(can.BusABC):
    """The local end of an in-process CanHub as a python-can bus: what the bench's nodes use.

    `send` puts a frame on the bus (in every client's socket on return); `recv` serves the hub
    while it waits, so the bus moves while its owner reads it. Error frames arrive as python-can
    error frames, their arbitration id the SocketCAN error class, as socketcand's do."""

    def __init__(self, hub: CanHub, channel: str = "can0", **kwargs: object) -> None:
        self.hub = hub
        self.channel_info = f"loopback CAN hub {hub.host}:{hub.port} (in the bench), channel {channel}"
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.send_many((msg,))

    def send_many(self, msgs: Sequence[can.Message]) -> None:
        """Several frames in order, in one call."""
        self.hub.local_send([(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in msgs])

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        got = self.hub.local_recv(timeout)
        if got is None:
            return None, False
        can_id, data, extended, error = got
        return can.Message(timestamp=time.time(), arbitration_id=can_id, data=data, is_extended_id=extended,
                           is_error_frame=error, channel=self.channel_info), False

    def take(self, codec: hil_core.Codec, until: tuple[int, int] | None,
             timeout_s: float) -> tuple[list[hil_core.Received], list[bytes], bool]:
        """A period's read in one native call (CanHub.local_take): the transfers up to and
        including `until` (node id, data type id), every frame as recorded, whether it came."""
        return self.hub.local_take(codec, until, timeout_s)

    def pump(self) -> None:
        """Serve the hub once without waiting: take new clients, relay between them."""
        self.hub.pump(0.0)

    def error_frames(self, count: int, err_class: int = CAN_ERR_PROT | CAN_ERR_BUSERROR) -> None:
        """Bus fault: `count` error frames on the bus, in every client's socket on return."""
        self.hub.inject_error_frames(count, err_class)

    def shutdown(self) -> None:
        super().shutdown()
        self.hub.stop()


class HubControl:
    """A control connection to a hub served by a thread (`python -m bridges.can.hub`): faults
    that belong to the bus itself."""

    def __init__(self, host: str, port: int, timeout_s: float = 2.0) -> None:
        self.where = f"CAN hub {host}:{port}"
        self.timeout_s = timeout_s
        try:
            self.sock = socket.create_connection((host, port), timeout=timeout_s)
        except OSError as exc:
            raise ConnectionError(f"{self.where}: cannot connect for fault injection: {exc}") from exc
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._buf = b""
        self._expect("hi")
        self.sock.sendall(b"< control >")
        self._expect("ok")

    def _expect(self, word: str) -> None:
        deadline = time.monotonic() + self.timeout_s
        while b">" not in self._buf:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.where}: no `< {word} >` within {self.timeout_s} s")
            data = self.sock.recv(256)
            if not data:
                raise ConnectionError(f"{self.where}: closed while waiting for `< {word} >`")
            self._buf += data
        line, _, self._buf = self._buf.partition(b">")
        got = line.strip(b"< ").decode(errors="replace")
        if got != word:
            raise RuntimeError(f"{self.where}: expected `< {word} >`, got `< {got} >`")

    def error_frames(self, count: int, err_class: int = CAN_ERR_PROT | CAN_ERR_BUSERROR) -> None:
        """Put `count` error frames on the bus; returns once every client has them."""
        self.sock.sendall(f"< errors {count} {err_class:X} >".encode())
        self._expect("ok")

    def close(self) -> None:
        self.sock.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bridges.can.hub", description="socketcand-compatible CAN hub")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=0, help="0 = a free port")
    ap.add_argument("--port-file", type=Path, help="write the bound port here once listening")
    ap.add_argument("--parent-pid", type=int, help="exit when this parent process is gone")
    ap.add_argument("--scale", metavar="DTID:FACTOR", help="fault injection: scale commands of this DroneCAN "
                                                          "type in flight, e.g. 1010:0.5 (ArrayCommand) or 1030:0.5")
    args = ap.parse_args(argv)
    try:
        scale = parse_scale(args.scale) if args.scale else None
        hub = CanHub(args.host, args.port, scale=scale)
    except ValueError as exc:
        ap.error(f"--scale {args.scale!r}: {exc}")
    if args.port_file:
        args.port_file.write_text(str(hub.port))
    print(f"CAN hub on {hub.host}:{hub.port}", file=sys.stderr, flush=True)
    try:
        hub.serve_forever(parent_pid=args.parent_pid)
    except KeyboardInterrupt:
        pass
    finally:
        hub.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
