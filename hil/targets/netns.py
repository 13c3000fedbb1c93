"""A private network namespace for one firmware: its own loopback, its CAN multicast kept there.

`PrivateNetwork.start()` runs a small holder process inside `unshare -rn` (a user and a network
namespace of its own; no root needed). The holder brings its loopback up with a multicast route,
so SITL's CAN multicast stays on it, then makes sockets there on request and passes them out
over a Unix socket pair (SCM_RIGHTS). A socket keeps the namespace it was made in: the bench
binds, connects and sends on them as on any other. `popen()` starts the firmware inside
(nsenter into the holder's namespaces). Two firmwares in two namespaces never hear each other's
ports or CAN groups, and no test touches the machine's network.

Run as `python -m hil.targets.netns FD` it is the holder (FD: its end of the socket pair).
"""
from __future__ import annotations

import functools
import shutil
import socket
import subprocess
import sys
from pathlib import Path

# the holder's commands inside: loopback up, and multicast by loopback (there is no other route)
_SETUP = (["ip", "link", "set", "lo", "up"], ["ip", "route", "add", "224.0.0.0/4", "dev", "lo"])
_TOOLS = ("unshare", "nsenter", "ip")
START_TIMEOUT_S = 10.0


class NetnsError(RuntimeError):
    """A private network namespace could not be made or used; the message says why."""


@functools.cache
def unavailable() -> str | None:
    """Why this machine cannot make a private network namespace (one line), or None."""
    missing = [t for t in _TOOLS if shutil.which(t) is None]
    if missing:
        return f"private network namespace: {', '.join(missing)} not found (util-linux, iproute2)"
    probe = subprocess.run(["unshare", "-rn", "ip", "link", "set", "lo", "up"], capture_output=True, text=True)
    if probe.returncode != 0:
        return (f"private network namespace: `unshare -rn` failed here ({probe.stderr.strip() or probe.returncode}); "
                f"unprivileged user namespaces are off (sysctl kernel.unprivileged_userns_clone, "
                f"user.max_user_namespaces) or the container forbids them")
    return None


class PrivateNetwork:
    """One network namespace and the bench's way into it."""

    def __init__(self, name: str) -> None:
        self.name = name  # for messages: whose namespace this is
        self._holder: subprocess.Popen | None = None
        self._conn: socket.socket | None = None

    @property
    def pid(self) -> int:
        if self._holder is None:
            raise NetnsError(f"{self.name}: private network namespace not started")
        return self._holder.pid

    def start(self) -> None:
        why = unavailable()
        if why:
            raise NetnsError(f"{self.name}: {why}")
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self._holder = subprocess.Popen(
                ["unshare", "-rn", sys.executable, "-m", "hil.targets.netns", str(theirs.fileno())],
                pass_fds=(theirs.fileno(),), cwd=Path(__file__).resolve().parents[2],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        finally:
            theirs.close()
        self._conn = mine
        mine.settimeout(START_TIMEOUT_S)
        try:
            answer = mine.recv(4096).decode(errors="replace")
        except socket.timeout:
            answer = f"no answer in {START_TIMEOUT_S:g} s"
        if answer != "ready":
            err = self._holder.stderr.read().decode(errors="replace").strip() if self._holder.poll() is not None else ""
            self.close()
            raise NetnsError(f"{self.name}: the namespace holder did not come up: {answer or err or 'it exited'}")
        mine.settimeout(None)

    def socket(self, family: int = socket.AF_INET, kind: int = socket.SOCK_DGRAM) -> socket.socket:
        """A new socket made inside the namespace."""
        if self._conn is None:
            raise NetnsError(f"{self.name}: private network namespace not started")
        self._conn.send(f"{int(family)} {int(kind)}".encode())
        msg, fds, _, _ = socket.recv_fds(self._conn, 4096, 1)
        if not fds:
            raise NetnsError(f"{self.name}: no socket from the namespace holder: "
                             f"{msg.decode(errors='replace') or 'it exited'}")
        return socket.socket(fileno=fds[0])

    def command(self, argv: list[str]) -> list[str]:
        """argv, run inside the namespace."""
        return ["nsenter", "-t", str(self.pid), "-U", "-n", "--preserve-credentials", "--", *argv]

    def popen(self, argv: list[str], **kwargs: object) -> subprocess.Popen:
        """A process started inside the namespace (its pid is the bench's child)."""
        return subprocess.Popen(self.command(argv), **kwargs)  # type: ignore[call-overload]

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()  # the holder exits when its end reads EOF
            self._conn = None
        if self._holder is not None:
            try:
                self._holder.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self._holder.kill()
                self._holder.wait()
            if self._holder.stderr is not None:
                self._holder.stderr.close()
            self._holder = None


def _hold(fd: int) -> int:
    """The holder, inside the namespace: set up its loopback, then make sockets until EOF."""
    conn = socket.socket(fileno=fd)
    for argv in _SETUP:
        done = subprocess.run(argv, capture_output=True, text=True)
        if done.returncode != 0:
            conn.send(f"`{' '.join(argv)}` failed: {done.stderr.strip()}".encode())
            return 1
    conn.send(b"ready")
    while True:
        request = conn.recv(64)
        if not request:
            return 0  # the bench closed its end (or died)
        try:
            family, kind = map(int, request.split())
            made = socket.socket(family, kind)
        except (ValueError, OSError) as exc:
            conn.send(f"cannot make socket {request!r}: {exc}".encode())
            continue
        socket.send_fds(conn, [b"ok"], [made.fileno()])
        made.close()


if __name__ == "__main__":
    sys.exit(_hold(int(sys.argv[1])))
