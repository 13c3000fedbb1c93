"""`hil serve`: the emulated FC in real time, reachable by MAVProxy on the GCS port and by
MAVSDK on the API port, as with PX4 SITL; Ctrl-C closes the recording cleanly."""
import json
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from pymavlink import mavutil

from bridges.mavlink_hil import Mode


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Output:
    """A process's output, in a file (no pipe and no reader thread between it and the test)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def text(self) -> str:
        return self.path.read_text(errors="replace") if self.path.exists() else ""

    def wait_for(self, proc: subprocess.Popen, texts: list[str], timeout_s: float) -> str:
        """The output once all of `texts` have appeared, the process ended, or timeout_s passed."""
        deadline = time.monotonic() + timeout_s
        while not all(t in (text := self.text()) for t in texts) and proc.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.05)
        return self.text()


@pytest.fixture
def served(tmp_path: Path):
    gcs, api = _free_udp_port(), _free_udp_port()
    out = tmp_path / "serve"
    output = _Output(tmp_path / "serve.out")
    with open(output.path, "w") as sink:  # -X faulthandler: a SIGABRT below dumps where it hangs
        proc = subprocess.Popen([sys.executable, "-X", "faulthandler", "-m", "hil.cli", "serve", "--fc", "loopback",
                                 "--out", str(out), "--gcs", f"udpout:127.0.0.1:{gcs}",
                                 "--api", f"udpout:127.0.0.1:{api}"],
                                stdin=subprocess.DEVNULL, stdout=sink, stderr=subprocess.STDOUT)
    try:
        expected = [f"udpin:127.0.0.1:{gcs}", f"udpin://127.0.0.1:{api}", "recording:"]
        text = output.wait_for(proc, expected, 60.0)  # a hang guard: the banner comes within seconds
        if not all(t in text for t in expected):
            running = proc.poll() is None
            if running:
                proc.send_signal(signal.SIGABRT)
                proc.wait(10)
            fc_log = "".join(p.read_text(errors="replace") for p in out.glob("*.log"))
            pytest.fail(f"no banner within 60 s (running: {running}); output: {output.text()!r}; FC log: {fc_log!r}")
        proc.output = output
        yield proc, gcs, api, out
    finally:  # also when the banner is wrong: no server left running
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _stop(proc) -> str:
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)  # a hang guard: generous for a loaded machine
    rest = proc.output.text()
    assert proc.returncode == 0, rest
    return rest


def _assert_recording_closed(out: Path) -> None:
    with open(out / "run.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()  # only a cleanly closed file has its summary section
        assert summary is not None and summary.statistics.message_count > 1000
        assert reader.get_header().profile == ""


@pytest.mark.skipif(shutil.which("mavproxy.py") is None and not Path(sys.executable).with_name("mavproxy.py").exists(),
                    reason="MAVProxy not installed (dev.py installs it)")
def test_mavproxy_attaches_to_the_gcs_port_and_sees_mode_and_attitude(served):
    proc, gcs, _api, out = served
    mavproxy = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))
    mp = subprocess.Popen([sys.executable, mavproxy, f"--master=udpin:127.0.0.1:{gcs}", "--no-state", "--nowait"],
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          cwd=out.parent)
    lines: list[str] = []

    def read() -> None:
        for line in mp.stdout:
            lines.append(line)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()

    def until(marker: str, what: str) -> None:
        deadline = time.monotonic() + 60.0
        while not any(marker in line for line in lines):
            assert mp.poll() is None and time.monotonic() < deadline, f"MAVProxy: no {what} in 60 s: {''.join(lines)[-2000:]}"
            time.sleep(0.05)

    until("Detected vehicle 1:1", "vehicle detected")  # its start and its first heartbeats
    mp.stdin.write("status HEARTBEAT\nstatus ATTITUDE\n")
    mp.stdin.flush()
    until("ATTITUDE {", "answer to `status ATTITUDE`")  # its console answers between link reads
    mp.stdin.write("exit\n")
    mp.stdin.close()  # its console ends at EOF
    mp.wait(timeout=30)
    reader.join(10)
    text = "".join(lines)
    assert "Detected vehicle 1:1" in text, text
    hb = [l for l in text.splitlines() if "HEARTBEAT {" in l]
    att = [l for l in text.splitlines() if "ATTITUDE {" in l]
    assert hb and f"custom_mode : {int(Mode.IDLE)}" in hb[-1], text
    assert att and "pitch :" in att[-1], text
    assert "fence breach" not in text  # SYS_STATUS reports absent subsystems as healthy
    _stop(proc)
    _assert_recording_closed(out)


def test_mavutil_and_mavsdk_on_their_ports_then_ctrl_c_closes_the_recording(served):
    proc, gcs, api, out = served
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}", source_system=255)
    hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
    att = None
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and (att is None or att.time_boot_ms < 1000):  # filter settled
        att = m.recv_match(type="ATTITUDE", blocking=True, timeout=1)
    assert hb is not None and hb.custom_mode == Mode.IDLE and hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_HIL_ENABLED
    assert att is not None and abs(abs(att.pitch) - 1.5708) < 0.2  # lying on its back, as served
    m.close()

    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkDirectResult, MavlinkMessage
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{api}")
        system = sdk.first_autopilot(5.0)
        assert system is not None, "MAVSDK found no autopilot on the API port"
        direct = MavlinkDirect(system)
        cmd = MavlinkMessage(message_name="COMMAND_LONG", target_system_id=1, target_component_id=1,
                             fields_json=json.dumps({"target_system": 1, "target_component": 1, "command": 176,
                                                     "confirmation": 0, "param1": 1.0, "param2": float(Mode.GROUND)}))
        result, ack = [], []
        direct.send_command_async(cmd, lambda r, a, _ud: (result.append(r), ack.append(a)))
        deadline = time.monotonic() + 5
        while not result and time.monotonic() < deadline:
            time.sleep(0.01)
        assert result and result[0] == MavlinkDirectResult.SUCCESS
        assert json.loads(ack[0].fields_json)["result"] == 0  # MAV_RESULT_ACCEPTED
    finally:
        sdk.destroy()
    rest = _stop(proc)
    assert "recording closed" in rest
    _assert_recording_closed(out)
