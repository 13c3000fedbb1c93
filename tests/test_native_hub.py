"""The native CAN hub (native/src/hub.rs, re-exported by bridges/can/hub.py): the socketcand
protocol at the byte level, the scale fault injection against the codec, and clients that
misbehave or vanish while the others go on. Every wait is bounded; nothing is timed."""
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from bridges.can import dronecan_codec as dc
from bridges.can.bus import open_bus
from bridges.can.hub import CanHub, HubControl

ROOT = Path(__file__).resolve().parent.parent


class Raw:
    """A socketcand client on a bare socket, to see exactly what the hub writes."""

    def __init__(self, port: int, channel: str | None = "can0", control: bool = False) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = b""
        assert self.line() == "< hi >"
        if control:
            self.send("< control >")
            assert self.line() == "< ok >"
        elif channel:
            self.send(f"< open {channel} >")
            assert self.line() == "< ok >"
            self.send("< rawmode >")
            assert self.line() == "< ok >"

    def send(self, text: str) -> None:
        self.sock.sendall(text.encode())

    def _take(self) -> str | None:
        start, end = self.buf.find(b"<"), self.buf.find(b">")
        if start < 0 or end < 0:
            return None
        line, self.buf = self.buf[start:end + 1], self.buf[end + 1:]
        return line.decode()

    def line(self, timeout_s: float = 5.0) -> str:
        deadline = time.monotonic() + timeout_s
        while (got := self._take()) is None:
            self.sock.settimeout(max(0.01, deadline - time.monotonic()))
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("hub closed the connection")
            self.buf += data
        return got

    def lines_now(self) -> list[str]:
        """What is in the socket already, without waiting."""
        self.sock.settimeout(0)
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                break
            if not data:
                break
            self.buf += data
        out = []
        while (got := self._take()) is not None:
            out.append(got)
        return out

    def close(self) -> None:
        self.sock.close()


def frame_fields(line: str) -> tuple[str, str]:
    """`< frame ID SECS.USECS DATA >` -> (ID, DATA)."""
    words = line.strip("<> ").split()
    assert words[0] == "frame" and len(words) in (3, 4), line
    float(words[2])
    return words[1], words[3] if len(words) == 4 else ""


def _bus(port: int) -> can.BusABC:
    return open_bus(interface="socketcand", channel="can0", host="127.0.0.1", port=port, tcp_tune=True)


def _until(what: str, cond, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s} s: {what}")
        time.sleep(0.005)


@pytest.fixture
def hub():
    h = CanHub().start()
    yield h
    h.stop()


def test_frames_out_in_socketcand_format_standard_and_extended(hub):
    a, b = Raw(hub.port), Raw(hub.port)
    a.send("< send 123 2 1 AB >< send 1F00A0B 0 >< send 0000007B 8 0 1 2 3 4 5 6 7 >")
    got = [frame_fields(b.line()) for _ in range(3)]
    assert got == [("123", "01AB"), ("01F00A0B", ""), ("0000007B", "0001020304050607")]
    assert a.lines_now() == []  # no echo without +echo
    assert hub.frames == 3 and hub.malformed == 0
    a.close()
    b.close()


def test_the_echo_comes_after_every_other_client_has_the_frame(hub):
    others = [Raw(hub.port), Raw(hub.port)]
    me = Raw(hub.port, "can0+echo")
    listener_only = Raw(hub.port, channel=None)  # said hi, never opened: hears nothing
    for i in range(20):
        me.send(f"< send 1000{i:04X} 1 {i:X} >")
        echo = me.line()
        assert frame_fields(echo) == (f"1000{i:04X}", f"{i:02X}")
        for o in others:  # already in their sockets when the echo arrives
            assert [frame_fields(x) for x in o.lines_now()] == [(f"1000{i:04X}", f"{i:02X}")]
    # error frames: every raw client, the echo client last, then `< ok >` to the controller
    ctl = Raw(hub.port, control=True)
    ctl.send("< errors 3 88 >")
    assert ctl.line() == "< ok >"
    for c in [*others, me]:
        got = c.lines_now()
        assert len(got) == 3 and all(x.startswith("< error 00000088 ") for x in got), got
    assert listener_only.lines_now() == []
    assert hub.error_frames == 3
    for c in [*others, me, listener_only, ctl]:
        c.close()


def test_one_write_carries_everything_one_read_brought(hub):
    rx, tx = Raw(hub.port), Raw(hub.port)
    tx.send("".join(f"< send 10{i:X} 1 {i:X} >" for i in range(10)))
    got = [frame_fields(rx.line())[0] for _ in range(10)]
    assert got == [f"10{i:X}" for i in range(10)]
    rx.close()
    tx.close()


def test_malformed_commands_are_counted_and_answered_and_the_hub_serves_on(hub):
    good_rx = _bus(hub.port)
    bad = Raw(hub.port, channel=None)
    bad.send("< rawmode >")  # before open
    assert bad.line() == "< error unknown command >"
    bad.send("< open can0 >< rawmode >")
    assert [bad.line(), bad.line()] == ["< ok >", "< ok >"]
    bad.send("< send zz 2 1 2 >< send 123 9 1 2 3 4 5 6 7 8 9 >< send 123 2 1 >< send 123 1 100 >"
             "< bogus >noise without brackets< >")
    assert bad.line() == "< error unknown command >"
    _until("6 malformed", lambda: hub.malformed == 6)
    # the same client and the others still work
    bad.send("< send 321 1 7 >")
    m = good_rx.recv(5.0)
    assert m is not None and m.arbitration_id == 0x321 and bytes(m.data) == b"\x07" and not m.is_extended_id
    tx = _bus(hub.port)
    tx.send(can.Message(arbitration_id=0x1234567, data=b"\x01\x02", is_extended_id=True))
    m = good_rx.recv(5.0)
    assert m is not None and m.arbitration_id == 0x1234567 and m.is_extended_id
    assert hub.malformed == 6 and hub.frames == 2
    ctl = HubControl(hub.host, hub.port)
    with pytest.raises(RuntimeError, match="bad errors command"):
        ctl.sock.sendall(b"< errors 1001 88 >")
        ctl._expect("ok")
    assert hub.malformed == 7
    for c in (good_rx, tx):
        c.shutdown()
    bad.close()
    ctl.close()


def test_a_client_vanishing_mid_stream_does_not_disturb_the_others(hub):
    rx1, rx2 = Raw(hub.port), Raw(hub.port)
    tx = Raw(hub.port, "can0+echo")
    quitter = Raw(hub.port)
    half = Raw(hub.port)
    n = 200
    for i in range(n):
        tx.send(f"< send 0A00{i:04X} 2 {i & 0xFF:X} {i >> 8:X} >")
        if i == 50:
            half.send("< send 12")  # half a command, then gone
            half.close()
        if i == 100:  # a reset, not a clean close: unread data in its socket
            quitter.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            quitter.close()
        assert frame_fields(tx.line())[0] == f"0A00{i:04X}"  # echoed: the others have it
    for rx in (rx1, rx2):
        got = [frame_fields(rx.line()) for _ in range(n)]
        assert got == [(f"0A00{i:04X}", f"{i & 0xFF:02X}{i >> 8:02X}") for i in range(n)]
        assert rx.lines_now() == []
    late = Raw(hub.port)  # still accepting
    tx.send("< send 7FF 0 >")
    assert frame_fields(late.line()) == ("7FF", "")
    assert hub.frames == n + 1 and hub.malformed == 0
    for c in (rx1, rx2, tx, late):
        c.close()


def test_scale_halves_a_multi_frame_array_command_re_encoded():
    hub = CanHub(scale=(dc.DTID_ARRAY_COMMAND, 0.5)).start()
    try:
        tx, rx = _bus(hub.port), _bus(hub.port)
        enc, dec = dc.DroneCanCodec(10), dc.DroneCanCodec(1)
        ref = dc.DroneCanCodec(10)  # what the FC would have sent for the halved command
        sent, want_frames = [], []
        for k in range(12):
            cmd = {0: 0.5 - 0.1 * k, 1: -0.25 + 0.05 * k, 2: 0.75}
            frames = enc.encode(dc.array_command(cmd))
            assert len(frames) > 1
            halved = dc.array_command({i: v * 0.5 for i, v in cmd.items()})
            want_frames += [(m.arbitration_id, bytes(m.data)) for m in ref.encode(halved)]
            sent.append(cmd)
            for m in frames + enc.encode(dc.raw_command([0.05 * k])):  # RawCommand: not scaled
                tx.send(m)
        got, raw, frames_rx = [], [], []
        deadline = time.monotonic() + 10
        while (len(got) < len(sent) or len(raw) < len(sent)) and time.monotonic() < deadline:
            m = rx.recv(1.0)
            if m is None:
                continue
            if (m.arbitration_id >> 8) & 0xFFFF == dc.DTID_ARRAY_COMMAND:
                frames_rx.append((m.arbitration_id, bytes(m.data)))
            if (r := dec.feed(m)) is not None:
                (got if r.data_type_id == dc.DTID_ARRAY_COMMAND else raw).append(r)
        assert dec.stats.bad_transfers == 0 and dec.stats.lost_transfers == 0, dec.stats.last_errors
        assert frames_rx == want_frames  # same transfer ids, new CRC, frame for frame
        assert [r.transfer_id for r in got] == list(range(len(sent)))
        for r, cmd in zip(got, sent, strict=True):
            values = {c.actuator_id: c.command_value for c in r.payload.commands}
            assert values == pytest.approx({i: v * 0.5 for i, v in cmd.items()}, abs=1e-3)
        assert [list(r.payload.cmd) for r in raw] == [[round(0.05 * k * 8191)] for k in range(len(sent))]
        tx.shutdown()
        rx.shutdown()
    finally:
        hub.stop()


def test_scale_rounds_raw_commands_as_python_does_and_passes_bad_transfers_on():
    hub = CanHub(scale=(dc.DTID_RAW_COMMAND, 0.5)).start()
    try:
        tx, rx = Raw(hub.port), Raw(hub.port)
        enc, dec = dc.DroneCanCodec(10), dc.DroneCanCodec(1)
        # 10 values: 18 bytes, three frames with a CRC; halves of odd numbers round half to even
        values = [4093, 4095, -4093, -4095, 8191, -8191, 1, 3, 0, 5]
        frames = enc.encode(dc.RawCommand(cmd=values))
        assert len(frames) == 3

        def send(ms):
            tx.send("".join(f"< send {m.arbitration_id:08X} {len(m.data):X} "
                            + " ".join(f"{b:02X}" for b in m.data) + " >" for m in ms))

        def take():
            fid, data = frame_fields(rx.line())
            return dec.feed(can.Message(arbitration_id=int(fid, 16), data=bytes.fromhex(data), is_extended_id=True))

        send(frames)
        got = [take() for _ in range(3)][-1]
        assert list(got.payload.cmd) == [round(v * 0.5) for v in values] == [2046, 2048, -2046, -2048, 4096, -4096,
                                                                             0, 2, 0, 2]
        # a transfer with a broken CRC is not re-encoded: it reaches the receivers as it was sent
        broken = enc.encode(dc.RawCommand(cmd=values))
        data = bytearray(broken[0].data)
        data[0] ^= 0xFF
        broken[0] = can.Message(arbitration_id=broken[0].arbitration_id, data=bytes(data), is_extended_id=True)
        send(broken)
        assert [take() for _ in range(3)] == [None, None, None]
        assert dec.stats.bad_transfers == 1
        # and the next good one is scaled again
        send(enc.encode(dc.RawCommand(cmd=[1000])))
        assert list(take().payload.cmd) == [500]
        tx.close()
        rx.close()
    finally:
        hub.stop()


@pytest.mark.parametrize("scale", [(341, 0.5), (1030, float("nan"))])
def test_scale_refuses_what_it_cannot_do(scale):
    with pytest.raises(ValueError, match="scale"):
        CanHub(scale=scale)


def test_serve_forever_ends_on_stop_or_a_gone_parent_and_serves_only_once():
    import threading
    hub = CanHub()
    hub.serve_forever(parent_pid=-1)  # "the parent is gone": returns at once
    t = threading.Thread(target=hub.serve_forever)
    t.start()
    a, b = Raw(hub.port), Raw(hub.port)  # answered: it serves
    a.send("< send 123 0 >")
    assert frame_fields(b.line()) == ("123", "")
    with pytest.raises(RuntimeError, match="already serving"):
        hub.start()
    hub.stop()
    t.join(timeout=5)
    assert not t.is_alive()
    with pytest.raises(ConnectionError):
        b.line()
    with pytest.raises(RuntimeError, match="stopped"):
        hub.start()
    a.close()
    b.close()


def test_the_hub_process_ends_on_sigint_and_names_a_bad_scale_flag(tmp_path):
    port_file = tmp_path / "port"
    proc = subprocess.Popen([sys.executable, "-m", "bridges.can.hub", "--port", "0", "--port-file", str(port_file),
                             "--parent-pid", str(os.getpid())], cwd=ROOT, stderr=subprocess.PIPE)
    try:
        _until("the hub's port file", lambda: port_file.exists() and port_file.read_text().strip(), 30.0)
        a, b = Raw(int(port_file.read_text())), Raw(int(port_file.read_text()))
        a.send("< send 123 1 5 >")
        assert frame_fields(b.line()) == ("123", "05")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0  # a hang guard, generous for a loaded machine
        a.close()
        b.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    for bad in ("1234:0.5", "1030", "x:y"):
        r = subprocess.run([sys.executable, "-m", "bridges.can.hub", "--scale", bad], cwd=ROOT,
                           capture_output=True, text=True, timeout=30)
        assert r.returncode == 2 and f"--scale '{bad}'" in r.stderr.splitlines()[-1], r.stderr
