"""The JSON SITL backend against a protocol peer written from ArduPilot's spec
(libraries/SITL/examples/JSON/readme.md): servo packets at 400 Hz over UDP, with dropped and
duplicated frames and a restart; replies checked field by field, with units and frames."""
import json
import math
import socket
import struct
import threading

import pytest

from sim_server.plant import Plant
from hil.sitl_json import MAGIC_16, MAGIC_32, ServoMap, SitlJsonServer, quaternion_is_unit
from sim_server.vehicle import ConfigError, load_vehicle


@pytest.fixture
def server():
    srv = SitlJsonServer(Plant(load_vehicle(), seed=1), ServoMap.load(), port=0, initial_pitch_rad=-math.pi / 2)
    stop = threading.Event()

    def loop():
        while not stop.is_set():
            srv.serve_once(0.05)

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    yield srv
    stop.set()
    t.join(timeout=2)
    srv.close()


def _peer(port):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(2.0)
    s.connect(("127.0.0.1", port))
    return s


def _send(sock, frame_count, pwm=None, channels=16, rate=400):
    pwm = list(pwm or [1000, 1000, 1500, 1500, 1500, 1500]) + [0] * 32
    if channels == 16:
        sock.send(struct.pack("<HHI16H", MAGIC_16, rate, frame_count, *pwm[:16]))
    else:
        sock.send(struct.pack("<HHI32H", MAGIC_32, rate, frame_count, *pwm[:32]))
    line = sock.recv(65536)
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    return json.loads(line)


def test_replies_field_by_field_with_units_and_frames(server):
    sock = _peer(server.port)
    first = _send(sock, 0)
    for k in range(1, 400):
        state = _send(sock, k)
    assert state["timestamp"] == pytest.approx(first["timestamp"] + 399 / 400, abs=1e-9)  # s, 1/frame_rate a frame
    ax, ay, az = state["imu"]["accel_body"]
    # lying flat on its back (paper pitch -90 deg): body x points up, so the specific force is +g on x (FRD)
    assert ax == pytest.approx(9.81, abs=0.3) and abs(ay) < 0.3 and abs(az) < 0.3
    assert all(abs(g) < 0.1 for g in state["imu"]["gyro"])  # rad/s, at rest
    assert quaternion_is_unit(state["quaternion"])
    w, x, y, z = state["quaternion"]
    # FRD -> NED: rotating the body x-axis gives the world up direction (-z in NED)
    xd = 2 * (x * z - w * y)  # third component of R(q) * [1, 0, 0]
    assert xd == pytest.approx(-1.0, abs=0.05)
    n, e, d = state["position"]
    assert d == pytest.approx(-0.06, abs=0.02)  # NED: the CG 6 cm above the floor is d = -0.06 m
    assert all(abs(v) < 0.05 for v in state["velocity"])
    assert state["rng_1"] > 12.0  # lying flat: the laser misses the floor (out of range)
    # the power model's pack: full, at rest (avionics and idle servos only: ~7 W)
    assert 25.0 < state["battery"]["voltage"] <= 25.2 and 0.2 < state["battery"]["current"] < 0.5


def test_32_channel_packets_and_the_servo_map(server):
    sock = _peer(server.port)
    pwm = [1000, 1000, 1900, 1100, 1500, 1500] + [1500] * 26
    for k in range(200):
        _send(sock, k, pwm, channels=32)
    gt = server.plant.ground_truth()
    rng = server.physics.params.servo.range_rad
    assert gt.tilt_rad[0] == pytest.approx(0.8 * rng, abs=0.05) and gt.tilt_rad[1] == pytest.approx(-0.8 * rng, abs=0.05)


def test_dropped_duplicated_and_restarted_frames(server):
    sock = _peer(server.port)
    a = _send(sock, 10)
    b = _send(sock, 10)            # duplicate: same answer, no step
    assert b == a and server.stats.duplicates == 1
    c = _send(sock, 13)            # 11 and 12 lost: counted, stepped once
    assert server.stats.lost == 2 and c["timestamp"] == pytest.approx(a["timestamp"] + 1 / 400, abs=1e-9)
    for k in range(14, 100):
        _send(sock, k)
    d = _send(sock, 0)             # the SITL restarted: the physics resets, time goes back
    assert server.stats.resets == 1 and d["timestamp"] < c["timestamp"]


def test_bad_packets_are_counted_not_fatal(server):
    sock = _peer(server.port)
    sock.send(b"\x00\x01garbage")
    sock.send(struct.pack("<HHI16H", 1234, 400, 1, *([1500] * 16)))
    assert _send(sock, 1)["timestamp"] >= 0
    assert server.stats.bad_packets == 2


def test_a_bad_servo_map_names_the_field(tmp_path):
    p = tmp_path / "map.toml"
    p.write_text("[channels]\nthrust_left = 1\nthrust_right = 2\ntilt_left = 40\ntilt_right = 4\nwheel_left = 5\nwheel_right = 6\n")
    with pytest.raises(ConfigError, match="map.toml: channels.tilt_left: expected an output number 1..32, got 40"):
        ServoMap.load(p)


def test_the_servo_map_gives_plant_controls():
    from sim_server.actuators import PlantControls
    pwm = [1500] * 16
    pwm[:6] = [1250, 2200, 1000, 1750, 0, 1500]  # thrust clamped at 1, wheel_left not driven
    assert ServoMap.load().plant_controls(tuple(pwm)) == PlantControls(
        throttle=(0.25, 1.0), tilt_units=(-1.0, 0.5), wheel_duty=(0.0, 0.0))
