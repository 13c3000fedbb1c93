"""CAN foundation: DroneCAN framing with the dronecan package over real python-can buses,
through the socketcand hub, across processes."""
import socket
import subprocess
import sys
import time
import threading

import can
import pytest

from bridges.can import dronecan_codec as dc
from bridges.can.bus import CanConfigError, open_bus, parse_bus_spec
from bridges.can.hub import CAN_ERR_BUSERROR, CAN_ERR_PROT, CanHub, HubBus, HubControl


def _roundtrip(payload, node_id=10):
    enc, dec = dc.DroneCanCodec(node_id), dc.DroneCanCodec(99)
    frames = enc.encode(payload)
    got = [dec.feed(f) for f in frames]
    return frames, got[-1], dec


def test_array_command_is_two_frames_and_round_trips():
    frames, got, _ = _roundtrip(dc.array_command({0: 0.25, 1: -0.5}))
    assert len(frames) == 2 and all(f.is_extended_id for f in frames)
    assert got.data_type_id == dc.DTID_ARRAY_COMMAND and got.source_node_id == 10
    assert [(c.actuator_id, c.command_value) for c in got.payload.commands] == [(0, 0.25), (1, -0.5)]


def test_raw_command_is_one_frame_with_int14_values():
    frames, got, _ = _roundtrip(dc.raw_command([0.5, -1.0]))
    assert len(frames) == 1 and got.data_type_id == dc.DTID_RAW_COMMAND
    assert list(got.payload.cmd) == [round(0.5 * 8191), -8191]


def test_esc_status_is_three_frames():
    s = dc.EscStatus(error_count=3, voltage=22.2, current=1.5, temperature=300.0, rpm=1200,
                                       power_rating_pct=10, esc_index=1)
    frames, got, _ = _roundtrip(s)
    assert len(frames) == 3 and got.payload.rpm == 1200 and got.payload.esc_index == 1


def test_a_corrupted_multi_frame_transfer_is_counted_and_skipped():
    enc, dec = dc.DroneCanCodec(10), dc.DroneCanCodec(99)
    frames = enc.encode(dc.array_command({0: 0.25, 1: -0.5}))
    bad = bytearray(frames[1].data)
    bad[0] ^= 0x55
    frames[1] = can.Message(arbitration_id=frames[1].arbitration_id, data=bytes(bad), is_extended_id=True)
    assert [dec.feed(f) for f in frames] == [None, None]
    assert dec.stats.bad_transfers == 1
    ok = [dec.feed(f) for f in enc.encode(dc.array_command({0: 0.1}))]
    assert ok[-1] is not None  # the next transfer gets through


def test_transfer_id_gaps_count_as_lost():
    enc, dec = dc.DroneCanCodec(10), dc.DroneCanCodec(99)
    for i in range(10):
        frames = enc.encode(dc.raw_command([0.1 * i]))
        if i not in (3, 4, 7):
            for f in frames:
                dec.feed(f)
    assert dec.stats.lost_transfers == 3 and dec.stats.transfers_rx == 7


def _bus(port):
    return open_bus(interface="socketcand", channel="can0", host="127.0.0.1", port=port, tcp_tune=True)


def test_hub_carries_frames_between_processes():
    hub = CanHub().start()
    try:
        rx = _bus(hub.port)
        script = (f"import sys; sys.path.insert(0, {str(__import__('pathlib').Path(__file__).parent.parent)!r})\n"
                  "from bridges.can.bus import open_bus\nfrom bridges.can import dronecan_codec as dc\n"
                  f"b = open_bus(interface='socketcand', channel='can0', host='127.0.0.1', port={hub.port}, tcp_tune=True)\n"
                  "c = dc.DroneCanCodec(42)\n"
                  "[b.send(m) for i in range(20) for m in c.encode(dc.raw_command([i / 20, -i / 20]))]\n"
                  "import time; time.sleep(0.2); b.shutdown()\n")
        proc = subprocess.Popen([sys.executable, "-c", script])
        dec = dc.DroneCanCodec(1)
        got = []
        deadline = time.monotonic() + 10
        while len(got) < 20 and time.monotonic() < deadline:
            m = rx.recv(0.5)
            if m is not None and (r := dec.feed(m)) is not None:
                got.append(r)
        proc.wait(timeout=10)
        assert [r.source_node_id for r in got] == [42] * 20
        assert [list(r.payload.cmd)[0] for r in got] == [round(i / 20 * 8191) for i in range(20)]
        assert dec.stats.lost_transfers == 0
        rx.shutdown()
    finally:
        hub.stop()


def _recv_served(bus, hub_bus, timeout_s=5.0):
    """A TCP client's next frame, the in-process hub served meanwhile (as the bench does)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        hub_bus.pump()
        if (m := bus.recv(0.01)) is not None:
            return m
    return None


def test_the_bench_end_of_an_in_process_hub_trades_frames_with_a_tcp_client():
    """The loopback bus: the hub in the bench's process, its nodes the hub's local end."""
    local = HubBus(CanHub(local=True))
    try:
        with pytest.raises(RuntimeError, match="served by its owner"):
            local.hub.start()  # a hub with a local end is served by its owner, never a thread
        deadline = time.monotonic() + 10
        opened = []
        t = threading.Thread(target=lambda: opened.append(_bus(local.hub.port)))
        t.start()  # python-can's handshake waits for the hub's answers: served by pump below
        while t.is_alive() and time.monotonic() < deadline:
            local.pump()
            time.sleep(0.001)
        t.join(timeout=1)
        client = opened[0]
        enc, dec = dc.DroneCanCodec(13), dc.DroneCanCodec(1)
        frames = enc.encode(dc.EscStatus(error_count=0, voltage=24.0, current=1.0, temperature=300.0, rpm=100,
                                         power_rating_pct=5, esc_index=0))
        assert len(frames) > 1  # a multi-frame transfer
        local.send_many(frames)
        # in the client's socket when send returns: read without serving the hub again
        got = None
        while got is None:
            m = client.recv(1.0)
            assert m is not None, "the local end's frames were not in the client's socket"
            got = dec.feed(m)
        assert got.source_node_id == 13 and got.payload.rpm == 100
        # the client's frames wait in the hub's socket until the owner reads the bus
        fc = dc.DroneCanCodec(10)
        for m in fc.encode(dc.raw_command([0.25, -0.25])):
            client.send(m)
        rx, r = dc.DroneCanCodec(0), None
        while r is None:
            m = local.recv(1.0)
            assert m is not None, "the client's frames did not reach the local end"
            r = rx.feed(m)
        assert r.source_node_id == 10 and list(r.payload.cmd) == [round(0.25 * 8191), round(-0.25 * 8191)]
        assert local.recv(0.0) is None
        local.error_frames(2)  # everyone: the client and the local end
        assert [client.recv(1.0).is_error_frame for _ in range(2)] == [True, True]
        errs = [local.recv(1.0) for _ in range(2)]
        assert all(e.is_error_frame and e.arbitration_id == CAN_ERR_PROT | CAN_ERR_BUSERROR for e in errs)
        assert local.hub.error_frames == 2 and local.hub.frames >= len(frames) + 1
        client.shutdown()
    finally:
        local.shutdown()
    with pytest.raises(RuntimeError, match="stopped"):
        local.hub.pump(0.0)


def test_hub_scale_can_scale_a_command_in_flight():
    hub = CanHub(scale=(dc.DTID_RAW_COMMAND, 0.5)).start()
    try:
        tx, rx = _bus(hub.port), _bus(hub.port)
        enc, dec = dc.DroneCanCodec(10), dc.DroneCanCodec(1)
        for m in enc.encode(dc.raw_command([0.5])):
            tx.send(m)
        got = None
        while got is None:
            got = dec.feed(rx.recv(2.0))
        assert list(got.payload.cmd) == [round(0.5 * 8191) // 2]
        tx.shutdown()
        rx.shutdown()
    finally:
        hub.stop()


def test_hub_counts_malformed_lines_and_a_vanished_hub_is_an_error():
    hub = CanHub().start()
    bus = _bus(hub.port)
    bus._SocketCanDaemonBus__socket.sendall(b"< send zz 2 1 >< bogus >")  # noqa: SLF001 - raw bytes on purpose
    deadline = time.monotonic() + 30.0
    while hub.malformed < 2 and time.monotonic() < deadline:  # the hub's thread reads it when it runs
        time.sleep(0.01)
    assert hub.malformed == 2
    hub.stop()
    with pytest.raises(can.CanError):
        for _ in range(50):
            bus.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
            bus.recv(0.05)
    bus.shutdown()


def _busy_socketcand(races: int):
    """A socketcand server on a busy bus: for the first `races` clients its first frame follows
    the `< ok >` to `< rawmode >` at once (one write), as traffic can on a loaded machine."""
    srv = socket.create_server(("127.0.0.1", 0))
    served = []

    def serve():
        for n in range(races + 1):
            c, _ = srv.accept()
            served.append(c)
            c.sendall(b"< hi >")
            c.recv(256)
            c.sendall(b"< ok >")
            c.recv(256)
            c.sendall(b"< ok >< frame 123 0.000000 01 >" if n < races else b"< ok >")
            if n < races:
                continue
            time.sleep(0.05)
            c.sendall(b"< frame 123 0.000000 02 >")
    threading.Thread(target=serve, daemon=True).start()
    return srv, served


def test_a_socketcand_handshake_met_by_traffic_is_tried_again():
    srv, served = _busy_socketcand(races=2)
    bus = open_bus(interface="socketcand", channel="can0", host="127.0.0.1", port=srv.getsockname()[1])
    try:
        assert len(served) == 3  # two handshakes met frames at once; the third one held
        m = bus.recv(2.0)
        assert m is not None and m.arbitration_id == 0x123 and bytes(m.data) == b"\x02"
    finally:
        bus.shutdown()
        srv.close()
    srv, served = _busy_socketcand(races=99)  # never a clean handshake: a clear error, in the end
    with pytest.raises(CanConfigError, match=r"interface=socketcand.*cannot open: Expected '< ok >'"):
        open_bus(interface="socketcand", channel="can0", host="127.0.0.1", port=srv.getsockname()[1])
    assert len(served) == 5
    srv.close()


def test_bus_config_errors_name_the_config():
    with pytest.raises(CanConfigError, match="interface=no_such_interface"):
        open_bus(interface="no_such_interface", channel="x")
    assert parse_bus_spec("interface=socketcand,channel=can0,port=29536") == {
        "interface": "socketcand", "channel": "can0", "port": 29536}


def test_hub_control_puts_error_frames_on_the_bus_for_every_client():
    hub = CanHub().start()
    try:
        a, b = _bus(hub.port), _bus(hub.port)
        ctl = HubControl(hub.host, hub.port)
        ctl.error_frames(5)  # returns once both clients have them in their sockets
        for bus in (a, b):
            got = [bus.recv(1.0) for _ in range(5)]
            assert all(m is not None and m.is_error_frame for m in got)
            assert {m.arbitration_id for m in got} == {CAN_ERR_PROT | CAN_ERR_BUSERROR}
            assert bus.recv(0.05) is None
        codec = dc.DroneCanCodec(1)
        ctl.error_frames(3)
        for _ in range(3):
            codec.feed(a.recv(1.0))
        assert codec.stats.error_frames == 3 and codec.stats.bad_transfers == 0
        assert hub.error_frames == 8
        with pytest.raises(RuntimeError, match="bad errors command"):
            ctl.sock.sendall(b"< errors -1 zz >")
            ctl._expect("ok")
        assert hub.malformed == 1
        ctl.close()
        a.shutdown()
        b.shutdown()
    finally:
        hub.stop()
