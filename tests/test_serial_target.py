"""`--fc serial:/dev/...`: the bench opens a serial device as it would a Cube Orange. Here the
device is one end of a null-modem made of two real pty pairs, with the emulated FC in
real-time mode (no lockstep, GCS on the same port) on the other end."""
import math
import os
import select
import subprocess
import sys
import threading

from bridges.link import LinkClosedError, PtyLink
from bridges.mavlink_hil import Mode
from hil.bench.bench import Bench, BenchConfig

from conftest import LENIENT_STALL_S


def _relay(a: PtyLink, b: PtyLink, stop: threading.Event) -> None:
    fds = {a.fileno(): b, b.fileno(): a}
    while not stop.is_set():
        ready, _, _ = select.select(list(fds), [], [], 0.05)
        for fd in ready:
            try:
                data = os.read(fd, 65536)
                fds[fd].write(data)
            except (OSError, LinkClosedError):  # the test is over and closed the ptys
                return


def test_serial_target_runs_real_time_against_a_device_path(tmp_path):
    fc_side, bench_side = PtyLink(), PtyLink()
    stop = threading.Event()
    relay = threading.Thread(target=_relay, args=(fc_side, bench_side, stop), daemon=True)
    relay.start()
    fc = subprocess.Popen([sys.executable, "-m", "ci", "--link", fc_side.peer_url, "--realtime", "--gcs", "none"])
    try:
        b = Bench(BenchConfig(out_dir=tmp_path, fc=bench_side.slave_path + ",921600", stall_timeout_s=LENIENT_STALL_S)).start()
        assert not b.pacing.lockstep and b.fc.endpoint.link.url == f"serial:{bench_side.slave_path},921600"
        with b:
            b.hold_at_pitch(0.0)
            b.run_for(1.2)
            b.vehicle.set_mode(Mode.GROUND)  # commands on the same port, as on a Cube's USB
            b.vehicle.arm()
            b.release()
            b.run_for(2.0)
            assert abs(math.degrees(b.physics.pitch_rad())) < 5.0
            assert len(b.pacing.rtt_s) > 0.9 * b.timing.cycles - 10
    finally:
        stop.set()
        fc.terminate()
        fc.wait(timeout=5)
        fc_side.close()
        bench_side.close()


def test_a_serial_fc_can_bring_its_can_port_through_a_python_can_adapter(tmp_path):
    """`can=INTERFACE:CHANNEL[@BITRATE]`: the Cube's CAN port, where the bench's nodes go; a port
    that is not there is refused naming the interface and the channel."""
    import can
    import pytest
    from hil.targets.base import FcTargetError
    from hil.targets.serial import SerialFc

    bench_side = PtyLink()
    try:
        t = SerialFc(f"{bench_side.slave_path},921600,can=virtual:cube-can,can_nodes=fixtures/ardupilot/dronecan.toml",
                     tmp_path)
        links = t.open()
        peer = can.Bus(interface="virtual", channel="cube-can")
        links.can.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=True))
        assert peer.recv(1.0).arbitration_id == 0x123 and t.can_node_map.name == "dronecan.toml"
        assert "CAN virtual:cube-can" in t.describe()
        t.close()
        peer.shutdown()
        gone = SerialFc(f"{bench_side.slave_path},can=slcan:{tmp_path / 'ttyACM9'}@1000000", tmp_path)
        with pytest.raises(FcTargetError, match=r"its CAN port: CAN bus interface=slcan, channel=.*ttyACM9"):
            gone.open()
        with pytest.raises(FcTargetError, match="can=INTERFACE:CHANNEL"):
            SerialFc(f"{bench_side.slave_path},can=slcan", tmp_path)
        with pytest.raises(FcTargetError, match="can_nodes= needs can="):
            SerialFc(f"{bench_side.slave_path},can_nodes=x.toml", tmp_path)
    finally:
        bench_side.close()
