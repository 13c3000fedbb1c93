"""`--fc tcpin:HOST:PORT` (hil/targets/serial.py TcpHilFc): firmware that connects to the
bench as a TCP client, as PX4 SITL's simulator_mavlink does. The bench listens first, hears the
firmware's HEARTBEAT, runs free until its first HIL_ACTUATOR_CONTROLS (PX4 sends none until its
outputs exist) and is lockstep from then on (hil/bench/pacing.py FreeRunLockstepPacing). The emulated
FC connects here as the client; a real PX4 is issue 16's next step."""
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from hil.targets.base import FcTargetError
from hil.targets.registry import make_target


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(port: int) -> bool:
    """The port is in LISTEN (state 0A) in /proc/net/tcp. A connect to find out would be taken
    by the bench as the firmware's own connection."""
    rows = Path("/proc/net/tcp").read_text().splitlines()[1:]
    return any(r.split()[1].endswith(f":{port:04X}") and r.split()[3] == "0A" for r in rows)


def _start_when_listening(port: int, started: list) -> None:
    deadline = time.monotonic() + 60.0
    while not _listening(port) and time.monotonic() < deadline:
        time.sleep(0.01)
    started.append(subprocess.Popen([sys.executable, "-m", "ci", "--link", f"tcp:127.0.0.1:{port}", "--gcs", "none"]))


def test_a_firmware_connecting_over_tcp_is_run_free_until_it_replies_then_in_lockstep(make_bench):
    port = _free_port()
    # the firmware starts once the bench listens, as PX4 SITL does ("waiting for simulator")
    started: list[subprocess.Popen] = []
    starter = threading.Thread(target=_start_when_listening, args=(port, started), daemon=True)
    starter.start()
    try:
        bench = make_bench(fc=f"tcpin:127.0.0.1:{port}")
        starter.join()
        fc = started[0]
        bench.hold_at_pitch(0.0)
        pacing = bench.pacing
        # how many periods run free (none, if the reply is in by the first read) depends on the
        # firmware's wall time; PX4, which needs sim time before it answers, is tests/test_px4.py
        bench.run_until(lambda: pacing.replying, 60.0, "the firmware's first HIL_ACTUATOR_CONTROLS")
        sent, replies = bench.fc.endpoint.stats.frames_tx, bench.fc.endpoint.stats.frames_rx
        bench.run_for(1.0)  # lockstep now: one reply a period, every one matched to its HIL_SENSOR
        assert bench.fc.endpoint.stats.frames_rx - replies >= 400
        assert bench.vehicle.heartbeats > 0 and bench.fc.endpoint.stats.frames_tx > sent
        bench.close()
        assert fc.wait(timeout=5) == 0  # the bench closed the link: a normal end
    finally:
        starter.join(60.0)
        for fc in started:
            fc.kill()


def test_bad_tcpin_specs_are_refused_in_one_line(tmp_path):
    with pytest.raises(FcTargetError, match="expected tcpin:HOST:PORT"):
        make_target("tcpin:", tmp_path)
    with pytest.raises(FcTargetError, match="unknown option 'fast'"):
        make_target("tcpin:127.0.0.1:4560,fast", tmp_path)
    assert make_target("tcpin:127.0.0.1:4560,realtime", tmp_path).pacing == "realtime-free-start"
    assert make_target("tcpin:127.0.0.1:4560", tmp_path).pacing == "lockstep-free-start"
