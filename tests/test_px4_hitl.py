"""PX4 HITL over a serial port (hil/targets/px4_hitl.py, hil/bench/streaming.py): the target's
options checked in one line, a missing build named where it was looked for, and against the
real binary (../shared/px4-hitl): the recording holds PX4's HIL_ACTUATOR_CONTROLS with the HIL
bit and its own telemetry from the same link, and `hil serve` hands a ground station on UDP
PX4's HEARTBEAT (autopilot PX4, HIL flag), ATTITUDE and PARAM_VALUE."""
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from hil.record.runfile import iter_messages
from hil.targets.base import FcTargetError
from hil.targets.px4_hitl import Px4HitlFc, find_px4_hitl
from hil.targets.registry import make_target

ROOT = Path(__file__).resolve().parents[1]
HITL_DIR, LOOKED = find_px4_hitl()
needs_hitl = pytest.mark.skipif(HITL_DIR is None, reason="PX4 HITL not found; looked at: " + "; ".join(LOOKED))
HIL_ENABLED = mavlink.MAV_MODE_FLAG_HIL_ENABLED


@pytest.mark.parametrize("spec, message", [
    ("px4-hitl:,baud=57600", "baud 57600: below 100000"),
    ("px4-hitl:,sensor_hz=20", "sensor_hz 20: expected 50..1000 Hz"),
    ("px4-hitl:,baud=fast", "baud=fast: not a number"),
    ("px4-hitl:/opt/px4-hitl,turbo", "unknown option 'turbo'"),
    ("px4-hitl:,airframe=hexa", "airframe 'hexa'"),
    ("serial:/dev/ttyACM0,firmware=ardupilot", "unknown option 'firmware=ardupilot'"),
])
def test_a_bad_hitl_or_serial_option_is_one_line_naming_it(tmp_path, spec, message):
    with pytest.raises(FcTargetError, match=message):
        make_target(spec, tmp_path)


def test_the_serial_target_paces_by_its_firmware_and_px4_hitl_is_that_target(tmp_path):
    cube = make_target("/dev/ttyACM0,921600,firmware=px4", tmp_path)
    assert (cube.pacing, cube.firmware, cube.url, cube.lockstep) == ("realtime-stream", "px4", "/dev/ttyACM0,921600", False)
    assert make_target("serial:/dev/ttyACM0", tmp_path).pacing == "realtime"  # the DoubleBee contract: a reply a period
    hitl = make_target("px4-hitl:,baud=460800,sensor_hz=400,MPC_XY_P=0.4", tmp_path)
    assert isinstance(hitl, type(cube)) and hitl.pacing == "realtime-stream" and not hitl.lockstep
    assert (hitl.baud, hitl.control_rate_hz, hitl.params["MPC_XY_P"]) == (460800, 400.0, "0.4")


def test_missing_px4_hitl_names_the_three_places_looked(tmp_path, monkeypatch):
    import hil.targets.px4_hitl
    monkeypatch.setenv("PX4_HITL_DIR", str(tmp_path / "env"))
    monkeypatch.setattr(hil.targets.px4_hitl, "SHARED_DIR", tmp_path / "shared")
    target = Px4HitlFc(str(tmp_path / "given"), tmp_path)
    why = target.unavailable()
    assert why is not None and all(p in why for p in (str(tmp_path / "given"), "$PX4_HITL_DIR " + str(tmp_path / "env"),
                                                      "shared " + str(tmp_path / "shared")))
    with pytest.raises(FcTargetError, match="PX4 HITL not found"):
        target.open()


def test_hil_bench_refuses_px4_hitl_in_lockstep():
    r = subprocess.run([sys.executable, "-m", "hil.cli", "bench", "--fc", "px4-hitl"], capture_output=True, text=True,
                       cwd=ROOT)
    assert r.returncode == 2 and "runs in real time only (no lockstep); add --realtime" in r.stderr, r.stderr


def _frames(mcap: Path, topic: str) -> list[tuple[int, mavlink.MAVLink_message]]:
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    out = []
    for _, t_ns, data in iter_messages(mcap, [topic]):
        out += [(t_ns, m) for m in mav.parse_buffer(data) or [] if not isinstance(m, mavlink.MAVLink_bad_data)]
    return out


@needs_hitl
def test_hil_serve_px4_hitl_hands_a_ground_station_px4s_heartbeat_attitude_and_parameters(tmp_path):
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.2)
    port = gcs.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "serve", "--fc", "px4-hitl", "--seconds", "30", "--out",
                             str(tmp_path / "serve"), "--gcs", f"udpout:127.0.0.1:{port}",
                             "--api", f"udpout:127.0.0.1:{port}"], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                            cwd=ROOT)
    mav, me = mavlink.MAVLink(None), mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    mav.robust_parsing = True
    heartbeat, attitudes, param = None, 0, None
    deadline = time.monotonic() + 40.0
    try:  # PX4 also sends PARAM_VALUE unasked as its start-up sets parameters: only the answer counts
        while time.monotonic() < deadline and (param is None or attitudes <= 10):
            try:
                data, peer = gcs.recvfrom(65536)
            except socket.timeout:
                continue
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1:
                    if heartbeat is None:  # ask once, as a ground station would
                        gcs.sendto(me.param_request_read_encode(m.get_srcSystem(), 1, b"MPC_THR_HOVER", -1).pack(me), peer)
                    heartbeat = m
                attitudes += m.get_type() == "ATTITUDE"
                if heartbeat is not None and m.get_type() == "PARAM_VALUE" and m.param_id.rstrip("\x00") == "MPC_THR_HOVER":
                    param = m
    finally:
        proc.terminate()  # as Ctrl-C: the recording is closed cleanly
        proc.wait(30)
        gcs.close()
    assert heartbeat is not None and heartbeat.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert heartbeat.base_mode & HIL_ENABLED
    assert attitudes > 10
    assert param is not None and param.param_value == pytest.approx(0.55)  # the airframe's (fixtures/px4)
    # the recording: PX4's commands with the HIL bit, and its own telemetry, from the one serial link
    rx = _frames(tmp_path / "serve" / "run.mcap", "/hil/mavlink/rx")
    commands = [m for _, m in rx if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
    assert len(commands) > 100 and all(m.mode & HIL_ENABLED for m in commands[-100:])
    assert {"HEARTBEAT", "ATTITUDE", "SYS_STATUS", "PARAM_VALUE"} <= {m.get_type() for _, m in rx}
