"""ArduPilot's JSON SITL backend, served by the DoubleBee physics (libraries/SITL/SIM_JSON.cpp).

The SITL sends a binary servo packet to UDP 9002, little-endian `<HHI16H`: magic 18458,
frame_rate (Hz), frame_count, pwm[16] (magic 29569 with pwm[32]). For each new frame the
server steps the physics by 1/frame_rate and answers the sender with one JSON object per
line: timestamp (s), imu.gyro (rad/s, body FRD), imu.accel_body (m/s^2, FRD specific force),
position and velocity (NED, m and m/s), quaternion (FRD -> NED, w x y z), rng_1 (m) and
battery (voltage V and current A, from the power model). A repeated frame_count is a duplicate: answered again, not stepped. A gap counts
lost frames. A frame_count that goes backwards means the SITL restarted: the physics resets,
and the timestamp going back to 0 tells ArduPilot so.
Hand-written framing: the packet is a fixed struct and the reply plain JSON, as the spec says.
"""
from __future__ import annotations

import json
import math
import socket
import struct
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from sim_server.actuators import PlantControls
from sim_server.plant import Plant
from sim_server.vehicle import ConfigError

MAGIC_16, MAGIC_32 = 18458, 29569
_PKT_16 = struct.Struct("<HHI16H")
_PKT_32 = struct.Struct("<HHI32H")
DEFAULT_SERVO_MAP = Path(__file__).resolve().parent.parent / "fixtures" / "sitl" / "servo_map.toml"
ACTUATORS = ("thrust_left", "thrust_right", "tilt_left", "tilt_right", "wheel_left", "wheel_right")


@dataclass
class ServoMap:
    """Which SITL output (1-based, as SERVOn) drives which actuator."""
    channels: dict[str, int]

    @classmethod
    def load(cls, path: Path = DEFAULT_SERVO_MAP) -> "ServoMap":
        try:
            raw = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError(path, "<file>", "not found") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(path, "<syntax>", str(exc)) from None
        ch = raw.get("channels", {})
        for name in ACTUATORS:
            v = ch.get(name)
            if not isinstance(v, int) or not 1 <= v <= 32:
                raise ConfigError(path, f"channels.{name}", f"expected an output number 1..32, got {v!r}")
        extra = set(ch) - set(ACTUATORS)
        if extra:
            raise ConfigError(path, f"channels.{sorted(extra)[0]}", f"unknown actuator (expected {list(ACTUATORS)})")
        return cls({k: ch[k] for k in ACTUATORS})

    def plant_controls(self, pwm: tuple[int, ...]) -> PlantControls:
        """PWM (1000-2000 us) -> the plant's controls: throttle 0..1 from 1000-2000 us, tilt
        and wheel duty -1..1 about 1500 us; an output not driven (0 us) gives 0."""
        c = {"thrust": [0.0, 0.0], "tilt": [0.0, 0.0], "wheel": [0.0, 0.0]}
        for name, out in self.channels.items():
            us = pwm[out - 1] if out - 1 < len(pwm) else 0
            kind, side = name.split("_")
            i = 0 if side == "left" else 1
            if us == 0:  # output not driven
                continue
            if kind == "thrust":
                c[kind][i] = min(1.0, max(0.0, (us - 1000) / 1000.0))
            else:
                c[kind][i] = min(1.0, max(-1.0, (us - 1500) / 500.0))
        return PlantControls(throttle=(c["thrust"][0], c["thrust"][1]), tilt_units=(c["tilt"][0], c["tilt"][1]),
                             wheel_duty=(c["wheel"][0], c["wheel"][1]))


@dataclass
class SitlStats:
    frames: int = 0
    duplicates: int = 0
    lost: int = 0
    resets: int = 0
    bad_packets: int = 0
    last_bad: list[str] = field(default_factory=list)


class SitlJsonServer:
    def __init__(self, plant: Plant, servo_map: ServoMap, host: str = "127.0.0.1", port: int = 9002,
                 initial_pitch_rad: float = 0.0) -> None:
        self.plant, self.physics, self.servo_map = plant, plant.physics, servo_map
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.port = self.sock.getsockname()[1]
        self.stats = SitlStats()
        self.initial_pitch_rad = initial_pitch_rad
        self._last_frame: int | None = None
        self._last_reply = b""
        self._step_remainder = 0.0
        self.physics.place_on_wheels(initial_pitch_rad)

    def close(self) -> None:
        self.sock.close()

    def handle(self, data: bytes) -> bytes | None:
        """One packet in, the reply out (None for a bad packet, which is counted)."""
        st = self.stats
        if len(data) >= 2:
            magic = struct.unpack_from("<H", data)[0]
            pkt = {MAGIC_16: _PKT_16, MAGIC_32: _PKT_32}.get(magic)
        else:
            pkt = None
        if pkt is None or len(data) != pkt.size:
            st.bad_packets += 1
            if len(st.last_bad) < 10:
                st.last_bad.append(f"{len(data)} bytes, magic {data[:2].hex()}")
            return None
        _, frame_rate, frame_count, *pwm = pkt.unpack(data)
        if self._last_frame is not None:
            if frame_count == self._last_frame:
                st.duplicates += 1
                return self._last_reply
            if frame_count < self._last_frame:  # the SITL restarted: so does the world
                st.resets += 1
                self.plant.reset()  # a restarted SITL starts on a fresh pack too
                self.physics.place_on_wheels(self.initial_pitch_rad)
                self._step_remainder = 0.0
            elif frame_count > self._last_frame + 1:
                st.lost += frame_count - self._last_frame - 1
        self._last_frame = frame_count
        st.frames += 1
        self.plant.actuate(self.servo_map.plant_controls(tuple(pwm)))
        self._advance(1.0 / max(1, frame_rate))
        self._last_reply = self._state_json()
        return self._last_reply

    def _advance(self, dt_s: float) -> None:
        """Physics steps for one SITL frame, then the power model over it; fractions of a step
        carry over, so time never drifts."""
        h = self.physics.model.opt.timestep
        self._step_remainder += dt_s
        n = int(self._step_remainder / h + 1e-9)
        self._step_remainder -= n * h
        self.plant.advance(n, dt_s, self.physics.time_s)

    def _state_json(self) -> bytes:
        s = self.plant.sample()
        gt = self.plant.ground_truth()
        w, x, y, z = gt.quat_wxyz  # FLU -> NWU; FRD -> NED flips y and z
        px, py, pz = gt.position_m
        vx, vy, vz = gt.velocity_m_s
        rp = self.physics.params.sensors.rangefinder
        state = {
            "timestamp": gt.time_s,
            "imu": {"gyro": list(s.gyro_frd_rad_s), "accel_body": list(s.accel_frd_m_s2)},
            "position": [px, -py, -pz],
            "velocity": [vx, -vy, -vz],
            "quaternion": [w, x, -y, -z],
            "rng_1": s.range_m if s.range_m is not None else rp.max_m + 1.0,
            "battery": {"voltage": self.plant.voltage_v, "current": self.plant.battery.current_a},  # V, A
        }
        return (json.dumps(state, separators=(",", ":")) + "\n").encode()

    def serve_once(self, timeout_s: float | None = 1.0) -> bool:
        """Receive one packet and answer it; False on timeout."""
        self.sock.settimeout(timeout_s)
        try:
            data, peer = self.sock.recvfrom(65536)
        except socket.timeout:
            return False
        reply = self.handle(data)
        if reply is not None:
            self.sock.sendto(reply, peer)
        return True


def quaternion_is_unit(q: list[float]) -> bool:
    return abs(math.sqrt(sum(v * v for v in q)) - 1.0) < 1e-6
