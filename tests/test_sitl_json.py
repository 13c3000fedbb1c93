"""The JSON SITL backend against a protocol peer written from ArduPilot's spec
(libraries/SITL/examples/JSON/readme.md): servo packets at 400 and 1200 Hz over UDP, with
dropped and duplicated frames, a restart and SITL's placeholder frames; replies checked field
by field, with units, frames and their framing; the stand; `hil serve --fc sitl-json` recording."""
import json
import math
import socket
import struct
import threading

import pytest

from sim_server.plant import Plant
from hil.targets.sitl_json import DEFAULT_SERVO_MAP, MAGIC_16, MAGIC_32, SitlJsonServer, quaternion_is_unit
from sim_server.vehicle import load_outputs, load_vehicle


@pytest.fixture
def server():
    srv = SitlJsonServer(Plant(load_vehicle(), seed=1), load_outputs(DEFAULT_SERVO_MAP), port=0, initial_pitch_rad=-math.pi / 2)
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
    # framed "\n" before and after (the readme): SITL drops a first reply without the leading one
    assert line.startswith(b"\n") and line.endswith(b"\n") and line.count(b"\n") == 2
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


def test_the_servo_map_gives_plant_controls():
    from sim_server.actuators import PlantControls
    pwm = [1500] * 16
    pwm[:6] = [1250, 2200, 1000, 1750, 0, 1500]  # thrust clamped at 1, wheel_left not driven
    assert load_outputs(DEFAULT_SERVO_MAP).plant_controls(tuple(pwm)) == PlantControls(
        throttle=(0.25, 1.0), tilt_units=(-1.0, 0.5), wheel_duty=(0.0, 0.0))


def _upright_server(**kw):
    srv = SitlJsonServer(Plant(load_vehicle(), seed=1), load_outputs(DEFAULT_SERVO_MAP), port=0, initial_pitch_rad=0.0, **kw)
    sock = _peer(srv.port)

    def send(k, pwm, rate):
        sock.send(struct.pack("<HHI16H", MAGIC_16, rate, k, *(list(pwm) + [0] * 16)[:16]))
        data, peer = srv.sock.recvfrom(65536)
        reply = srv.handle(data)
        srv.sock.sendto(reply, peer)
        return json.loads(sock.recv(65536))
    return srv, send


def test_servos_slew_at_their_rate_in_physics_time_at_1200_hz_frames():
    srv, send = _upright_server()
    srv.physics.hold(True)
    rate = srv.physics.params.servo.rate_max_rad_s
    rng = srv.physics.params.servo.range_rad
    for k in range(60):  # 50 ms of 1200 Hz frames asking for full throw
        send(k, [1000, 1000, 2000, 2000, 1500, 1500], 1200)
    sp = srv.plant.tilt_setpoint_rad[0]
    assert rng > 3 * rate * 0.05  # full throw is further than even three times the right slew
    # the servo's rate over physics time, not one 400 Hz period's slew per frame (3x as fast)
    assert sp == pytest.approx(rate * 60 / 1200, rel=1e-6)
    assert srv.plant.ground_truth().tilt_rad[0] <= rate * 0.05 + 1e-3
    srv.close()


def test_placeholder_frames_before_sitl_outputs_are_ready_drive_nothing():
    srv, send = _upright_server()
    srv.physics.hold(True)  # so that only the actuators could move anything
    for k in range(600):  # SITL's first 0.5 s: 1000 us on all 16 channels
        send(k, [1000] * 16, 1200)
    gt = srv.plant.ground_truth()
    assert srv.stats.placeholders == 600
    assert all(abs(a) < 1e-3 for a in gt.tilt_rad)             # not driven to -1 (full throw)
    assert all(abs(w) < 1e-3 for w in gt.wheel_speed_rad_s)     # nor the wheels to full reverse
    send(600, [1000, 1000, 1500, 2000, 1500, 1500] + [0] * 10, 1200)  # outputs ready: now it is a command
    assert srv.stats.placeholders == 600 and srv.plant.tilt_setpoint_rad[1] > 0
    srv.close()


def test_a_stand_holds_the_robot_upright_until_thrust_lifts_it():
    from sim_server.stand import StandConfig
    srv, send = _upright_server(stand=StandConfig(release_thrust_fraction=0.9, catch_within_m=0.05))
    z0 = srv.plant.ground_truth().position_m[2]
    for k in range(1200):  # 1 s idle, wheels driven: unheld it would tip over on them
        send(k, [1000, 1000, 1500, 1500, 1800, 1800], 1200)
    gt = srv.plant.ground_truth()
    assert srv.stand.holding and abs(gt.pitch_rad) < 0.01 and abs(gt.position_m[2] - z0) < 0.005
    k = 1200
    while srv.stand.holding and k < 4800:  # full throttle, tilts centred: the stand lets go
        send(k, [2000, 2000, 1500, 1500, 1500, 1500], 1200)
        k += 1
    assert not srv.stand.holding
    released = srv.plant.ground_truth()
    assert sum(released.thrust_n) >= 0.9 * srv.stand.weight_n
    rise_end = k + 600
    while srv.plant.ground_truth().position_m[2] < z0 + 0.06 and k < rise_end:  # open loop: a hop, not a flight
        send(k, [2000, 2000, 1500, 1500, 1500, 1500], 1200)
        k += 1
    assert srv.plant.ground_truth().position_m[2] >= z0 + 0.06  # it lifted off the stand
    assert not srv.stand.holding  # and the stand did not catch it on the way up
    while not srv.stand.holding and k < 12000:  # motors off: it comes down and the stand catches it
        send(k, [1000, 1000, 1500, 1500, 1500, 1500], 1200)
        k += 1
    assert srv.stand.holding and srv.plant.ground_truth().position_m[2] < z0 + 0.05
    srv.close()


def test_hil_serve_sitl_json_records_every_frame_into_out(tmp_path):
    from mcap.reader import make_reader
    from hil.cli.serve import ServeConfig, serve
    from sim_server.stand import StandConfig
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    out = tmp_path / "serve"
    cfg = ServeConfig(fc=f"sitl-json:127.0.0.1:{port}", out_dir=out, pitch_deg=0.0, seconds=0.5, stand=StandConfig())
    done = threading.Event()

    def sitl():  # as SITL does: a frame, its reply, the next; a frame unanswered is sent again
        sock = _peer(port)
        sock.settimeout(0.2)
        k = 0
        while not done.is_set():
            pwm = [1000] * 16 if k < 100 else [1100, 1100, 1500, 1500, 1500, 1500] + [0] * 10
            try:
                sock.send(struct.pack("<HHI16H", MAGIC_16, 400, k, *pwm))
                sock.recv(65536)
                k += 1
            except (socket.timeout, ConnectionRefusedError):
                continue

    peer = threading.Thread(target=sitl, daemon=True)
    peer.start()
    lines: list[str] = []
    try:
        assert serve(cfg, say=lines.append) == 0   # in the main thread: it installs a SIGTERM handler
    finally:
        done.set()
        peer.join(timeout=5)
    counts, events = {}, []
    with open(out / "run.mcap", "rb") as f:
        for _, ch, m in make_reader(f).iter_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
            if ch.topic == "/hil/events":
                events.append(json.loads(m.data)["event"])
    assert counts["/sitl/servo"] == counts["/sitl/state"] == counts["/sim/ground_truth"] == 200  # 0.5 s at 400 Hz
    assert counts["/sim/actuators_applied"] == counts["/sim/power"] == 200
    assert events == ["stand", "sitl_outputs_ready"]
    assert "placeholders before SITL's outputs were ready: 100" in lines[-1]
