"""A firmware's private network namespace (hil/targets/netns.py): sockets made inside and used
outside, a process started inside, and two namespaces that do not hear each other's CAN buses."""
import socket
import subprocess
import sys

import can
import pytest

from bridges.can.sitl_multicast import SitlMulticastBus
from hil.targets import netns
from hil.targets.netns import NetnsError, PrivateNetwork

WHY = netns.unavailable()
needs_netns = pytest.mark.skipif(WHY is not None, reason=WHY or "")


@pytest.fixture
def networks():
    made = []

    def make(name="test"):
        n = PrivateNetwork(name)
        n.start()
        made.append(n)
        return n
    yield make
    for n in made:
        n.close()


@needs_netns
def test_a_port_bound_inside_is_free_outside_and_hears_a_process_inside(networks):
    net = networks()
    inside = net.socket()
    inside.bind(("127.0.0.1", 0))
    port = inside.getsockname()[1]
    outside = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    outside.bind(("127.0.0.1", port))  # the same port on this machine's loopback: another network
    code = f"import socket; socket.socket(socket.AF_INET, socket.SOCK_DGRAM).sendto(b'hi', ('127.0.0.1', {port}))"
    assert net.popen([sys.executable, "-c", code]).wait(timeout=10) == 0
    inside.settimeout(5.0)
    assert inside.recvfrom(16)[0] == b"hi"
    outside.settimeout(0.2)
    with pytest.raises(socket.timeout):
        outside.recvfrom(16)
    outside.close()
    inside.close()


@needs_netns
def test_two_namespaces_do_not_hear_each_others_can_bus(networks):
    a, b = networks("a"), networks("b")
    bus_a = SitlMulticastBus(0, socket_factory=a.socket)
    peer_a = SitlMulticastBus(0, socket_factory=a.socket)
    bus_b = SitlMulticastBus(0, socket_factory=b.socket)
    try:
        peer_a.send(can.Message(arbitration_id=0x1401550A, data=b"\x01\xc0", is_extended_id=True))
        heard = bus_a.recv(2.0)
        assert heard is not None and heard.arbitration_id == 0x1401550A
        assert bus_b.recv(0.3) is None  # the same group and port, in another namespace
    finally:
        for bus in (bus_a, peer_a, bus_b):
            bus.shutdown()


@needs_netns
def test_the_holder_goes_when_the_bench_closes_its_end(networks):
    net = networks()
    holder = net._holder
    net.close()
    assert holder.poll() is not None
    with pytest.raises(NetnsError, match="not started"):
        net.socket()


def test_a_machine_without_the_tools_is_told_which_are_missing(monkeypatch):
    monkeypatch.setattr(netns.shutil, "which", lambda tool: None if tool == "nsenter" else "/usr/bin/" + tool)
    why = netns.unavailable.__wrapped__()
    assert why is not None and "nsenter not found" in why


def test_a_machine_without_user_namespaces_is_told_so(monkeypatch):
    monkeypatch.setattr(netns.shutil, "which", lambda tool: "/usr/bin/" + tool)
    monkeypatch.setattr(netns.subprocess, "run", lambda *a, **k: subprocess.CompletedProcess(
        a[0], 1, "", "unshare: unshare failed: Operation not permitted"))
    why = netns.unavailable.__wrapped__()
    assert why is not None and "Operation not permitted" in why and "user namespaces" in why
