"""`--fc tcpin:HOST:PORT` (hil/targets/serial.py TcpHilFc): firmware that connects to the
bench as a TCP client, as PX4 SITL's simulator_mavlink does. The bench listens first, hears the
firmware's HEARTBEAT, runs free until its first HIL_ACTUATOR_CONTROLS (PX4 sends none until its
outputs exist) and is lockstep from then on (hil/bench/pacing.py FreeRunLockstepPacing). The emulated
FC connects here as the client; a real PX4 is issue 16's next step."""
import socket
import subprocess
import sys

import pytest

from hil.targets.base import FcTargetError
from hil.targets.registry import make_target


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_firmware_connecting_over_tcp_is_run_free_until_it_replies_then_in_lockstep(make_bench):
    port = _free_port()
    # the firmware starts after the bench listens, as PX4 SITL does ("waiting for simulator")
    fc = subprocess.Popen(["sh", "-c", f"sleep 0.3; exec {sys.executable} -m ci --link tcp:127.0.0.1:{port} --gcs none"])
    try:
        bench = make_bench(fc=f"tcpin:127.0.0.1:{port}")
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
        fc.kill()


def test_bad_tcpin_specs_are_refused_in_one_line(tmp_path):
    with pytest.raises(FcTargetError, match="expected tcpin:HOST:PORT"):
        make_target("tcpin:", tmp_path)
    with pytest.raises(FcTargetError, match="unknown option 'fast'"):
        make_target("tcpin:127.0.0.1:4560,fast", tmp_path)
    assert make_target("tcpin:127.0.0.1:4560,realtime", tmp_path).pacing == "realtime-free-start"
    assert make_target("tcpin:127.0.0.1:4560", tmp_path).pacing == "lockstep-free-start"
