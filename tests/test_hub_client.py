"""The native socketcand client (`interface=hil_hub`, native/src/canclient.rs) against the
native hub, with python-can's own `socketcand` client as the reference on the same bus."""
import socket
import threading
import time

import can
import pytest

from bridges.can import dronecan_codec as dc
from bridges.can.bus import CanConfigError, open_bus
from bridges.can.hub import CAN_ERR_BUSERROR, CAN_ERR_PROT, CanHub, HubBus, HubControl
from bridges.can.hub_client import HubClientBus


@pytest.fixture
def hub():
    h = CanHub().start()
    yield h
    h.stop()


def _reference(port):
    return open_bus(interface="socketcand", channel="can0", host="127.0.0.1", port=port, tcp_tune=True)


def _native(port):
    bus = open_bus(interface="hil_hub", channel="can0", host="127.0.0.1", port=port)
    assert isinstance(bus, HubClientBus)  # python-can found it by its entry point
    return bus


FRAMES = [(0x123, b"", False), (0x7FF, b"\x00", False), (0x1, bytes(range(8)), False),
          (0x1ABCDEF0, b"\xff\x10\x0f", True), (0x10, b"\x01\x02", True), (0x1FFFFFFF, bytes(8), True)]


def _recv(bus, n, timeout_s=2.0):
    out, end = [], time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        m = bus.recv(0.1)
        if m is not None:
            out.append((m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_error_frame))
    return out


def test_frames_cross_both_ways_with_python_cans_socketcand_client(hub):
    ref, nat = _reference(hub.port), _native(hub.port)
    try:
        for i, d, e in FRAMES:
            nat.send(can.Message(arbitration_id=i, data=d, is_extended_id=e))
        assert _recv(ref, len(FRAMES)) == [(i, d, e, False) for i, d, e in FRAMES]
        for i, d, e in FRAMES:
            ref.send(can.Message(arbitration_id=i, data=d, is_extended_id=e))
        assert _recv(nat, len(FRAMES)) == [(i, d, e, False) for i, d, e in FRAMES]
    finally:
        ref.shutdown()
        nat.shutdown()


def test_a_cycle_of_transfers_is_one_call_each_way_and_reassembles_as_frame_by_frame(hub):
    """send_payloads/drain against the per-frame path: the same transfers, ids and counts."""
    tx, rx_native, rx_ref = _native(hub.port), _native(hub.port), _reference(hub.port)
    enc = dc.DroneCanCodec(10)
    dec_native, dec_ref = dc.DroneCanCodec(0), dc.DroneCanCodec(0)
    try:
        cycles = [[dc.array_command({0: 0.1 * k, 1: -0.05 * k}), dc.raw_command([0.01 * k, -0.02 * k])]
                  for k in range(20)]
        for payloads in cycles:
            enc.send(tx, payloads)
        assert enc.stats.transfers_tx == 40 and enc.stats.frames_tx == 60  # ArrayCommand: 2 frames
        got_native: list = []
        end = time.monotonic() + 2.0
        while len(got_native) < 40 and time.monotonic() < end:
            got_native += dec_native.drain(rx_native)
            time.sleep(0.01)
        got_ref = []
        while len(got_ref) < 40 and time.monotonic() < end + 2.0:
            m = rx_ref.recv(0.1)
            if m is not None and (r := dec_ref.feed(m)) is not None:
                got_ref.append(r)

        def key(r):
            p = r.payload
            body = [(c.actuator_id, c.command_value) for c in p.commands] if r.data_type_id == dc.DTID_ARRAY_COMMAND \
                else list(p.cmd)
            return r.source_node_id, r.data_type_id, r.transfer_id, r.frames, body
        assert [key(r) for r in got_native] == [key(r) for r in got_ref] and len(got_ref) == 40
        assert dec_native.stats.lost_transfers == dec_ref.stats.lost_transfers == 0
        assert dec_native.stats.frames_rx == dec_ref.stats.frames_rx == 60
    finally:
        for b in (tx, rx_native, rx_ref):
            b.shutdown()


def test_error_frames_arrive_as_error_frames_and_are_counted_by_drain(hub):
    a, b = _native(hub.port), _native(hub.port)
    try:
        ctl = HubControl(hub.host, hub.port)
        ctl.error_frames(3)
        got = _recv(a, 3)
        assert [g[3] for g in got] == [True] * 3 and got[0][0] == CAN_ERR_PROT | CAN_ERR_BUSERROR
        codec = dc.DroneCanCodec(0)
        ctl.error_frames(2)
        assert codec.drain(b) == [] and codec.stats.error_frames == 5  # the 3 before, unread, and these 2
        ctl.close()
    finally:
        a.shutdown()
        b.shutdown()


def test_a_handshake_met_by_traffic_keeps_the_frames_that_came_with_it():
    srv = socket.create_server(("127.0.0.1", 0))

    def serve():
        c, _ = srv.accept()
        c.sendall(b"< hi >")
        c.recv(256)
        c.sendall(b"< ok >")
        c.recv(256)
        c.sendall(b"< ok >< frame 123 0.000000 01 >< frame 1ABCDEF0 0.000000 0203 ><frame 12")
        time.sleep(0.05)
        c.sendall(b"3 0.1 04 >< nonsense >< frame 124 0.1 >")
        time.sleep(0.5)
        c.close()
    threading.Thread(target=serve, daemon=True).start()
    bus = _native(srv.getsockname()[1])
    try:
        got = _recv(bus, 4)
        assert got == [(0x123, b"\x01", False, False), (0x1ABCDEF0, b"\x02\x03", True, False),
                       (0x123, b"\x04", False, False), (0x124, b"", False, False)]
        assert bus.client.malformed == 1
        with pytest.raises(can.CanOperationError, match=r"socketcand 127\.0\.0\.1:\d+ channel can0: the hub closed"):
            bus.recv(2.0)
    finally:
        bus.shutdown()
        srv.close()


def test_a_hub_that_goes_away_is_an_error_naming_it(hub):
    bus = _native(hub.port)
    hub.stop()
    codec = dc.DroneCanCodec(10)
    with pytest.raises(can.CanOperationError, match=rf"socketcand 127\.0\.0\.1:{hub.port} channel can0"):
        for _ in range(50):
            codec.send(bus, [dc.raw_command([0.1, 0.2])])
            codec.drain(bus)
            time.sleep(0.01)
    bus.shutdown()


def test_bad_configs_and_frames_are_refused_by_name():
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    srv.close()
    with pytest.raises(CanConfigError, match=rf"interface=hil_hub.*port={port}.*cannot connect"):
        open_bus(interface="hil_hub", channel="can0", host="127.0.0.1", port=port)
    with pytest.raises(CanConfigError, match="port= is required"):
        open_bus(interface="hil_hub", channel="can0")
    hub = CanHub().start()
    try:
        bus = _native(hub.port)
        with pytest.raises(ValueError, match="frame 5: 9 data bytes, at most 8"):
            bus.client.send([(5, bytes(9), False)])
        bus.shutdown()
    finally:
        hub.stop()


def test_a_periods_read_on_the_hubs_local_end_matches_the_frame_by_frame_read():
    """CanHub.local_take (the bench's nodes, one native call) against the generic python-can
    path of DroneCanCodec.take on another client of the same bus: the same transfers, the same
    frames recorded, the frames after the RawCommand left for the next read."""
    hub = CanHub(local=True)
    local = HubBus(hub)
    clients: dict = {}
    joining = threading.Thread(target=lambda: clients.update(fc=_native(hub.port), listener=_reference(hub.port)))
    joining.start()
    while joining.is_alive():  # the owner serves its hub: the handshakes need it
        hub.pump(0.01)
    fc, listener = clients["fc"], clients["listener"]
    try:
        enc = dc.DroneCanCodec(10)
        other = dc.DroneCanCodec(33)
        cycle1 = [dc.array_command({0: 0.25, 1: -0.5}), dc.raw_command([0.5, -1.0])]
        enc.send(fc, cycle1)
        other.send(fc, [dc.node_status(7)])              # after the RawCommand: the next read's
        enc.send(fc, [dc.raw_command([0.1, 0.2])])
        ctl_frames = 2
        hub.inject_error_frames(ctl_frames, CAN_ERR_PROT)
        native, generic = dc.DroneCanCodec(0), dc.DroneCanCodec(0)
        until = (10, dc.DTID_RAW_COMMAND)
        got = native.take(local, until, 2.0)
        ref = generic.take(listener, until, 2.0)
        summary = lambda t: ([(r.source_node_id, r.data_type_id, r.transfer_id, r.frames) for r in t[0]], t[1], t[2])
        assert summary(got) == summary(ref)
        assert [r.data_type_id for r in got[0]] == [dc.DTID_ARRAY_COMMAND, dc.DTID_RAW_COMMAND] and got[2]
        assert len(got[1]) == 3 and got[1][0][:4] == (got[0][0].priority << 24 | dc.DTID_ARRAY_COMMAND << 8 | 10
                                                     | 0x80000000).to_bytes(4, "little")
        # the rest: NodeStatus from 33, the second RawCommand, then the error frames (counted, not recorded)
        got2, ref2 = native.take(local, until, 2.0), generic.take(listener, until, 2.0)
        assert summary(got2) == summary(ref2) and [r.source_node_id for r in got2[0]] == [33, 10]
        got3, ref3 = native.take(local, None, 0.0), generic.take(listener, None, 0.3)
        assert summary(got3) == summary(ref3) == ([], [], False)
        assert native.stats.error_frames == generic.stats.error_frames == ctl_frames
        t0 = time.monotonic()
        assert native.take(local, until, 0.2)[2] is False and time.monotonic() - t0 >= 0.2  # waited, then gave up
    finally:
        fc.shutdown()
        listener.shutdown()
        local.shutdown()
