"""Links: a real pty pair with pyserial on the far end, UDP and TCP on loopback, the registry."""
import socket

import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.link import (LinkClosedError, LinkError, PtyLink, SerialLink, TcpInLink, TcpLink, UdpInLink,
                          UdpOutLink, open_link)


def _free_port(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _recv_all(ep, n, timeout=2.0):
    frames = []
    while len(frames) < n:
        got = ep.receive(timeout)
        if not got:
            break
        frames += got
    return frames


def test_registry_parses_mavproxy_strings():
    pty = PtyLink()
    try:
        link = open_link(pty.peer_url)  # bare "/dev/pts/N,921600"
        assert isinstance(link, SerialLink)
        link.close()
        link = open_link("serial:" + pty.peer_url)
        assert isinstance(link, SerialLink)
        link.close()
    finally:
        pty.close()
    port = _free_port()
    assert isinstance(open_link(f"udp:127.0.0.1:{port}"), UdpInLink)
    assert isinstance(open_link(f"udpout:127.0.0.1:{port}"), UdpOutLink)


def test_bad_connection_strings_name_the_link():
    with pytest.raises(LinkError, match="unknown connection string"):
        open_link("carrier-pigeon:coop")
    with pytest.raises(LinkError, match="/dev/ttyDOES_NOT_EXIST.*cannot open"):
        open_link("/dev/ttyDOES_NOT_EXIST,921600")
    with pytest.raises(LinkError, match="HOST:PORT"):
        open_link("udp:nonsense")


def test_mavlink_both_ways_over_a_real_pty():
    master = PtyLink()
    slave = open_link(master.peer_url)
    master.release_slave()
    try:
        sim = hil.MavlinkEndpoint(master, hil.SIM_SYSTEM_ID, hil.SIM_COMPONENT_ID)
        fc = hil.MavlinkEndpoint(slave, hil.FC_SYSTEM_ID, hil.FC_COMPONENT_ID)
        sensors = [hil.hil_sensor(i * 2500, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0), (0.2, 0.0, 0.4), 1013.0, 0.0, 25.0)
                   for i in range(200)]
        got = []
        for i in range(0, 200, 20):  # a pty holds ~4 KiB: read as we go, like the FC does
            sim.send(sensors[i:i + 20])
            got += _recv_all(fc, 20)
        assert [f.msg.time_usec for f in got] == [m.time_usec for m in sensors]
        assert all(f.raw[0] == 0xFD for f in got)
        fc.send([hil.hil_actuator_controls(2500, [0.1] * 6, 0, True),
                 hil.heartbeat(mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_GENERIC, 0, 1, 3)])
        back = _recv_all(sim, 2)
        assert [f.msg.get_type() for f in back] == ["HIL_ACTUATOR_CONTROLS", "HEARTBEAT"]
        assert sim.stats.bad_frames == 0 and fc.stats.frames_rx == 200
    finally:
        slave.close()
    # the far end is gone: the bench's side says so instead of hanging
    with pytest.raises(LinkClosedError, match=master.slave_path):
        master.read(1.0)
    master.close()


def test_writer_does_not_hang_when_the_peer_stops_reading():
    master = PtyLink()
    slave = open_link(master.peer_url)  # opened, never read
    master.write_timeout_s = 0.2
    try:
        with pytest.raises(LinkClosedError, match="peer stopped reading"):
            for _ in range(1000):
                master.write(b"x" * 1024)
    finally:
        slave.close()
        master.close()


def test_udp_round_trip():
    port = _free_port()
    server = open_link(f"udpin:127.0.0.1:{port}")
    client = open_link(f"udpout:127.0.0.1:{port}")
    try:
        client.write(b"ping")
        assert server.read(2.0) == b"ping"
        server.write(b"pong")  # replies to the last sender
        assert client.read(2.0) == b"pong"
    finally:
        server.close()
        client.close()


def test_tcp_round_trip_and_peer_close():
    port = _free_port(socket.SOCK_STREAM)
    server = open_link(f"tcpin:127.0.0.1:{port}")
    assert isinstance(server, TcpInLink)
    client = open_link(f"tcp:127.0.0.1:{port}")
    assert isinstance(client, TcpLink)
    try:
        assert server.read(2.0) == b""  # accepts the connection
        client.write(b"hello")
        assert server.read(2.0) == b"hello"
        server.write(b"world")
        assert client.read(2.0) == b"world"
        client.close()
        with pytest.raises(LinkClosedError, match=f"tcpin:127.0.0.1:{port}"):
            server.read(2.0)
    finally:
        server.close()
