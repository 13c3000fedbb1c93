"""A socketcand-compatible CAN hub on 127.0.0.1, so several processes share one virtual bus.

This kernel has no vcan, and python-can's `virtual` bus lives in one process. python-can's
`socketcand` interface speaks a small ASCII protocol over TCP; this hub implements the server
side of its raw mode (`< hi >`, `< open CH >`, `< rawmode >`, `< send ID LEN B.. >` in,
`< frame ID SECS.USECS DATA >` out) and broadcasts every frame to every other client, as a
bus does. TCP_NODELAY on every socket: without it a round trip takes ~44 ms.
Hand-written because no package serves the server side of socketcand in Python.

`transform`, if given, sees each (client, can_id, data) and returns the frames to forward
instead (none, the same, or others): the hook for fault injection.

A client that opens channel `<name>+echo` also gets each of its own frames back, after the
hub has written it to every other client. On loopback TCP a written frame is in the peer's
socket buffer, so the echo tells the sender its frames are there to be read: the bench uses
this to keep lockstep deterministic with CAN (docs/can.md).

A client that says `< control >` instead of `< open CH >` drives the bus itself, for fault
injection (`HubControl`): `< errors N CLASS >` puts N error frames on the bus, which every
raw client reads as socketcand's `< error CLASS SECS.USECS >` (python-can: a Message with
is_error_frame). The hub answers `< ok >` once they are written to every client, so the bench
knows they are in the FC's socket before it writes the period's HIL_SENSOR. Error frames
cannot be put on a real bus from software; that needs a bus disruptor.
"""
from __future__ import annotations

import argparse
import os
import selectors
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Callable

Transform = Callable[[int, int, bytes], list[tuple[int, bytes]]]


class _Client:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buf = b""
        self.state = "hi"     # hi -> open -> raw
        self.frames_in = 0
        self.echo = False     # opened as "<channel>+echo": gets its own frames back, after everyone else


class CanHub:
    def __init__(self, host: str = "127.0.0.1", port: int = 0, transform: Transform | None = None) -> None:
        self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._server.bind((host, port))
        self._server.listen(16)
        self.host, self.port = self._server.getsockname()
        self.transform = transform
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._server, selectors.EVENT_READ)
        self._clients: dict[socket.socket, _Client] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames = 0
        self.error_frames = 0
        self.malformed = 0
        self._out: dict[_Client, list[bytes]] = {}

    # --- life cycle ----------------------------------------------------------------------
    def start(self) -> "CanHub":
        """Serve in a background thread (tests, or a bench that hosts the hub)."""
        self._thread = threading.Thread(target=self.serve_forever, name="can-hub", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=2)
        for c in list(self._clients.values()):
            c.sock.close()
        self._server.close()

    def serve_forever(self, parent_pid: int | None = None) -> None:
        """Serve until stop(), or until the parent process is gone (no orphan hubs)."""
        while not self._stop.is_set():
            if parent_pid is not None and os.getppid() != parent_pid:
                return
            for key, _ in self._sel.select(timeout=0.1):
                if key.fileobj is self._server:
                    self._accept()
                else:
                    self._read(self._clients[key.fileobj])  # type: ignore[index]

    # --- protocol ----------------------------------------------------------------------------
    def _accept(self) -> None:
        sock, _ = self._server.accept()
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._clients[sock] = _Client(sock)
        self._sel.register(sock, selectors.EVENT_READ)
        sock.sendall(b"< hi >")

    def _drop(self, c: _Client) -> None:
        self._sel.unregister(c.sock)
        del self._clients[c.sock]
        c.sock.close()

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(65536)
        except ConnectionError:
            data = b""
        if not data:
            self._drop(c)
            return
        c.buf += data
        self._out: dict[_Client, list[bytes]] = {}
        while True:
            start = c.buf.find(b"<")
            end = c.buf.find(b">", start + 1)
            if start < 0 or end < 0:
                c.buf = c.buf[start:] if start >= 0 else b""
                break
            self._command(c, c.buf[start + 1:end].decode("ascii", "replace").split())
            c.buf = c.buf[end + 1:]
        # one write per receiver for everything this read carried: fewer syscalls and wake-ups
        for other, lines in self._out.items():
            if other.sock in self._clients:
                try:
                    other.sock.sendall(b"".join(lines))
                except OSError:
                    self._drop(other)

    def _command(self, c: _Client, words: list[str]) -> None:
        if not words:
            return
        if words[0] == "open" and c.state == "hi":
            c.state = "open"
            c.echo = len(words) > 1 and words[1].endswith("+echo")
            c.sock.sendall(b"< ok >")
        elif words[0] == "rawmode" and c.state == "open":
            c.state = "raw"
            c.sock.sendall(b"< ok >")
        elif words[0] == "send" and c.state == "raw":
            self._send(c, words[1:])
        elif words[0] == "control" and c.state == "hi":
            c.state = "control"
            c.sock.sendall(b"< ok >")
        elif words[0] == "errors" and c.state == "control":
            self._error_frames(c, words[1:])
        else:
            self.malformed += 1
            c.sock.sendall(b"< error unknown command >")

    def _send(self, c: _Client, args: list[str]) -> None:
        try:
            can_id, length = int(args[0], 16), int(args[1], 16)
            data = bytes(int(b, 16) for b in args[2:2 + length])
            if len(data) != length or length > 8:
                raise ValueError("length mismatch")
        except (ValueError, IndexError):
            self.malformed += 1
            return
        ext = len(args[0]) > 3
        frames = [(can_id, data)] if self.transform is None else self.transform(id(c), can_id, data)
        c.frames_in += 1
        for fid, fdata in frames:
            self.frames += 1
            ident = f"{fid:08X}" if ext else f"{fid:03X}"
            line = f"< frame {ident} {time.time():.6f} {fdata.hex().upper()} >".encode()
            for other in self._clients.values():
                if other is not c and other.state == "raw":
                    self._out.setdefault(other, []).append(line)
        if c.echo and frames:  # queued after every other client: the echo proves the frames are there
            self._out.setdefault(c, []).append(line)


    def _error_frames(self, c: _Client, args: list[str]) -> None:
        try:
            count, err_class = int(args[0]), int(args[1], 16)
            if not 0 < count <= 1000 or not 0 <= err_class <= 0x1FFFFFFF:
                raise ValueError("out of range")
        except (ValueError, IndexError):
            self.malformed += 1
            self._out.setdefault(c, []).append(b"< error bad errors command >")
            return
        self.error_frames += count
        line = f"< error {err_class:08X} {time.time():.6f} >".encode()
        raw = [o for o in self._clients.values() if o.state == "raw"]
        for other in sorted(raw, key=lambda o: o.echo):  # echo clients last, as for frames
            self._out.setdefault(other, []).extend([line] * count)
        self._out.setdefault(c, []).append(b"< ok >")  # after every client's lines: they are written


class HubControl:
    """The bench's control connection to a CanHub: faults that belong to the bus itself."""

    # SocketCAN error classes (linux/can/error.h), as a receiving controller reports them
    CAN_ERR_PROT = 0x08       # a protocol violation (bit, form, stuff error)
    CAN_ERR_BUSERROR = 0x80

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


class ScaleCommand:
    """A hub transform that scales the commands of one DroneCAN type in flight, re-encoded with
    the `dronecan` package (multi-frame transfers are collected, re-framed, new CRC): the
    fault test "corrupt the command on the bus". Handles actuator.ArrayCommand (every
    command_value) and esc.RawCommand (every cmd)."""

    def __init__(self, data_type_id: int, factor: float) -> None:
        self.data_type_id, self.factor = data_type_id, factor
        self._partial: dict[tuple[int, int], list] = {}

    def __call__(self, client: int, can_id: int, data: bytes) -> list[tuple[int, bytes]]:
        from dronecan.transport import Frame, Transfer
        if (can_id >> 8) & 0xFFFF != self.data_type_id or (can_id & 0x80) or not data:
            return [(can_id, data)]
        frame = Frame(can_id, data)
        key = (client, can_id)
        if frame.start_of_transfer:
            self._partial[key] = []
        self._partial.setdefault(key, []).append(frame)
        if not frame.end_of_transfer:
            return []
        t = Transfer()
        t.from_frames(self._partial.pop(key))
        p = t.payload
        if hasattr(p, "commands"):
            for c in p.commands:
                c.command_value = c.command_value * self.factor
        else:
            p.cmd = [max(-8191, min(8191, round(v * self.factor))) for v in p.cmd]
        out = Transfer(transfer_id=t.transfer_id, source_node_id=t.source_node_id, payload=p,
                       transfer_priority=t.transfer_priority, service_not_message=False).to_frames()
        return [(f.message_id, bytes(f.bytes)) for f in out]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bridges.can.hub", description="socketcand-compatible CAN hub")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=0, help="0 = a free port")
    ap.add_argument("--port-file", type=Path, help="write the bound port here once listening")
    ap.add_argument("--parent-pid", type=int, help="exit when this parent process is gone")
    ap.add_argument("--scale", metavar="DTID:FACTOR", help="fault injection: scale commands of this DroneCAN "
                                                          "type in flight, e.g. 1010:0.5 (ArrayCommand) or 1030:0.5")
    args = ap.parse_args(argv)
    transform = None
    if args.scale:
        dtid, _, factor = args.scale.partition(":")
        transform = ScaleCommand(int(dtid), float(factor))
    hub = CanHub(args.host, args.port, transform=transform)
    if args.port_file:
        args.port_file.write_text(str(hub.port))
    print(f"CAN hub on {hub.host}:{hub.port}", file=sys.stderr, flush=True)
    try:
        hub.serve_forever(parent_pid=args.parent_pid)
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
