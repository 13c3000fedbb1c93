"""ArduPilot's JSON SITL backend, served by the DoubleBee physics (libraries/SITL/SIM_JSON.cpp).

The SITL sends a binary servo packet to UDP 9002, little-endian `<HHI16H`: magic 18458,
frame_rate (Hz), frame_count, pwm[16] (magic 29569 with pwm[32]). For each new frame the
server steps the physics by 1/frame_rate and answers the sender with one JSON object per
line, framed by "\n" before and after as the JSON readme asks (SITL drops a first reply that
lacks the leading one): timestamp (s), imu.gyro (rad/s, body FRD), imu.accel_body (m/s^2, FRD
specific force), position and velocity (NED, m and m/s), quaternion (FRD -> NED, w x y z), rng_1
(m) and battery (voltage V and current A, from the power model). A repeated frame_count is a
duplicate: answered again, not stepped. A gap counts lost frames. A frame_count that goes
backwards means the SITL restarted: the physics resets, and the timestamp going back to 0 tells
ArduPilot so.

Until its outputs are ready (about 3 s after boot and after each reboot) SITL sends 1000 us on
every channel. Those frames are placeholders, not commands: the actuators are not driven by them
(a 1000 us tilt would be -1, full throw, and a wheel -1, full reverse).

The servos slew over physics time (sim_server/plant.py), so 1200 Hz frames move them as fast as
400 Hz ones. An optional stand (sim_server/stand.py) holds the robot until the propellers lift it.
Every packet and reply, the ground truth, the actuators and the power are recorded when given a
recorder (`hil serve --fc sitl-json --out DIR`).
Hand-written framing: the packet is a fixed struct and the reply plain JSON, as the spec says.
"""
from __future__ import annotations

import math
import socket
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from sim_server.actuators import OutputMap, PlantControls
import hil_core

from sim_server.physics import GROUND_TRUTH_LAYOUT, GroundTruth, ground_truth_from_vector
from sim_server.plant import SENSOR_LAYOUT, Plant
from sim_server.stand import Stand, StandConfig

from hil.record.recorder import McapRecorder
from hil.targets.base import FcLinks, FcTarget, FcTargetError, TargetOptions

MAGIC_16, MAGIC_32 = 18458, 29569
_PKT_16 = struct.Struct("<HHI16H")
_PKT_32 = struct.Struct("<HHI32H")
DEFAULT_SERVO_MAP = Path(__file__).resolve().parents[2] / "fixtures" / "sitl" / "servo_map.toml"
PLACEHOLDER_US = 1000  # what SITL sends on every channel until its outputs are ready


def is_placeholder(pwm: tuple[int, ...]) -> bool:
    """SITL's frame before its outputs exist: 1000 us on every channel."""
    return all(us == PLACEHOLDER_US for us in pwm)


@dataclass
class SitlStats:
    frames: int = 0
    placeholders: int = 0   # frames before SITL's outputs were ready: not applied
    handle_s: float = 0.0   # wall time spent handling packets (the bench's own share of a frame)
    duplicates: int = 0
    lost: int = 0
    resets: int = 0
    bad_packets: int = 0
    last_bad: list[str] = field(default_factory=list)


class SitlRateError(ValueError):
    """SITL's frames do not divide the bench's control period."""


class SitlJsonServer:
    """The physics side of the JSON backend, one packet at a time.

    Standalone (`hil serve --fc sitl-json`) it owns the world: it places the robot, resets it
    when SITL restarts, and records the ground truth of every frame. Inside a bench
    (`--fc ardupilot-sitl`, hil/bench/pacing.py SitlJsonPacing) the bench owns the world and its
    clock: `bench_rate_hz` is its control rate, which SITL's frame rate must be a whole
    multiple of, and a SITL restart is an event, not a reset of the world."""

    def __init__(self, plant: Plant, servo_map: OutputMap, host: str = "127.0.0.1", port: int = 9002,
                 initial_pitch_rad: float = 0.0, stand: StandConfig | None = None,
                 recorder: McapRecorder | None = None, sock: socket.socket | None = None,
                 bench_rate_hz: float | None = None,
                 can_controls: Callable[[int, PlantControls], PlantControls] | None = None) -> None:
        self.plant, self.physics, self.servo_map = plant, plant.physics, servo_map
        if sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind((host, port))
        self.sock = sock
        self.port = self.sock.getsockname()[1]
        self.stats = SitlStats()
        self.initial_pitch_rad = initial_pitch_rad
        self.stand_config = stand
        self.stand: Stand | None = None
        self.recorder = recorder
        self.bench_rate_hz = bench_rate_hz
        # the firmware drives some actuators over CAN (`can=dronecan`): per frame, the CAN side
        # says what is applied; the servo packet's values are recorded either way
        self.can_controls = can_controls
        self.peer: tuple[str, int] | None = None  # where SITL sends from: replies go there
        self._last_frame: int | None = None
        self._last_reply = b""
        self._step_remainder = 0.0
        self._driven = False  # a frame with real outputs has come since the last (re)start
        offsets = lambda layout: {name: sum(n for _, n in layout[:i]) for i, (name, _) in enumerate(layout)}
        # the reply is built natively (native/src/sitl.rs): SITL asks for one every physics step
        self._reply = hil_core.SitlReply(offsets(SENSOR_LAYOUT), offsets(GROUND_TRUTH_LAYOUT),
                                         plant.params.sensors.rangefinder.max_m + 1.0)
        if bench_rate_hz is None:
            self._place()

    def _place(self) -> None:
        self.physics.place_on_wheels(self.initial_pitch_rad)
        if self.stand_config is not None:
            self.stand = Stand(self.physics, self.stand_config)
            self.stand.engage()
            self._event("stand", phase="hold", pitch_rad=self.initial_pitch_rad,
                        weight_n=round(self.stand.weight_n, 3))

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
        if self.bench_rate_hz is not None and (frame_rate % self.bench_rate_hz or frame_rate < self.bench_rate_hz):
            raise SitlRateError(
                f"ArduPilot SITL sends {frame_rate} frames/s, not a whole multiple of the bench's "
                f"{self.bench_rate_hz:g} Hz control period: set SIM_RATE_HZ to "
                f"{3 * self.bench_rate_hz:g} (fixtures/ardupilot/doublebee_bicopter.parm)")
        if self._last_frame is not None:
            if frame_count == self._last_frame:
                st.duplicates += 1
                return self._last_reply
            if frame_count < self._last_frame:  # the SITL restarted
                st.resets += 1
                self._driven = False
                self._event("sitl_restart", frame_count=frame_count)
                if self.bench_rate_hz is None:  # standalone: so does the world, on a fresh pack
                    self.plant.reset()
                    self._step_remainder = 0.0
                    self._place()
            elif frame_count > self._last_frame + 1:
                st.lost += frame_count - self._last_frame - 1
        self._last_frame = frame_count
        st.frames += 1
        t_ns = round(self.physics.time_s * 1e9)
        if self.recorder is not None:
            self.recorder.raw("sitl_rx", t_ns, data)
        if is_placeholder(tuple(pwm)):
            st.placeholders += 1
            controls = PlantControls()  # not driven: no thrust, servos centred, wheels stopped
        else:
            if not self._driven:
                self._driven = True
                self._event("sitl_outputs_ready", frame_count=frame_count)
            controls = self.servo_map.plant_controls(tuple(pwm))
        if self.can_controls is not None:
            controls = self.can_controls(t_ns // 1000, controls)
        cmd = self.plant.actuate(controls)
        power = self._advance(1.0 / max(1, frame_rate))
        gt = self.plant.ground_truth_vector()
        if self.stand is not None:
            self._tick_stand(ground_truth_from_vector(gt))
        self._last_reply = self._state_json(gt)
        if self.recorder is not None:  # the frame's commands and power at its start, the state it replies at its end
            rec, now_ns = self.recorder, round(self.physics.time_s * 1e9)
            rec.proto_flat("actuators", t_ns, [t_ns * 1e-9, *cmd, *controls.throttle, *controls.tilt_units,
                                               *controls.wheel_duty])
            rec.proto_flat("power", t_ns, power)
            if self.bench_rate_hz is None:  # a bench records the truth once a period itself
                rec.proto_flat("ground_truth", now_ns, gt)
            rec.raw("sitl_tx", now_ns, self._last_reply)
            rec.maybe_flush(now_ns)
        return self._last_reply

    def _advance(self, dt_s: float) -> list[float]:
        """Physics steps for one SITL frame, then the power model over it; fractions of a step
        carry over, so time never drifts. Returns the power row."""
        h = self.physics.model.opt.timestep
        self._step_remainder += dt_s
        n = int(self._step_remainder / h + 1e-9)
        self._step_remainder -= n * h
        return self.plant.advance(n, dt_s, self.physics.time_s)

    def _tick_stand(self, gt: GroundTruth) -> None:
        assert self.stand is not None
        changed = self.stand.tick(gt)
        if changed is not None:
            self._event("stand", **changed)

    def _event(self, kind: str, **fields: object) -> None:
        if self.recorder is not None:
            self.recorder.event(round(self.physics.time_s * 1e9), kind, dict(fields), source="sitl-json")

    def _state_json(self, gt: list[float]) -> bytes:
        """The reply: timestamp, imu (gyro, accel_body: body FRD, as the sensor models give
        them), position, velocity (NED), quaternion (FRD -> NED), rng_1 (max + 1 m when the
        laser sees no floor) and battery (V, A) of the state `gt` after the step."""
        row = self.plant.sense(round(self.physics.time_s * 1e6))
        return self._reply.encode(row, gt, self.plant.voltage_v, self.plant.battery.current_a)

    def serve_once(self, timeout_s: float | None = 1.0) -> bool:
        """Receive one packet and answer it; False on timeout."""
        self.sock.settimeout(timeout_s)
        try:
            data, peer = self.sock.recvfrom(65536)
        except socket.timeout:
            return False
        self.peer = peer
        t0 = time.perf_counter()
        reply = self.handle(data)
        self.stats.handle_s += time.perf_counter() - t0
        if reply is not None:
            self.sock.sendto(reply, peer)
        return True


def quaternion_is_unit(q: list[float]) -> bool:
    return abs(math.sqrt(sum(v * v for v in q)) - 1.0) < 1e-6


class SitlJsonFc(FcTarget):
    """ArduPilot SITL over its JSON backend (`sitl-json:HOST[:PORT]`, this module).

    SITL, started by someone else, is the FC and paces the physics itself, one step per servo
    frame: it is served by `hil serve --fc sitl-json`. For plans, the bench starts SITL itself
    (`--fc ardupilot-sitl`, hil/targets/ardupilot.py)."""

    lockstep = False

    def __init__(self, args: str, workdir: Path, options: TargetOptions = TargetOptions()) -> None:
        self.args = args

    def open(self) -> FcLinks:
        raise FcTargetError(
            f"--fc sitl-json:{self.args}: a SITL someone else started is served by `hil serve --fc sitl-json`; "
            f"for plans the bench starts ArduPilot SITL itself: --fc ardupilot-sitl (docs/sitl.md)")

    def health(self) -> str | None:
        return None

    def close(self) -> dict:
        return {}

    def describe(self) -> str:
        return f"ArduPilot SITL over JSON ({self.args or '127.0.0.1'})"

