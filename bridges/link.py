"""Byte links to a flight controller: one small base class, backends registered by name.

Connection strings follow MAVProxy: `/dev/ttyACM0,921600` or `serial:/dev/ttyACM0,921600`,
`udp:127.0.0.1:14560` (listen), `udpin:`, `udpout:`, `tcp:` (connect), `tcpin:` (listen),
and `pty:` (a new pseudo-terminal pair; the far end is a real serial device path).
"""
from __future__ import annotations

import os
import select
import socket
import termios
import tty
from abc import ABC, abstractmethod
from typing import Callable, ClassVar

import hil_core
import serial  # pyserial


# A lockstep wait (the bench for the FC's reply, the FC for the next HIL_SENSOR) spins this
# long before it sleeps, while the machine has CPU to spare: the peer's frame is usually there
# within a few hundred µs, and a sleep costs a wake-up and cold caches (hil_core.Waiter,
# native/src/wait.rs; docs/benchmark.md).
LOCKSTEP_SPIN_S = 0.001

Wait = Callable[[int, "float | None"], bool]  # (fd, timeout_s) -> readable


class LinkError(OSError):
    """A link failed; the message names the link."""


class LinkClosedError(LinkError):
    """The peer went away (EOF, hang-up, connection reset)."""


class PeerUnreachable(LinkClosedError):
    """UDP: the port we send to has nobody listening (yet). For a ground-station port that is
    normal until the ground station starts; the caller decides whether it is the end."""


_REGISTRY: dict[str, type["Link"]] = {}


def register_link(*schemes: str) -> Callable[[type["Link"]], type["Link"]]:
    def deco(cls: type[Link]) -> type[Link]:
        for s in schemes:
            _REGISTRY[s] = cls
        return cls
    return deco


def link_schemes() -> list[str]:
    return sorted(_REGISTRY)


def open_link(url: str) -> "Link":
    """Open a link from a MAVProxy-style connection string."""
    scheme, sep, rest = url.partition(":")
    cls = _REGISTRY.get(scheme) if sep else None
    if cls is None:
        # MAVProxy's bare device form: "/dev/ttyACM0,921600" or "COM3,57600"
        if url.startswith("/") or url.upper().startswith("COM"):
            scheme, cls, rest = "serial", _REGISTRY["serial"], url
        else:
            raise LinkError(f"link {url!r}: unknown connection string; expected one of "
                            f"{', '.join(s + ':' for s in link_schemes())} or a device path like /dev/ttyACM0,921600")
    return cls(scheme, rest)


def _host_port(url: str, rest: str) -> tuple[str, int]:
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit():
        raise LinkError(f"link {url!r}: expected HOST:PORT")
    return host, int(port)


class Link(ABC):
    """A bidirectional byte stream or datagram link."""

    schemes: ClassVar[tuple[str, ...]] = ()

    def __init__(self, scheme: str, rest: str) -> None:
        self.url = f"{scheme}:{rest}"

    @abstractmethod
    def fileno(self) -> int: ...

    @abstractmethod
    def _read_ready(self) -> bytes:
        """Read what is available now; b'' never means 'nothing', raise LinkClosedError on EOF."""

    @abstractmethod
    def write(self, data: bytes) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    def read(self, timeout_s: float | None, wait: Wait = hil_core.wait_readable) -> bytes:
        """Bytes available within timeout_s (b'' on timeout). `wait(fd, timeout_s)` waits for
        them: a poll, or a lockstep waiter's spin-then-poll (native/src/wait.rs)."""
        try:
            ready = wait(self.fileno(), timeout_s)
        except (OSError, ValueError) as exc:
            raise LinkClosedError(f"link {self.url}: {exc}") from exc
        if not ready:
            return b""
        return self._read_ready()

    def __enter__(self) -> "Link":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url}>"


class _FdLink(Link):
    """A link over a file descriptor (serial device or pty master)."""

    _fd: int

    def fileno(self) -> int:
        return self._fd

    def _read_ready(self) -> bytes:
        try:
            data = os.read(self._fd, 65536)
        except OSError as exc:  # EIO on a pty whose other side closed
            raise LinkClosedError(f"link {self.url}: peer closed ({exc.strerror})") from exc
        if not data:
            raise LinkClosedError(f"link {self.url}: end of file")
        return data

    write_timeout_s = 2.0

    def write(self, data: bytes) -> None:
        """Write all of data; a peer that stops reading fails after write_timeout_s, never hangs."""
        view = memoryview(data)
        try:
            while view:
                try:
                    n = os.write(self._fd, view)
                except BlockingIOError:
                    _, ready, _ = select.select((), (self._fd,), (), self.write_timeout_s)
                    if not ready:
                        raise LinkClosedError(f"link {self.url}: peer stopped reading "
                                              f"({len(view)} bytes not written after {self.write_timeout_s} s)") from None
                    continue
                view = view[n:]
        except LinkClosedError:
            raise
        except OSError as exc:
            raise LinkClosedError(f"link {self.url}: write failed ({exc.strerror})") from exc


@register_link("serial")
class SerialLink(_FdLink):
    """A serial port through pyserial: a USB CDC device, a UART, or a pty slave in tests."""

    def __init__(self, scheme: str, rest: str) -> None:
        super().__init__(scheme, rest)
        path, _, baud = rest.partition(",")
        try:
            self._port = serial.Serial(path, baudrate=int(baud or 921600), timeout=0, exclusive=True)
        except (serial.SerialException, ValueError) as exc:
            raise LinkError(f"link {self.url}: cannot open serial port: {exc}") from exc
        self._fd = self._port.fileno()
        os.set_blocking(self._fd, False)

    def close(self) -> None:
        self._port.close()


@register_link("pty")
class PtyLink(_FdLink):
    """The master side of a new pseudo-terminal; `peer_url` is the serial path for the far end.

    The slave is put in raw mode here, before anyone opens it, so the line discipline never
    echoes or translates a byte of MAVLink.
    """

    def __init__(self, scheme: str = "pty", rest: str = "") -> None:
        self._fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd, termios.TCSANOW)
        os.set_blocking(self._fd, False)
        self.slave_path = os.ttyname(self._slave_fd)
        super().__init__(scheme, self.slave_path)
        self.peer_url = f"{self.slave_path},921600"

    def release_slave(self) -> None:
        """Close our copy of the slave, so a peer that dies gives EIO instead of silence."""
        if self._slave_fd >= 0:
            os.close(self._slave_fd)
            self._slave_fd = -1

    def close(self) -> None:
        self.release_slave()
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class _SocketLink(Link):
    _sock: socket.socket

    def fileno(self) -> int:
        return self._sock.fileno()

    def close(self) -> None:
        self._sock.close()


@register_link("udp", "udpin")
class UdpInLink(_SocketLink):
    """Bind and listen; reply to whoever sent the last datagram (MAVProxy `udp:`/`udpin:`)."""

    def __init__(self, scheme: str, rest: str) -> None:
        super().__init__(scheme, rest)
        addr = _host_port(self.url, rest)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind(addr)
        except OSError as exc:
            self._sock.close()
            raise LinkError(f"link {self.url}: cannot bind: {exc.strerror}") from exc
        self._peer: tuple[str, int] | None = None

    @property
    def port(self) -> int:
        """The bound port (useful with port 0: a free one)."""
        return self._sock.getsockname()[1]

    def _read_ready(self) -> bytes:
        data, self._peer = self._sock.recvfrom(65536)
        return data

    def write(self, data: bytes) -> None:
        if self._peer is not None:  # nobody to talk to yet: drop, as MAVProxy does
            self._sock.sendto(data, self._peer)


@register_link("udpout")
class UdpOutLink(_SocketLink):
    """Send to HOST:PORT and receive its replies (MAVProxy `udpout:`)."""

    def __init__(self, scheme: str, rest: str) -> None:
        super().__init__(scheme, rest)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.connect(_host_port(self.url, rest))

    def _read_ready(self) -> bytes:
        try:
            return self._sock.recv(65536)
        except ConnectionRefusedError as exc:
            raise PeerUnreachable(f"link {self.url}: nobody listening") from exc

    def write(self, data: bytes) -> None:
        try:
            self._sock.send(data)
        except ConnectionRefusedError as exc:
            raise PeerUnreachable(f"link {self.url}: nobody listening") from exc


class _TcpStream(_SocketLink):
    def _read_ready(self) -> bytes:
        try:
            data = self._sock.recv(65536)
        except ConnectionError as exc:
            raise LinkClosedError(f"link {self.url}: {exc}") from exc
        if not data:
            raise LinkClosedError(f"link {self.url}: peer closed the connection")
        return data

    def write(self, data: bytes) -> None:
        try:
            self._sock.sendall(data)
        except OSError as exc:
            raise LinkClosedError(f"link {self.url}: write failed ({exc})") from exc


@register_link("tcp")
class TcpLink(_TcpStream):
    """Connect to HOST:PORT (MAVProxy `tcp:`)."""

    def __init__(self, scheme: str, rest: str) -> None:
        super().__init__(scheme, rest)
        addr = _host_port(self.url, rest)
        try:
            self._sock = socket.create_connection(addr, timeout=5.0)
        except OSError as exc:
            raise LinkError(f"link {self.url}: cannot connect: {exc}") from exc
        self._sock.settimeout(None)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    @classmethod
    def over(cls, sock: socket.socket, host: str, port: int) -> "TcpLink":
        """Connect a socket made elsewhere (inside a firmware's network namespace) to HOST:PORT."""
        link = cls.__new__(cls)
        Link.__init__(link, "tcp", f"{host}:{port}")
        try:
            sock.settimeout(5.0)
            sock.connect((host, port))
        except OSError as exc:
            sock.close()
            raise LinkError(f"link {link.url}: cannot connect: {exc}") from exc
        sock.settimeout(None)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        link._sock = sock
        return link


@register_link("tcpin")
class TcpInLink(_TcpStream):
    """Listen on HOST:PORT and serve the first client that connects (MAVProxy `tcpin:`)."""

    def __init__(self, scheme: str, rest: str) -> None:
        super().__init__(scheme, rest)
        addr = _host_port(self.url, rest)
        self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._server.bind(addr)
        except OSError as exc:
            self._server.close()
            raise LinkError(f"link {self.url}: cannot bind: {exc.strerror}") from exc
        self._server.listen(1)
        self._sock = self._server  # until a client connects, select() on the listener

    @property
    def connected(self) -> bool:
        return self._sock is not self._server

    def accept(self, timeout_s: float) -> bool:
        """Wait up to timeout_s for the client; whether it has connected."""
        if not self.connected and select.select([self._server], [], [], timeout_s)[0]:
            self._read_ready()
        return self.connected

    def _read_ready(self) -> bytes:
        if not self.connected:
            self._sock, _ = self._server.accept()
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            return b""
        return super()._read_ready()

    def write(self, data: bytes) -> None:
        if self.connected:
            super().write(data)

    def close(self) -> None:
        if self.connected:
            self._sock.close()
        self._server.close()
