"""A real adapter protocol over a real pty: python-can's `slcan` interface (a Cube Orange's
second USB port speaks SLCAN) against an SLCAN device on the far end. The device, a test
double of the adapter, answers the Lawicel commands python-can sends and carries the bus: a
wheel driver node behind it takes the bench's DroneCAN RawCommand and ArrayCommand and
answers with esc.Status, all framed by the native codec on both sides."""
import os
import select
import threading
import time

import can
import pytest

from bridges.can import dronecan_codec as dc
from bridges.can.bus import open_bus, send_frames
from bridges.link import PtyLink


class SlcanDevice(threading.Thread):
    """The adapter's side of SLCAN on a pty master: commands acknowledged with CR, frames
    `Tiiiiiiiildd..` both ways (extended ids, as DroneCAN uses), `Z` after each transmit."""

    def __init__(self, master_fd: int, node: "WheelNode") -> None:
        super().__init__(daemon=True)
        self.fd, self.node = master_fd, node
        self.commands: list[str] = []
        self.open = False
        self.stop = threading.Event()

    def run(self) -> None:
        buf = b""
        while not self.stop.is_set():
            if not select.select([self.fd], [], [], 0.05)[0]:
                continue
            try:
                data = os.read(self.fd, 4096)
            except OSError:
                return  # the bench closed its end
            buf += data
            while b"\r" in buf:
                line, _, buf = buf.partition(b"\r")
                self._line(line.decode("ascii"))

    def _line(self, line: str) -> None:
        self.commands.append(line[:1])
        if line[:1] in ("O", "L"):
            self.open = True
        elif line == "C":
            self.open = False
        if line.startswith("T") and self.open:
            msg = can.Message(arbitration_id=int(line[1:9], 16), data=bytes.fromhex(line[10:10 + 2 * int(line[9])]),
                              is_extended_id=True)
            os.write(self.fd, b"Z\r")
            for reply in self.node.on_frame(msg):
                os.write(self.fd, f"T{reply.arbitration_id:08X}{reply.dlc}{reply.data.hex().upper()}\r".encode())
        elif line.startswith("V"):
            os.write(self.fd, b"V1013\r")
        else:
            os.write(self.fd, b"\r")


class WheelNode:
    """A wheel driver (node 13, ESC 0) behind the adapter: esc.Status answers each RawCommand."""

    def __init__(self) -> None:
        self.codec, self.rx = dc.DroneCanCodec(13), dc.DroneCanCodec(0)
        self.raw: list[list[int]] = []
        self.arrays: list[list[tuple[int, float]]] = []

    def on_frame(self, msg: can.Message) -> list[can.Message]:
        r = self.rx.feed(msg)
        if r is None:
            return []
        if r.data_type_id == dc.DTID_ARRAY_COMMAND:
            self.arrays.append([(c.actuator_id, c.command_value) for c in r.payload.commands])
            return []
        if r.data_type_id != dc.DTID_RAW_COMMAND:
            return []
        self.raw.append(list(r.payload.cmd))
        return self.codec.encode(dc.EscStatus(error_count=len(self.raw), voltage=24.0, rpm=r.payload.cmd[0],
                                              esc_index=0))


@pytest.fixture
def slcan_bus():
    link = PtyLink()
    node = WheelNode()
    device = SlcanDevice(link.fileno(), node)
    device.start()
    bus = open_bus(interface="slcan", channel=link.slave_path, bitrate=1_000_000, sleep_after_open=0.0)
    yield bus, device, node
    bus.shutdown()
    device.stop.set()
    device.join(timeout=2)
    link.close()


def test_dronecan_over_python_can_slcan_through_a_pty(slcan_bus):
    bus, device, node = slcan_bus
    fc = dc.DroneCanCodec(10)
    statuses = []
    for k in range(20):
        frames = fc.encode(dc.array_command({0: k / 20, 1: -k / 20})) + fc.encode(dc.raw_command([k / 40, 0.0]))
        send_frames(bus, frames)  # python-can's slcan send(), one frame a line
        deadline = time.monotonic() + 2.0
        while len(statuses) <= k and time.monotonic() < deadline:
            msg = bus.recv(0.1)
            if msg is not None and (r := fc.feed(msg)) is not None and r.data_type_id == dc.DTID_ESC_STATUS:
                statuses.append(r)
        assert len(statuses) == k + 1, f"no esc.Status for command {k} within 2 s over {bus.channel_info}"
    assert device.commands[:2] == ["C", "S"] and "O" in device.commands  # python-can's opening: close, bitrate, open
    assert node.raw == [[round(k / 40 * 8191), 0] for k in range(20)]
    assert [round(v, 2) for _, v in node.arrays[-1]] == [0.95, -0.95] and len(node.arrays) == 20
    assert [s.payload.rpm for s in statuses] == [round(k / 40 * 8191) for k in range(20)]
    assert statuses[-1].payload.error_count == 20 and statuses[-1].source_node_id == 13 and statuses[-1].frames == 3
    assert fc.stats.bad_transfers == 0 and node.rx.stats.bad_transfers == 0 and fc.stats.lost_transfers == 0


def test_an_unplugged_slcan_port_is_a_clear_error():
    from bridges.can.bus import CanConfigError
    with pytest.raises(CanConfigError, match="interface=slcan, channel=/dev/nonexistent-slcan"):
        open_bus(interface="slcan", channel="/dev/nonexistent-slcan", bitrate=1_000_000, sleep_after_open=0.0)
