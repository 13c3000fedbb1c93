"""The orchestrator: one sim, one flight controller, one recording, stepped by a clock.

A lockstep control period, as PX4 does it:
  1. the bench samples the sensors at sim time t and sends, in one write, any queued GCS
     commands, the auxiliary sensors due (DISTANCE_SENSOR, WHEEL_DISTANCE), and last
     HIL_SENSOR(time_usec=t), which triggers the FC's cycle;
  2. while the FC computes, the bench records the frames sent and the ground truth at t;
  3. the bench waits for HIL_ACTUATOR_CONTROLS(time_usec=t), applies it, and steps the
     physics by one control period.
Every frame in either direction is recorded with log_time = the sim time of its period.
"""
from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import can
from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.faults import FaultyLink, LinkFaults
from bridges.link import LinkClosedError, PeerUnreachable
from bridges.signing import SigningConfig
from bridges.can.hub import HubBus
from sim_server.actuators import PlantControls
from devices.can_nodes import ActuatorNodes, CanTimeout
from sim_server.physics import ground_truth_from_vector
from sim_server.faults import SensorFaults
from sim_server.gps import GpsModel
from sim_server.plant import Plant
from sim_server.sensors import Row
from sim_server.stand import Stand, StandConfig
from sim_server.vehicle import DEFAULT_VEHICLE, load_outputs, load_vehicle

from hil.bench.faults import Fault, FaultInjector, LinkFault
from hil.targets.base import FcTarget, FcTargetError, TargetOptions, make_target
from hil.bench.pacing import Pacing, make_pacing
from hil.record.provenance import open_run_recording
from hil.record.recorder import McapRecorder, RecordingError
from hil.gcs.telemetry import TelemetryDecoder
from hil.record.tlog import TlogWriter
from hil.gcs.vehicle import GcsPeer, make_client


BATTERY_STATUS_HZ = 10.0   # the power module's report to the FC, as a battery monitor samples
_HIL_STATE_QUATERNION = mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
SIM_STREAMS = {_HIL_STATE_QUATERNION: "HIL_STATE_QUATERNION"}  # what the FC may ask the simulator for
TF_RATE_HZ = 100.0   # /tf, foxglove.FrameTransforms: enough for a 3-D view, a quarter of the control rate
_PROTO_KEYS = {"fc_state", "setpoints", "sticks"}


def _about_y(angle_rad: float) -> tuple[float, float, float, float]:
    """w, x, y, z of a rotation about +y (the hinges of pods and wheels)."""
    return (math.cos(angle_rad / 2), 0.0, math.sin(angle_rad / 2), 0.0)


def _quat_zyx(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """w, x, y, z of yaw about z, then pitch about y, then roll about x."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2),
                              math.cos(yaw / 2), math.sin(yaw / 2))
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def _euler_zyx(q: tuple[float, ...]) -> tuple[float, float, float]:
    """Roll, pitch, yaw (Z-Y-X) of a quaternion w, x, y, z."""
    w, x, y, z = q
    return (math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)), math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
            math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


class FcLinkError(RuntimeError):
    """The flight controller stopped answering on its link; the message names link and last frame."""


@dataclass
class BenchConfig:
    out_dir: Path
    fc: str = "loopback"
    seed: int = 1
    vehicle_path: Path = DEFAULT_VEHICLE
    fc_timeout_s: float = 2.0       # wall time to wait for one FC reply before failing
    reply_window_s: float | None = None  # real time: how long a period waits for its own reply; None: the target's
    stall_timeout_s: float = 0.1    # real time: no reply for this long (wall = sim) and the FC is stalled
    connect_timeout_s: float = 30.0  # wall time for the FC's first HEARTBEAT: a loaded machine (a campaign's
                                     # workers beside two busy loops) took over 10 s to start the emulated FC
    record: bool = True
    real_can_nodes: tuple[str, ...] = ()  # CAN nodes that are real hardware: not emulated, measured
    gcs_client: str = "pymavlink"   # the plan's ground station: pymavlink or mavsdk (hil/vehicle.py)
    plan: str = ""                  # the plan's name, for the recording's metadata
    signing_key: Path | None = None  # MAVLink 2 signing on the HIL and GCS links (bridges/signing.py)
    realtime: bool = False           # ask the target for wall-clock running even if it could lockstep
    hil_link_faults: LinkFaults | None = None  # faults between the HIL link and the bench (bridges/faults.py)
    gcs_urls: tuple[str, ...] = ()   # the FC's GCS links go to these ports, not to the bench (hil serve)


@dataclass
class Timing:
    """Wall time spent per part of the control period, summed over the run.

    The endpoint's LinkStats split `send_s` and `reply_s` further into pack/write/read/parse.
    """
    cycles: int = 0
    sensors_s: float = 0.0     # sensor models
    send_s: float = 0.0        # build, pack and write the period's messages
    record_s: float = 0.0      # recorder, in the window where the FC computes
    reply_s: float = 0.0       # from the write to the reply in hand (includes record_s and parsing)
    apply_s: float = 0.0       # controls -> actuator set-points
    can_tx_s: float = 0.0      # emulated nodes: statuses encoded and sent
    can_rx_s: float = 0.0      # emulated nodes: reading and decoding the FC's CAN commands (inside reply_s)
    physics_s: float = 0.0     # mj_step x substeps
    wall_s: float = 0.0
    sim_s: float = 0.0
    cpu_s: list[float] = field(default_factory=list)  # the bench thread's CPU per period (waits cost none)


class Bench:
    def __init__(self, config: BenchConfig) -> None:
        self.config = config
        self.params = load_vehicle(config.vehicle_path)
        self.plant = Plant(self.params, config.seed)    # sim_server/plant.py: actuators, physics, power, sensors
        self.physics = self.plant.physics
        self.sensor_faults = SensorFaults(config.seed)   # sim_server/faults.py: none until injected
        self.gps = GpsModel(self.params, config.seed)     # sim_server/gps.py: HIL_GPS's fixes
        self.faults = FaultInjector(self)   # hil/fault_injector.py: every fault, one protocol
        self.signing = SigningConfig.from_key_file(config.signing_key) if config.signing_key else None
        self.target: FcTarget = make_target(config.fc, config.out_dir, TargetOptions(
            signing_key=config.signing_key, gcs_urls=config.gcs_urls, realtime=config.realtime))
        # which FC output drives which actuator: the firmware's own order, else the vehicle file's
        self.outputs = load_outputs(self.target.output_map) if self.target.output_map else self.params.outputs
        self.pacing: Pacing = make_pacing(self, self.target.pacing)  # hil/pacing.py: lockstep, real time, SITL
        self.vehicle: GcsPeer = make_client(config.gcs_client, self)
        self.timing = Timing()
        self.recorder: McapRecorder | None = None
        self.tlog: TlogWriter | None = None    # OUT/gcs.tlog: the GCS link, for tools that read tlogs
        self.faulty_link: FaultyLink | None = None
        self._faulty_gcs: FaultyLink | None = None
        self._pending: list[tuple[str, int, Any]] = []  # records kept for the next overlap window
        self._traces: list[tuple[Callable[["Bench"], Any], list]] = []
        self._next_can_stats_us = 1_000_000
        self._next_link_stats_us = 0
        self._decoder = TelemetryDecoder()
        self._tf_div = max(1, round(self.params.physics.control_rate_hz / TF_RATE_HZ))
        self._child_frames = self.physics.child_frames()
        self.endpoint: hil.MavlinkEndpoint | None = None      # HIL link
        self.gcs: hil.MavlinkEndpoint | None = None           # ground-station link, if the target has one
        self.can_nodes: ActuatorNodes | None = None           # emulated servo and wheel nodes, if on CAN
        self._can_hub: HubBus | None = None                   # the bus, when the bench serves it (loopback)
        self._gcs_queue: list[mavlink.MAVLink_message] = []
        self._gcs_raw: list[tuple[bytes, int]] = []  # frames packed by another codec (MAVSDK), relayed
        self.fc_stats: dict = {}
        self._queue: list[mavlink.MAVLink_message] = []
        self._cycle = 0                 # periods stepped: with the start, the bench's clock (time_us)
        self._period_us = round(self.physics.control_period_s * 1e6)
        if abs(self._period_us - self.physics.control_period_s * 1e6) > 1e-6:
            raise ValueError(f"{config.vehicle_path}: [physics] control period {self.physics.control_period_s} s "
                             f"is not a whole number of microseconds (HIL_SENSOR.time_usec counts them)")
        self._start_us = self.pacing.start_periods * self._period_us
        self.physics.start_clock(self._start_us * 1e-6)
        c = self.params.physics.control_rate_hz
        self._range_div = round(c / self.params.sensors.rangefinder.rate_hz)
        self._enc_div = round(c / self.params.sensors.wheel_encoders.rate_hz)
        self._gps_div = round(c / self.params.sensors.gps.rate_hz)
        self._batt_div = max(1, round(c / BATTERY_STATUS_HZ))
        self._next_heartbeat_us = 0
        self._fc_down_until_s: float | None = None  # the FC was killed; restarted at this sim time
        self._fc_booting_since: float | None = None # real time: restarted at this wall time, not heard yet
        self._boot_heard = [False, False]           # its HEARTBEAT heard on the HIL link, the GCS link
        self.dropped_while_fc_down = 0              # ground-station messages sent into the void meanwhile
        self.gcs_unheard = 0                        # GCS messages sent before a late GCS port opened (gcs_late)
        self._stand: Stand | None = None            # a take-off stand, while the robot is on one
        # streams the FC asked of the simulator (SET_MESSAGE_INTERVAL on the HIL link): id -> (interval, next) us
        self.sim_streams: dict[int, tuple[int, int]] = {}
        self.hil_link_other = 0                     # FC frames on a HIL link of its own, neither commands nor requests
        self._started = False

    # --- life cycle ----------------------------------------------------------------------
    # --- the port ground-station clients see (hil/vehicle.py BenchPort) ----------------------
    @property
    def time_s(self) -> float:
        """Sim time now, s."""
        return self.physics.time_s

    @property
    def time_us(self) -> int:
        """Sim time now, µs: the bench's clock, an integer count of whole periods, never a float
        rounded at each use (HIL_SENSOR.time_usec, log times, fault times)."""
        return self._start_us + self._cycle * self._period_us

    @property
    def period_s(self) -> float:
        """One control period, s."""
        return self.physics.control_period_s

    @property
    def has_gcs_link(self) -> bool:
        """The FC has a ground-station link of its own (else GCS traffic shares the HIL link)."""
        return self.gcs is not None

    @property
    def fc_description(self) -> str:
        return self.target.describe()

    def drain_gcs(self) -> list:
        """The FC's GCS frames readable now, without stepping (a client connecting before the
        clock starts)."""
        return self.gcs.drain() if self.gcs is not None else []

    @property
    def mcap_path(self) -> Path:
        return self.config.out_dir / "run.mcap"

    def start(self) -> "Bench":
        """Open the recording, the FC and its links. A start that fails closes what it opened:
        no FC or CAN hub process is left, and the recording is finished."""
        if self._started:
            return self
        try:
            self._open()
        except BaseException:
            self.close()
            raise
        self._started = True
        return self

    def _open(self) -> None:
        if self.config.record:
            self.recorder = open_run_recording(self.mcap_path, self.params, {
                "vehicle": str(self.params.source), "seed": str(self.config.seed), "fc": self.config.fc,
                "plan": self.config.plan, "gcs_client": self.config.gcs_client, "firmware": self.target.firmware})
            self.tlog = TlogWriter(self.config.out_dir / "gcs.tlog")
        links = self.target.open()
        # lockstep links sign with frame-counting timestamps, so a run replays byte for byte
        signing = self.signing.with_clock(not self.pacing.lockstep) if self.signing else None
        if links.hil is not None:
            self.endpoint = hil.MavlinkEndpoint(links.hil, hil.SIM_SYSTEM_ID, hil.SIM_COMPONENT_ID, tap=self._tap,
                                                signing=signing)
        self.pacing.attach()  # before any link fault: faults act on what the pacing writes
        if self.config.hil_link_faults is not None:
            self.inject(LinkFault("hil", self.config.hil_link_faults))
        if links.gcs is not None:
            self.gcs = hil.MavlinkEndpoint(links.gcs, hil.GCS_SYSTEM_ID, hil.GCS_COMPONENT_ID,
                                           tap=lambda d, data: self._tap("gcs_" + d, data), signing=signing)
        if links.can is not None:
            self.can_nodes = ActuatorNodes(self.plant, links.can, timeout_s=self.config.fc_timeout_s,
                                           real=self.config.real_can_nodes)
            self.can_nodes.bus_kwargs = links.can_join or {}
        # the bench's own hub moves only when the bench serves it; it also takes bus faults
        self._can_hub = links.can if isinstance(links.can, HubBus) else None
        if self.target.heard_on_hil():
            self._await_heartbeat()
        self.target.link_up()
        self.vehicle.connect()

    def close(self) -> None:
        """Stop the FC and finish the recording; safe to call twice and after a failure. Every
        part is closed whatever failed before it (callbacks run last-in, first-out)."""
        with contextlib.ExitStack() as stack:
            if self.tlog is not None:
                stack.callback(self.tlog.close)
            if self.recorder is not None:
                stack.callback(self._close_recording)
            stack.callback(self._close_target)
            if self.can_nodes is not None:
                stack.callback(self.can_nodes.bus.shutdown)
            stack.callback(self.pacing.close)
            stack.callback(self.vehicle.close)

    def _close_target(self) -> None:
        self.fc_stats = self.target.close()

    def _close_recording(self) -> None:
        assert self.recorder is not None
        try:
            self._flush_pending()
        except RecordingError:
            pass  # already reported by the step that met it
        finally:
            self.recorder.close()

    def __enter__(self) -> "Bench":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _await_heartbeat(self, after_restart: bool = False) -> None:
        """The FC's first HEARTBEAT on the HIL link and on the GCS link: both heard before the
        first period, so how the two arrive in wall time leaves no trace in the recording."""
        deadline = time.monotonic() + self.config.connect_timeout_s
        assert self.endpoint is not None
        heard_hil = heard_gcs = False
        # the FC joins the bench's CAN hub before it says hello: the hub answers only when served
        wait_s = 0.1 if self._can_hub is None else 0.005
        while time.monotonic() < deadline:
            if self._can_hub is not None:
                self._can_hub.pump()
            try:
                frames = self.endpoint.receive(wait_s)
                gcs_frames = self._boot_gcs_frames(frames)
            except LinkClosedError as exc:
                if after_restart and self.target.health() is None:
                    time.sleep(0.01)  # the new process has not opened its end of the pty yet
                    continue
                raise FcLinkError(f"{self.target.describe()}: link closed before the first HEARTBEAT ({exc})") from exc
            for f in frames:  # a request for a simulator stream may come with the hello (PX4's)
                self._hil_other(f)
            if self.gcs is not None:  # a shared link's GCS frames were heard just now
                self._hear(gcs_frames)
            heard_hil = heard_hil or any(f.msg.get_type() == "HEARTBEAT" for f in frames)
            # a GCS link that comes up in sim time (PX4's) is heard in the periods, not before them
            heard_gcs = heard_gcs or self.target.gcs_late or any(f.msg.get_type() == "HEARTBEAT" for f in gcs_frames)
            if heard_hil and heard_gcs:
                return
            reason = self.target.health()
            if reason:
                raise FcLinkError(f"{self.target.describe()}: {reason} before its first HEARTBEAT")
        silent = [n for n, heard in (("HIL", heard_hil), ("GCS", heard_gcs)) if not heard]
        rejected = sum(st.unsigned_rejected + st.badsig_rejected
                       for st in (ep.stats for ep in (self.endpoint, self.gcs) if ep is not None))
        why = f" ({rejected} frames rejected by signing: another key, or old timestamps?)" if rejected else ""
        raise FcLinkError(f"{self.target.describe()}: no HEARTBEAT on the {' and '.join(silent)} "
                          f"link{'s' if len(silent) > 1 else ''} within {self.config.connect_timeout_s} s{why}")

    # --- task-level actions (the world, not the FC) -------------------------------------------
    def place_at_pitch(self, pitch_rad: float) -> None:
        """Put the robot at rest on its wheels at this pitch, not held (lying flat at +-pi/2 is stable)."""
        self.physics.place_on_wheels(pitch_rad)
        self.event("place", pitch_rad=pitch_rad)

    def hold_at_pitch(self, pitch_rad: float) -> None:
        """Place the robot on its wheels at this pitch and hold it there, like a hand."""
        self._stand = None
        self.physics.place_on_wheels(pitch_rad)
        self.physics.hold(True)
        self.event("hold", pitch_rad=pitch_rad)

    def release(self) -> None:
        self._stand = None
        self.physics.hold(False)
        self.event("release")

    def carry(self, roll_rad: float, pitch_rad: float, yaw_rad: float, height_m: float, seconds: float) -> None:
        """The hand that holds the robot (`hold_at_pitch` first) carries it, stepping the bench,
        to this attitude (body FLU -> world NWU, Z-Y-X: yaw, then pitch, then roll) with its
        centre at this height, at an even pace over `seconds` of sim time: the IMU feels a
        real motion, as when a person turns a vehicle in their hands."""
        if not self.physics.held:
            raise ValueError("carry(): the robot must be held (hold_at_pitch) before it is carried")
        (x, y, z0), q0 = self.physics.hand_pose
        start = _euler_zyx(q0)
        goal = (roll_rad, pitch_rad, yaw_rad)
        self.event("carry", roll_rad=roll_rad, pitch_rad=pitch_rad, yaw_rad=yaw_rad, height_m=height_m, seconds=seconds)
        n = max(1, round(seconds / self.period_s))
        for k in range(1, n + 1):
            f = k / n
            r, p, w = (a + (b - a) * f for a, b in zip(start, goal))
            self.physics.move_hand((x, y, z0 + (height_m - z0) * f), _quat_zyx(r, p, w))
            self.step()

    def stand(self, pitch_rad: float, config: StandConfig = StandConfig()) -> None:
        """Place the robot on its wheels at this pitch on a take-off stand (sim_server/stand.py):
        held until the propellers' thrust reaches a fraction of its weight, then let go; caught
        again on the way down if the config says so. Each change is a `stand` event."""
        self.physics.place_on_wheels(pitch_rad)
        self._stand = Stand(self.physics, config)
        self._stand.engage()
        self.event("stand", phase="hold", pitch_rad=pitch_rad, weight_n=round(self._stand.weight_n, 3),
                   release_thrust_fraction=config.release_thrust_fraction, catch_within_m=config.catch_within_m,
                   catch_thrust_fraction=config.catch_thrust_fraction)

    @property
    def on_stand(self) -> bool:
        """The stand holds the robot now."""
        return self._stand is not None and self._stand.holding

    def inject(self, fault: Fault, at_s: float | None = None, for_s: float | None = None) -> Fault:
        """Inject a fault (hil/fault_injector.py: SensorFault, ActuatorFault, CanNodeFault,
        CanBusFault, FcRestart, LinkFault): now, or at `at_s` of sim time; until ended, or for
        `for_s`. Checked at once: a fault this bench cannot take is a ValueError naming it.

        While an FC restart's process is gone the bench steps on alone: no HIL frames,
        propellers unpowered, servos holding, wheel drivers stopping after their command
        watchdog; ground-station frames go nowhere. In lockstep the bench waits (wall time) for
        the new FC's HEARTBEAT; in real time the sim runs on while the new process starts. With
        signing the new FC signs from its clock at boot, past every timestamp its previous life
        used, so its first frames are accepted."""
        return self.faults.inject(fault, at_s=at_s, for_s=for_s)

    def end_fault(self, fault: Fault) -> None:
        """End an active fault now (a sensor back, the motor whole again, the link clean)."""
        self.faults.end(fault)

    @property
    def fc_up(self) -> bool:
        """False from an injected FC kill until the restarted FC has been heard."""
        return self._fc_down_until_s is None and self._fc_booting_since is None

    def _boot_gcs_frames(self, hil_frames: list) -> list:
        """The FC's GCS frames now (the HIL link's when it has no GCS link). A GCS port that
        comes up late (FcTarget.gcs_late) answers port-unreachable until it is open: not heard."""
        if self.gcs is None:
            return hil_frames
        try:
            return self.gcs.drain()
        except PeerUnreachable:
            if not self.target.gcs_late:
                raise
            return []

    def _restart_fc(self) -> None:
        try:
            self.target.restart(self.time_us)
        except (OSError, FcTargetError) as exc:
            raise FcLinkError(f"{self.target.describe()}: could not restart the FC: {exc}") from exc
        if self.pacing.lockstep:
            self._await_heartbeat(after_restart=True)
            self._fc_down_until_s = None
            self.event("fc_restarted", dropped_gcs_frames=self.dropped_while_fc_down)
        else:
            self._fc_down_until_s = None
            self._fc_booting_since = time.monotonic()
            self._boot_heard = [False, self.gcs is None]

    def _poll_boot(self) -> None:
        """Real time, while the restarted FC boots: its first HEARTBEAT on each link, without waiting."""
        assert self.endpoint is not None and self._fc_booting_since is not None
        try:
            frames = self.endpoint.drain()
        except LinkClosedError:
            frames = []  # it has not opened its end of the pty yet
        gcs_frames = self.gcs.drain() if self.gcs is not None else []
        self._hear(gcs_frames if self.gcs is not None else frames)
        for i, got in enumerate((frames, gcs_frames)):
            self._boot_heard[i] = self._boot_heard[i] or any(f.msg.get_type() == "HEARTBEAT" for f in got)
        boot_s = time.monotonic() - self._fc_booting_since
        if all(self._boot_heard):
            self._fc_booting_since = None
            self.pacing.reset_replies()
            self.event("fc_restarted", dropped_gcs_frames=self.dropped_while_fc_down, boot_wall_s=round(boot_s, 3))
            return
        reason = self.target.health()
        if reason or boot_s > self.config.connect_timeout_s:
            raise FcLinkError(f"{self.target.describe()}: restarted FC not heard within {boot_s:.1f} s (wall)"
                              + (f": {reason}" if reason else ""))

    def _fault_record(self, target: str, **fields: Any) -> None:
        """Every injected fault: on /hil/faults, and as a `fault` event (the log, the report, hil view)."""
        if self.recorder is not None and not self.recorder.closed:
            t_us = self.time_us
            self.recorder.json("faults", t_us * 1000, {"time_s": t_us * 1e-6, "target": target, **fields})
        self.event("fault", target=target, **fields)

    def event(self, kind: str, /, **fields: Any) -> None:
        """A plan or bench event: on /hil/events as JSON, and as a line on /hil/log."""
        rec = self.recorder
        if rec is None or rec.closed:
            return
        t_ns = self.time_us * 1000
        if kind == "statustext":  # the FC's STATUSTEXT is on /hil/log already, with its severity (hil/telemetry.py)
            rec.json("events", t_ns, {"time_s": t_ns * 1e-9, "event": kind, **fields})
            return
        rec.event(t_ns, kind, fields, source={"measurement": "plan", "mavsdk_log": "mavsdk"}.get(kind, "bench"),
                  level="WARNING" if kind in ("fc_lost", "fault") else "INFO")

    def queue(self, msg: mavlink.MAVLink_message) -> None:
        """Send this message to the FC at the start of the next control period, as the ground
        station (on the GCS link; on the HIL link if the target has none)."""
        (self._gcs_queue if self.gcs is not None else self._queue).append(msg)

    def queue_raw(self, data: bytes, frames: int) -> None:
        """Relay frames another client packed (MAVSDK, a routed GCS) to the FC at the next period,
        on its GCS link, or on the HIL link if it has none (a Cube's shared USB port)."""
        self._gcs_raw.append((data, frames))

    # --- stepping --------------------------------------------------------------------------
    def _tap(self, direction: str, data: bytes) -> None:
        """Endpoint tap: every byte on the FC link, stamped with the sim time of its period.

        Kept, not written: writing happens in the next window where the bench waits anyway.
        """
        if self.recorder is not None:
            key = direction if direction.startswith("gcs_") else "mavlink_" + direction
            self._pending.append((key, self.time_us * 1000, data))
            if self.tlog is not None and key.startswith("gcs_"):  # the GCS link, as a ground station logs it
                self.tlog.write(key[4:], self.time_us, data)

    def _flush_pending(self) -> None:
        rec = self.recorder
        pending, self._pending = self._pending, []
        if rec is None:
            return
        for key, t_ns, payload in pending:
            if key in _PROTO_KEYS:
                rec.proto(key, t_ns, payload)
            elif key in ("sensors", "power", "actuators"):
                rec.proto_flat(key, t_ns, payload)
            elif key == "log":
                rec.log(t_ns, *payload)
            elif key in ("can_stats", "realtime"):
                rec.json(key, t_ns, {"time_s": t_ns * 1e-9, **payload})
            else:
                rec.raw(key, t_ns, payload)
        rec.maybe_flush(self.time_us * 1000)

    def _hear(self, frames: list) -> None:
        """The FC's ground-station frames: to the plan's client, and decoded into the recording."""
        self.vehicle.on_frames(frames)
        if self.recorder is not None and frames:
            t_ns = self.time_us * 1000
            self._pending += [(k, t_ns, v) for k, v in self._decoder.from_fc([f.msg for f in frames], t_ns * 1e-9)]

    def _said(self, msgs: list | None = None, raw: bytes | None = None) -> None:
        """What the ground-station side sent this period, decoded (the sticks) into the recording."""
        if self.recorder is None:
            return
        t_ns = self.time_us * 1000
        rows = self._decoder.from_gcs(msgs, t_ns * 1e-9) if msgs else self._decoder.from_gcs_bytes(raw or b"", t_ns * 1e-9)
        self._pending += [(k, t_ns, v) for k, v in rows]

    def step(self) -> None:
        """One control period, read as dm_control's: before the step (the FC's life, sense,
        send, record), the exchange with the FC as the pacing paces it, the physics steps,
        after the step. Each part is one method below, in this order."""
        assert self._started, "Bench.start() first"
        tm, pc = self.timing, time.perf_counter
        c0, t0 = time.thread_time(), pc()
        self.pacing.begin(self.physics.time_s)
        self.faults.tick()
        fc_up = self._fc_life()
        t_us = self.time_us
        assert round(self.physics.time_s * 1e6) == t_us, f"plant time {self.physics.time_s} s != bench clock {t_us} us"
        sensed = self.plant.sense(t_us)
        s, fresh, send_range = self.sensor_faults.apply(sensed)
        t1 = pc()
        self._send(t_us, s, fresh, send_range, fc_up)
        t2 = pc()
        self._record(t_us, s)
        tm.record_s += pc() - t2
        self.pacing.period(t_us, fc_up, t2)  # the exchange with the FC as it paces it, actuators, physics
        self._after_step()
        t6 = pc()
        tm.cycles += 1
        tm.sensors_s += t1 - t0
        tm.send_s += t2 - t1
        tm.wall_s += t6 - t0
        tm.cpu_s.append(time.thread_time() - c0)
        tm.sim_s += self.physics.control_period_s

    def _fc_life(self) -> bool:
        """An injected FC kill: restart it when due, hear it boot; whether it is up now."""
        ph = self.physics
        if self._fc_down_until_s is not None and ph.time_s >= self._fc_down_until_s - 1e-9:
            self._restart_fc()
        if self._fc_booting_since is not None:
            self._poll_boot()
        for faulty in (self.faulty_link, self._faulty_gcs):
            if faulty is not None:
                faulty.now_s = ph.time_s
        return self.fc_up

    def _send(self, t_us: int, s: list[float], fresh: frozenset[str], send_range: bool, fc_up: bool) -> None:
        """Everything the FC takes into this cycle, HIL_SENSOR last: the ground station's
        queue, the CAN nodes' statuses (in the FC's socket before HIL_SENSOR is written), and
        the HIL link's frames of this period, from the sensor row `s` as faults left it."""
        tm = self.timing
        self.vehicle.on_period(t_us)
        if self.can_nodes is not None:
            tc = time.perf_counter()
            self.can_nodes.publish(t_us)
            tm.can_tx_s += time.perf_counter() - tc
        if self.signing is not None and self.pacing.lockstep:
            for ep in (self.endpoint, self.gcs):
                if ep is not None:
                    ep.sync_signing_clock(t_us)
        if not fc_up:  # nobody at the other end of the links
            self.dropped_while_fc_down += len(self._gcs_queue) + len(self._queue) + sum(n for _, n in self._gcs_raw)
            self._gcs_queue, self._queue, self._gcs_raw = [], [], []
        if self._gcs_queue:
            gcs_msgs, self._gcs_queue = self._gcs_queue, []
            assert self.gcs is not None
            try:
                self.gcs.send(gcs_msgs)  # before HIL_SENSOR: the FC takes it into this cycle
            except PeerUnreachable:
                if not self.target.gcs_late:
                    raise
                self.gcs_unheard += len(gcs_msgs)  # its GCS port is not open yet
            self._said(gcs_msgs)
        if self._gcs_raw:
            raw, self._gcs_raw = self._gcs_raw, []
            data = b"".join(d for d, _ in raw)
            (self.gcs or self.endpoint).send_raw(data, sum(n for _, n in raw))
            self._said(raw=data)
        msgs, self._queue = self._queue, []
        if msgs:
            self._said(msgs)
        if self.endpoint is None:  # the FC takes its physics another way (the pacing's)
            return
        msgs += self._period_messages(t_us, s, fresh, send_range)
        try:
            if fc_up:
                self.endpoint.send(msgs)
        except LinkClosedError as exc:
            raise self._fc_error(t_us, str(exc)) from exc

    def _period_messages(self, t_us: int, s: list[float], fresh: frozenset[str], send_range: bool) -> list:
        """The HIL link's schedule: HEARTBEAT at 1 Hz, the rangefinder, the wheel encoders, the
        GPS and the power module at their rates, and HIL_SENSOR every period, last. `s` is the plant's
        sensor row (sim_server/plant.py SENSOR_LAYOUT)."""
        cyc = self._cycle
        msgs: list = []
        if t_us >= self._next_heartbeat_us:
            self._next_heartbeat_us = t_us + 1_000_000
            msgs.append(hil.heartbeat(mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                      mavlink.MAV_STATE_ACTIVE))
        if cyc % self._range_div == 0 and send_range:
            rp = self.params.sensors.rangefinder
            rng = s[Row.RANGE]
            msgs.append(hil.distance_sensor(t_us, None if math.isnan(rng) else rng, rp.min_m, rp.max_m))
        if cyc % self._enc_div == 0:
            msgs.append(hil.wheel_distance(t_us, s[Row.WHEELS]))
        if cyc % self._gps_div == 0:  # PX4's position, home and declination; the emulated FC ignores it
            g = self.sensor_faults.apply_gps(self.gps.fix(self.plant.ground_truth()))
            if g is not None:
                msgs.append(hil.hil_gps(t_us, g.lat_deg, g.lon_deg, g.alt_m, g.vel_ned_m_s, g.eph_m, g.epv_m,
                                        g.satellites, g.fix_type))
        hsq = self.sim_streams.get(_HIL_STATE_QUATERNION)
        if hsq is not None and t_us >= hsq[1]:  # asked for by the FC: PX4 logs it as ground truth
            self.sim_streams[_HIL_STATE_QUATERNION] = (hsq[0], t_us + hsq[0])
            msgs.append(self._hil_state(t_us, s))
        if cyc % self._batt_div == 0:  # the power module: what the FC's battery monitor reads
            ps, cells = self.plant.power, self.params.battery.cells
            msgs.append(hil.battery_status(cells, ps.voltage_v, ps.current_a, ps.consumed_mah, ps.energy_wh, ps.soc))
        msgs.append(hil.hil_sensor(t_us, s[Row.ACCEL], s[Row.GYRO], s[Row.MAG], s[Row.PRESSURE],
                                   s[Row.PRESSURE_ALT], s[Row.TEMPERATURE], hil.fields_updated(fresh)))
        return msgs

    def _hil_state(self, t_us: int, s: list[float]) -> mavlink.MAVLink_hil_state_quaternion_message:
        """HIL_STATE_QUATERNION from the truth, turned from FLU/NWU into FRD/NED (docs/frames.md: a
        half turn about x each), with the accelerometer's specific force as sent."""
        gt = self.plant.ground_truth()
        w, x, y, z = gt.quat_wxyz
        p, q, r = gt.rates_rad_s
        vn, vw, vu = gt.velocity_m_s
        lat, lon, alt = self.gps.true_position(gt)
        return hil.hil_state_quaternion(t_us, (w, x, -y, -z), (p, -q, -r), lat, lon, alt, (vn, -vw, -vu),
                                        tuple(s[Row.ACCEL]), math.hypot(vn, vw, vu))

    def _hil_other(self, frame: hil.RxFrame) -> None:
        """An FC frame on the HIL link that is not its command. A request for a simulator stream
        (PX4's SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION, to the simulator or to all) is the
        bench's to answer, on this link. The rest is the ground station's when the FC shares this
        link with it (a Cube's USB port); on a HIL link of its own (PX4's simulator link, with its
        one HEARTBEAT on connect) it stays there, counted: a ground station must not see it."""
        msg = frame.msg
        if (msg.get_msgId() == mavlink.MAVLINK_MSG_ID_COMMAND_LONG
                and msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
                and msg.target_component in (0, hil.SIM_COMPONENT_ID) and msg.param1 in SIM_STREAMS):
            self._set_stream(msg)
        elif self.gcs is None:
            self._hear([frame])
        else:
            self.hil_link_other += 1

    def _set_stream(self, cmd: mavlink.MAVLink_command_long_message) -> None:
        """SET_MESSAGE_INTERVAL for a stream the simulator sends: interval in us, rounded to whole
        periods (at least one); 0 is the bench's default (every period), -1 stops it. Acked on
        the HIL link, and an event."""
        msg_id, interval = int(cmd.param1), cmd.param2
        if interval < 0:
            self.sim_streams.pop(msg_id, None)
            every = 0
        else:
            every = max(1, round(interval / self._period_us)) * self._period_us
            self.sim_streams[msg_id] = (every, self.time_us)
        self._queue.append(mavlink.MAVLink_command_ack_message(
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_ACCEPTED, 0, 0,
            cmd.get_srcSystem(), cmd.get_srcComponent()))
        self.event("sim_stream", message=SIM_STREAMS[msg_id], asked_interval_us=interval, interval_us=every)

    def _record(self, t_us: int, sent: list[float]) -> None:
        """While the FC computes its cycle: what is pending (frames sent and received, last
        period's actuators), the sensors as sent, and the ground truth they saw."""
        rec = self.recorder
        if rec is None:
            return
        t_ns = t_us * 1000
        self._pending.append(("sensors", t_ns, sent))
        self._flush_pending()
        gt_flat = self.plant.ground_truth_vector()
        rec.proto_flat("ground_truth", t_ns, gt_flat)
        if self._cycle % self._tf_div == 0:
            rec.frame_transforms(t_ns, self._transforms(ground_truth_from_vector(gt_flat)))
        if t_us >= self._next_link_stats_us:
            self._next_link_stats_us = t_us + 1_000_000
            rec.json("link_stats", t_ns, {"time_s": t_ns * 1e-9, **self._link_stats()})

    def _hear_gcs(self, fc_up: bool) -> None:
        """The FC's GCS traffic of this cycle, which it sent before its reply."""
        if self.gcs is not None and fc_up:
            self._hear(self._boot_gcs_frames([]))

    def _exchange(self, t_us: int, fc_up: bool, hil_controls: list[float]) -> PlantControls:
        """After the FC's HIL reply: its GCS traffic of this cycle, and the servo and wheel
        commands, which come from the CAN bus when there is one, not from HIL."""
        self._hear_gcs(fc_up)
        nodes = self.can_nodes
        if nodes is None:
            return self.outputs.plant_controls(hil_controls)
        tc = time.perf_counter()
        try:
            nodes.take_commands(t_us, block=self.pacing.lockstep and fc_up)
        except (CanTimeout, OSError, can.CanError) as exc:
            raise self._fc_error(t_us, str(exc)) from exc
        self.timing.can_rx_s += time.perf_counter() - tc
        tilt_range = self.params.servo.range_rad
        measured = (nodes.measured_tilt_rad.get(0), nodes.measured_tilt_rad.get(1))
        controls = PlantControls(  # thrust from HIL; the servos and wheels from their CAN nodes
            throttle=self.outputs.plant_controls(hil_controls).throttle,
            # a real servo's measured angle replaces the modelled servo's command
            tilt_units=(nodes.tilt_units[0] if measured[0] is None else measured[0] / tilt_range,
                        nodes.tilt_units[1] if measured[1] is None else measured[1] / tilt_range),
            wheel_duty=(nodes.wheel_duty[0], nodes.wheel_duty[1]))
        t_ns = t_us * 1000
        if self.recorder is not None:
            self._pending += [("can_rx", t_ns, f) for f in nodes.frames_rx]
            self._pending += [("can_tx", t_ns, f) for f in nodes.frames_tx]
        nodes.frames_rx.clear()
        nodes.frames_tx.clear()
        if t_us >= self._next_can_stats_us and self.recorder is not None:
            self._next_can_stats_us = t_us + 1_000_000
            self._pending.append(("can_stats", t_ns, nodes.stats(1.0, self.params.can.bitrate)))
        return controls

    def _apply(self, t_us: int, controls: PlantControls, hil_controls: list[float]) -> None:
        """Controls -> actuator set-points: a sagging pack gives less thrust; actuator faults."""
        cmd = self.plant.actuate(controls)
        if self.recorder is not None:  # ACTUATORS_LAYOUT
            self._pending.append(("actuators", t_us * 1000, [t_us * 1e-6, *cmd, *hil_controls[:6]]))

    def _physics_step(self, t_us: int) -> None:
        """One control period of physics (substeps in one call), then the power model over it."""
        power_row = self.plant.step(t_us * 1e-6)
        if self.recorder is not None:
            self._pending.append(("power", t_us * 1000, power_row))

    def _after_step(self) -> None:
        self._cycle += 1
        if self._stand is not None:
            changed = self._stand.tick(self.plant.ground_truth())
            if changed is not None:
                self.event("stand", **changed)
        for fn, out in self._traces:
            out.append((self.physics.time_s, fn(self)))

    def _link_stats(self) -> dict:
        out = {}
        for name, ep in (("hil", self.endpoint), ("gcs", self.gcs)):
            if ep is not None:
                st = ep.stats
                out[name] = {"frames_tx": st.frames_tx, "frames_rx": st.frames_rx, "bytes_tx": st.bytes_tx,
                             "bytes_rx": st.bytes_rx, "bad_frames": st.bad_frames,
                             "unsigned_rejected": st.unsigned_rejected, "badsig_rejected": st.badsig_rejected}
        return out

    def _transforms(self, gt: Any) -> list[tuple[str, str, tuple, tuple]]:
        """world -> base_link (the chassis), base_link -> each pod and wheel (their hinge angles)."""
        out = [("world", "base_link", tuple(gt.position_m), tuple(gt.quat_wxyz))]
        for name, angle in ((n, a) for n, a in zip(("tilt_left", "tilt_right"), gt.tilt_rad)):
            out.append(("base_link", name, self._child_frames[name], _about_y(angle)))
        for name, angle in zip(("wheel_left", "wheel_right"), gt.wheel_angle_rad):
            out.append(("base_link", name, self._child_frames[name], _about_y(angle)))
        return out

    def _fc_error(self, t_us: int, why: str) -> FcLinkError:
        health = self.target.health()
        detail = f"; {health}" if health and health not in why else ""
        self.event("fc_lost", reason=why)
        if self.endpoint is None:
            return FcLinkError(f"flight controller {self.target.describe()}: waiting for its commands of the "
                               f"period at time_usec={t_us}: {why}{detail}")
        return FcLinkError(
            f"flight controller link {self.endpoint.link.url} ({self.target.describe()}): waiting for "
            f"HIL_ACTUATOR_CONTROLS time_usec={t_us}: {why}{detail}; last frame received: "
            f"{self.endpoint.stats.last_rx}")

    # --- running -----------------------------------------------------------------------------
    def run_for(self, duration_s: float, probe: Callable[["Bench"], Any] | None = None) -> list[tuple[float, Any]]:
        """Step for duration_s of sim time; with a probe, return [(t, probe(bench))] per period."""
        end = self.physics.time_s + duration_s - 1e-9
        out: list[tuple[float, Any]] = []
        while self.physics.time_s < end:
            self.step()
            if probe is not None:
                out.append((self.physics.time_s, probe(self)))
        return out

    @contextlib.contextmanager
    def trace(self, fn: Callable[["Bench"], Any]) -> Iterator[list[tuple[float, Any]]]:
        """[(t, fn(bench))] after every period stepped inside the with-block, whoever steps."""
        entry: tuple[Callable[["Bench"], Any], list] = (fn, [])
        self._traces.append(entry)
        try:
            yield entry[1]
        finally:
            self._traces.remove(entry)

    def run_until(self, predicate: Callable[[], bool], timeout_s: float, what: str) -> float:
        """Step until predicate() holds; return the sim time it took. Raise TimeoutError in sim time."""
        t0 = self.physics.time_s
        while not predicate():
            if self.physics.time_s - t0 > timeout_s:
                raise TimeoutError(f"{what}: not reached within {timeout_s} s of sim time")
            self.step()
        return self.physics.time_s - t0

    def wait_and_maintain(self, value: Callable[[], float], target: float, tolerance: float,
                          minimum_duration_s: float, timeout_s: float, what: str) -> float:
        """Step until |value() - target| <= tolerance has held for minimum_duration_s of sim time
        (ArduPilot autotest's wait_and_maintain). Returns the sim time at which the band was
        entered for good, from the call. Raises TimeoutError with the last value."""
        t0 = self.physics.time_s
        entered: float | None = None
        while True:
            v = value()
            now = self.physics.time_s
            if abs(v - target) <= tolerance:
                if entered is None:
                    entered = now
                if now - entered >= minimum_duration_s:
                    return entered - t0
            else:
                entered = None
            if now - t0 > timeout_s:
                raise TimeoutError(f"{what}: {v:.4g} not held within {target:.4g} +- {tolerance:.4g} for "
                                   f"{minimum_duration_s} s within {timeout_s} s of sim time")
            self.step()

    def reset_timing(self) -> None:
        """Zero the wall-time counters of the bench and its endpoint (benchmarks)."""
        self.timing = Timing()
        if self.endpoint is not None:
            st = self.endpoint.stats
            st.pack_s = st.write_s = st.read_s = st.parse_s = 0.0

    @property
    def real_time_factor(self) -> float:
        return self.timing.sim_s / self.timing.wall_s if self.timing.wall_s > 0 else math.nan
