"""The bench: the facade plans use. It builds the period's parts (hil/bench/parts.py) for one
sim, one flight controller and one recording, steps them a period at a time (hil/bench/period.py),
and offers what a plan does with the world: place, hold, release, carry, stand, inject, run.
"""
from __future__ import annotations

import contextlib
from typing import Any, Callable, Iterator

from pymavlink.dialects.v20 import common as mavlink

from bridges.signing import SigningConfig
from sim_server.faults import SensorFaults
from sim_server.gps import GpsModel
from sim_server.plant import Plant
from sim_server.stand import StandConfig
from sim_server.vehicle import load_outputs, load_vehicle, with_control_rate

from devices.sensor_source import SensorSource

from hil.bench.can_side import CanSide
from hil.bench.config import BenchConfig, Clock, Timing
from hil.bench.errors import FcLinkError
from hil.bench.faults import Fault, FaultInjector, LinkFault
from hil.bench.fc_link import FcLink
from hil.bench.gcs_side import GcsSide
from hil.bench.hand import Hand
from hil.bench.life import FcLife
from hil.bench.pacing import FreeRunLockstepPacing, LockstepPacing, Pacing, SitlJsonPacing
from hil.bench.parts import Parts
from hil.bench.period import Period
from hil.bench.realtime import FreeStartRealtimePacing, RealtimePacing
from hil.bench.schedule import HilSchedule
from hil.bench.streaming import StreamingRealtimePacing
from hil.bench.tap import RecordingTap
from hil.gcs.clients import make_client
from hil.gcs.vehicle import GcsPeer
from hil.targets.base import TargetOptions
from hil.targets.registry import make_target

__all__ = ["Bench", "BenchConfig", "FcLinkError", "Port", "PACINGS"]

# the pacing each target asks for by name (FcTarget.pacing)
PACINGS: dict[str, type[Pacing]] = {"lockstep": LockstepPacing, "lockstep-free-start": FreeRunLockstepPacing,
                                    "realtime": RealtimePacing, "realtime-free-start": FreeStartRealtimePacing,
                                    "realtime-stream": StreamingRealtimePacing, "sitl-json": SitlJsonPacing}


class Bench:
    def __init__(self, config: BenchConfig) -> None:
        self.config = config
        self.target = make_target(config.fc, config.out_dir, TargetOptions(
            signing_key=config.signing_key, gcs_urls=config.gcs_urls, realtime=config.realtime))
        params = load_vehicle(config.vehicle_path)
        if self.target.control_rate_hz is not None:  # the firmware's HIL rate (PX4 HITL's), not the file's
            params = with_control_rate(params, self.target.control_rate_hz)
        self.params = params
        self.plant = plant = Plant(params, config.seed)
        self.physics = plant.physics
        self.period_s = self.physics.control_period_s   # one control period, s
        self.mcap_path = config.out_dir / "run.mcap"
        self.sensor_faults = SensorFaults(config.seed)
        self.signing = SigningConfig.from_key_file(config.signing_key) if config.signing_key else None
        # which FC output drives which actuator: the firmware's own order, else the vehicle file's
        self.outputs = load_outputs(self.target.output_map) if self.target.output_map else params.outputs
        self.timing = Timing()
        pacing_cls = PACINGS[self.target.pacing]
        self.clock = Clock(self.period_s, pacing_cls.start_periods, str(config.vehicle_path))
        self.physics.start_clock(self.clock.start_us * 1e-6)
        self.tap = RecordingTap(self.clock, self.physics, params.physics.control_rate_hz)
        gps = GpsModel(params, config.seed)
        self.schedule = HilSchedule(params, plant, gps, self.sensor_faults, self.clock.period_us)
        self.fc = FcLink(self.target, config, self.clock, self.tap, self.schedule, self.signing)
        self.gcs = GcsSide(self.fc, self.tap)
        self.fc.hear_shared = self.gcs.hear
        self.can = CanSide(plant, params, self.outputs, config, self.fc, self.tap, self.timing,
                           SensorSource(plant, self.sensor_faults, gps))
        self.pacing: Pacing = pacing_cls(self.fc, self.tap, config, self.period_s)
        self.life = FcLife(self.fc, self.gcs, self.can, self.pacing, self.tap, config)
        self.hand = Hand(plant, self.tap)
        self.parts = Parts(config, params, self.clock, self.timing, plant, self.sensor_faults, self.outputs,
                           self.target, self.signing, self.tap, self.schedule, self.fc, self.gcs, self.can,
                           self.pacing, self.life, self.hand)
        self.faults = FaultInjector(self.parts)   # every fault, one protocol (hil/bench/faults.py)
        self.period = Period(self.parts, self.faults)
        self.port = Port(self)
        self.vehicle: GcsPeer = make_client(config.gcs_client, self.port)
        self.gcs.client = self.vehicle
        self.fc_stats: dict = {}
        self._traces: list[tuple[Callable[["Bench"], Any], list]] = []
        self._started = False

    # --- life cycle ----------------------------------------------------------------------
    def start(self) -> "Bench":
        """Open the recording, the FC and its links. A start that fails closes what it opened:
        no FC or CAN hub process is left, and the recording is finished."""
        if self._started:
            return self
        try:
            c = self.config
            self.parts.open({"vehicle": str(self.params.source), "seed": str(c.seed), "fc": c.fc, "plan": c.plan,
                             "gcs_client": c.gcs_client, "firmware": self.target.firmware})
            if c.hil_link_faults is not None:
                self.inject(LinkFault("hil", c.hil_link_faults))
            self.parts.connect()
        except BaseException:
            self.close()
            raise
        self._started = True
        return self

    def close(self) -> None:
        """Stop the FC and finish the recording; safe to call twice and after a failure."""
        try:
            self.parts.close()
        finally:
            self.fc_stats = self.parts.fc_stats

    def __enter__(self) -> "Bench":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the clock and running ---------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Sim time now, s (the clock in µs: `bench.clock.now_us`)."""
        return self.physics.time_s

    def step(self) -> None:
        """One control period (hil/bench/period.py), then the traces asked for."""
        assert self._started, "Bench.start() first"
        self.period.step()
        for fn, out in self._traces:
            out.append((self.physics.time_s, fn(self)))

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

    # --- the world, not the FC (hil/bench/hand.py) ---------------------------------------------
    def place_at_pitch(self, pitch_rad: float) -> None:
        """Put the robot at rest on its wheels at this pitch, not held (lying flat at +-pi/2 is stable)."""
        self.hand.place(pitch_rad)

    def hold_at_pitch(self, pitch_rad: float) -> None:
        """Place the robot on its wheels at this pitch and hold it there, like a hand."""
        self.hand.hold(pitch_rad)

    def release(self) -> None:
        self.hand.release()

    def carry(self, roll_rad: float, pitch_rad: float, yaw_rad: float, height_m: float, seconds: float) -> None:
        """The hand that holds the robot (`hold_at_pitch` first) carries it, stepping the bench,
        to this attitude (body FLU -> world NWU, Z-Y-X: yaw, then pitch, then roll) with its
        centre at this height, at an even pace over `seconds` of sim time: the IMU feels a
        real motion, as when a person turns a vehicle in their hands."""
        periods = max(1, round(seconds / self.period_s))
        path = self.hand.carry_path(roll_rad, pitch_rad, yaw_rad, height_m, periods)
        first = next(path)  # checks that the robot is held, before the event
        self.event("carry", roll_rad=roll_rad, pitch_rad=pitch_rad, yaw_rad=yaw_rad, height_m=height_m, seconds=seconds)
        for pose in (first, *path):
            self.physics.move_hand(*pose)
            self.step()

    def stand(self, pitch_rad: float, config: StandConfig = StandConfig()) -> None:
        """Place the robot on its wheels at this pitch on a take-off stand (sim_server/stand.py):
        held until the propellers' thrust reaches a fraction of its weight, then let go; caught
        again on the way down if the config says so. Each change is a `stand` event."""
        self.hand.stand(pitch_rad, config)

    @property
    def on_stand(self) -> bool:
        """The stand holds the robot now."""
        return self.hand.on_stand

    # --- faults and events -----------------------------------------------------------------------
    def inject(self, fault: Fault, at_s: float | None = None, for_s: float | None = None) -> Fault:
        """Inject a fault (hil/bench/faults.py: SensorFault, ActuatorFault, CanNodeFault,
        CanBusFault, FcRestart, LinkFault): now, or at `at_s` of sim time; until ended, or for
        `for_s`. Checked at once: a fault this bench cannot take is a ValueError naming it.
        What the bench does while a restarted FC is down: hil/bench/life.py."""
        return self.faults.inject(fault, at_s=at_s, for_s=for_s)

    def end_fault(self, fault: Fault) -> None:
        """End an active fault now (a sensor back, the motor whole again, the link clean)."""
        self.faults.end(fault)

    def event(self, kind: str, /, **fields: Any) -> None:
        """A plan or bench event: on /hil/events as JSON, and as a line on /hil/log."""
        self.tap.event(kind, **fields)


class Port:
    """The bench as a ground-station client sees it (hil.gcs.vehicle.BenchPort)."""

    def __init__(self, bench: Bench) -> None:
        self._bench = bench

    @property
    def time_s(self) -> float:
        return self._bench.time_s

    @property
    def period_s(self) -> float:
        return self._bench.period_s

    @property
    def has_gcs_link(self) -> bool:
        """The FC has a ground-station link of its own (else GCS traffic shares the HIL link)."""
        return self._bench.gcs.endpoint is not None

    @property
    def fc_description(self) -> str:
        return self._bench.target.describe()

    def drain_gcs(self) -> list:
        return self._bench.gcs.drain()

    def queue(self, msg: mavlink.MAVLink_message) -> None:
        self._bench.gcs.queue(msg)

    def queue_raw(self, data: bytes, frames: int) -> None:
        self._bench.gcs.queue_raw(data, frames)

    def run_for(self, duration_s: float, probe: Callable[[Any], Any] | None = None) -> list:
        return self._bench.run_for(duration_s, probe)

    def run_until(self, predicate: Callable[[], bool], timeout_s: float, what: str) -> float:
        return self._bench.run_until(predicate, timeout_s, what)

    def event(self, kind: str, /, **fields: Any) -> None:
        self._bench.event(kind, **fields)
