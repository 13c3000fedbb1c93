"""A socketcand-compatible CAN hub on 127.0.0.1, so several processes share one virtual bus.

This kernel has no vcan, and python-can's `virtual` bus lives in one process. python-can's
`socketcand` interface speaks a small ASCII protocol over TCP; this hub implements the server
side of its raw mode (`< hi >`, `< open CH >`, `< rawmode >`, `< send ID LEN B.. >` in,
`< frame ID SECS.USECS DATA >` out) and broadcasts every frame to every other client, as a
bus does. TCP_NODELAY on every socket: without it a round trip takes ~44 ms.
Hand-written because no package serves the server side of socketcand in Python.

`transform`, if given, sees each (client, can_id, data) and may return new data or None to
drop the frame: the hook for fault injection.
"""
from __future__ import annotations

import argparse
import selectors
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Callable

Transform = Callable[[int, int, bytes], bytes | None]


class _Client:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buf = b""
        self.state = "hi"     # hi -> open -> raw
        self.frames_in = 0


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
        self.malformed = 0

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

    def serve_forever(self) -> None:
        while not self._stop.is_set():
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
        while True:
            start = c.buf.find(b"<")
            end = c.buf.find(b">", start + 1)
            if start < 0 or end < 0:
                c.buf = c.buf[start:] if start >= 0 else b""
                return
            self._command(c, c.buf[start + 1:end].decode("ascii", "replace").split())
            c.buf = c.buf[end + 1:]

    def _command(self, c: _Client, words: list[str]) -> None:
        if not words:
            return
        if words[0] == "open" and c.state == "hi":
            c.state = "open"
            c.sock.sendall(b"< ok >")
        elif words[0] == "rawmode" and c.state == "open":
            c.state = "raw"
            c.sock.sendall(b"< ok >")
        elif words[0] == "send" and c.state == "raw":
            self._send(c, words[1:])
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
        if self.transform is not None:
            new = self.transform(id(c), can_id, data)
            if new is None:
                return
            data = new
        self.frames += 1
        c.frames_in += 1
        ident = f"{can_id:08X}" if ext else f"{can_id:03X}"
        line = f"< frame {ident} {time.time():.6f} {data.hex().upper()} >".encode()
        for other in list(self._clients.values()):
            if other is not c and other.state == "raw":
                try:
                    other.sock.sendall(line)
                except OSError:
                    self._drop(other)


def scale_single_frame_command(data_type_id: int, field_name: str, factor: float) -> Transform:
    """A hub transform that re-encodes single-frame transfers of one type with an array field
    scaled (e.g. esc.RawCommand `cmd`): corrupt a command in flight, as a fault test needs."""
    from dronecan.transport import Frame, Transfer

    def transform(client: int, can_id: int, data: bytes) -> bytes | None:
        if (can_id >> 8) & 0xFFFF != data_type_id or (can_id & 0x80) or not data or (data[-1] & 0xC0) != 0xC0:
            return data
        t = Transfer()
        t.from_frames([Frame(can_id, data)])
        values = getattr(t.payload, field_name)
        scaled = [type(v)(round(v * factor)) if isinstance(v, int) else v * factor for v in values]
        setattr(t.payload, field_name, scaled)
        out = Transfer(transfer_id=t.transfer_id, source_node_id=t.source_node_id, payload=t.payload,
                       transfer_priority=t.transfer_priority, service_not_message=False).to_frames()
        return bytes(out[0].bytes) if len(out) == 1 else data
    return transform


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bridges.can.hub", description="socketcand-compatible CAN hub")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=0, help="0 = a free port")
    ap.add_argument("--port-file", type=Path, help="write the bound port here once listening")
    args = ap.parse_args(argv)
    hub = CanHub(args.host, args.port)
    if args.port_file:
        args.port_file.write_text(str(hub.port))
    print(f"CAN hub on {hub.host}:{hub.port}", file=sys.stderr, flush=True)
    try:
        hub.serve_forever()
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
