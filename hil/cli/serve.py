"""`hil serve`: the sim and a flight controller in real time until Ctrl-C, for people and scripts.

Like PX4 SITL, the vehicle's ground-station link sends to 127.0.0.1:14550 (QGroundControl,
MAVProxy) and a second, API link to 127.0.0.1:14540, where MAVSDK listens by default
(`udpin://127.0.0.1:14540`). What reaches those ports depends on the target:
- loopback: the emulated FC sends its GCS traffic there itself, in real time, no lockstep;
- a serial FC (a Cube on USB): the bench shares the port with the HIL traffic, so it routes
  every non-HIL frame between the port and the two UDP links, as mavlink-router would;
- sitl-json: ArduPilot SITL is the FC and drives the physics over UDP 9002; its MAVLink ports
  are its own (sim_vehicle.py starts MAVProxy with `--out 127.0.0.1:14550`);
- px4-sitl: PX4 sends to 14550 and 14540 itself from its own ports (18570, 14580) and answers
  whoever it hears. The router stays silent, having heard nothing of PX4 (which talks to the
  ground station, not to the bench), so a ground station sees the vehicle once.
The run is recorded; Ctrl-C closes the recording cleanly.
"""
from __future__ import annotations

import contextlib
import math
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Callable, Iterator


from sim_server.plant import Plant
from sim_server.stand import StandConfig
from sim_server.vehicle import DEFAULT_VEHICLE, load_outputs, load_vehicle

from hil.bench.bench import Bench, BenchConfig
from hil.inspect.live import attach
from hil.record.provenance import open_run_recording
from hil.targets.registry import check_target_spec
from hil.targets.sitl_json import DEFAULT_SERVO_MAP, SitlJsonServer
from hil.gcs.router import GcsRouter

@dataclass
class ServeConfig:
    fc: str = "loopback"
    out_dir: Path = Path("runs/serve")
    gcs_url: str = "udpout:127.0.0.1:14550"
    api_url: str = "udpout:127.0.0.1:14540"
    seed: int = 1
    vehicle_path: Path | None = None
    pitch_deg: float | None = None  # None: the firmware's start (start_pose)
    seconds: float = math.inf    # stop after this much sim time (tests); Ctrl-C otherwise
    signing_key: Path | None = None
    servo_map: Path | None = None  # sitl-json: SITL output -> actuator (fixtures/sitl/servo_map.toml)
    stand: StandConfig | None = None  # start on a take-off stand (sim_server/stand.py)
    view: str | None = None      # a live Rerun view (hil/inspect/live.py: spawn, grpc:URL, serve:[HOST:]PORT)


class _Stop(Exception):
    pass


@contextlib.contextmanager
def _until_stopped() -> Iterator[None]:
    """Ctrl-C or SIGTERM ends the block quietly; the old SIGTERM handler comes back after it."""
    def on_sigterm(signum: int, frame: FrameType | None) -> None:
        raise _Stop()

    old = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        yield
    except (KeyboardInterrupt, _Stop):
        pass
    finally:
        signal.signal(signal.SIGTERM, old)


def serve(cfg: ServeConfig, say: Callable[[str], None] = print) -> int:
    """Run until Ctrl-C or SIGTERM (or cfg.seconds of sim time); return the exit code."""
    if cfg.fc.partition(":")[0] == "sitl-json":
        return serve_sitl_json(cfg, say)
    kw = {"vehicle_path": cfg.vehicle_path} if cfg.vehicle_path else {}
    # a target that can point its own GCS links somewhere (loopback) sends to the ports itself;
    # for the others (a serial FC) the bench routes the shared port's GCS frames
    own = getattr(check_target_spec(cfg.fc), "own_gcs_links", False)
    bench = Bench(BenchConfig(out_dir=cfg.out_dir, fc=cfg.fc, seed=cfg.seed, signing_key=cfg.signing_key,
                              realtime=True, gcs_client="pymavlink" if own else "router", stall_timeout_s=1.0,
                              gcs_urls=(cfg.gcs_url, cfg.api_url) if own else (), view=cfg.view, **kw))
    if isinstance(bench.vehicle, GcsRouter):
        bench.vehicle.open([cfg.gcs_url, cfg.api_url])

    wall0 = time.monotonic()
    try:
        with _until_stopped():
            bench.start()
            pitch_deg, stand = start_pose(cfg, bench.target.firmware)
            if stand is not None:
                bench.stand(math.radians(pitch_deg), stand)
            else:
                bench.place_at_pitch(math.radians(pitch_deg))
            say(f"hil serve: {bench.target.describe()}, real time, "
                f"{bench.params.physics.control_rate_hz:g} Hz sensors")
            say(f"  ground station (QGroundControl, MAVProxy): {cfg.gcs_url}  -> mavproxy.py --master "
                f"{_listen_url(cfg.gcs_url, 'udpin:')}")
            say(f"  API (MAVSDK): {cfg.api_url}  -> add_any_connection(\"{_listen_url(cfg.api_url, 'udpin://')}\")")
            say(f"  recording: {bench.mcap_path}   (Ctrl-C to stop)")
            while bench.physics.time_s < cfg.seconds:
                bench.step()
    finally:
        bench.close()
    say(f"hil serve: stopped after {bench.physics.time_s:.1f} s sim ({time.monotonic() - wall0:.1f} s wall); "
        f"{bench.pacing.summary()}; recording closed: {bench.mcap_path}")
    return 0


def start_pose(cfg: ServeConfig, firmware: str) -> tuple[float, StandConfig | None]:
    """Where the robot starts: DoubleBee's firmware lying on its back (stable; it stands up in
    DECOUPLED, as in the paper), another firmware's (PX4 refuses to arm lying down: "Attitude
    failure (roll)") upright on the take-off stand; --pitch-deg and --stand say otherwise."""
    if firmware == "doublebee":
        return (-90.0 if cfg.pitch_deg is None else cfg.pitch_deg), cfg.stand
    return (0.0 if cfg.pitch_deg is None else cfg.pitch_deg), cfg.stand or StandConfig()


def serve_sitl_json(cfg: ServeConfig, say: Callable[[str], None] = print) -> int:
    """The physics for ArduPilot SITL (`arducopter --model JSON:127.0.0.1`), until Ctrl-C.

    `--fc sitl-json[:HOST[:PORT]]`, default 127.0.0.1:9002. SITL paces the physics: one step per
    servo frame, so there is no clock here. Recorded into cfg.out_dir/run.mcap."""

    host, _, port = cfg.fc.partition(":")[2].partition(":")
    host = host or "127.0.0.1"
    params = load_vehicle(cfg.vehicle_path or DEFAULT_VEHICLE)
    plant = Plant(params, cfg.seed)
    ph = plant.physics
    servo_map = load_outputs(cfg.servo_map or DEFAULT_SERVO_MAP)
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    mcap = cfg.out_dir / "run.mcap"
    with contextlib.ExitStack() as stack:
        rec = stack.enter_context(open_run_recording(mcap, params, {
            "vehicle": str(params.source), "seed": str(cfg.seed), "fc": cfg.fc, "plan": "serve", "firmware": "ardupilot"}))
        if cfg.view:  # closed before the recording (last in, first out)
            stack.callback(attach(cfg.view, rec, ph.geoms(), ph.child_frames(), "ardupilot").close)
        srv = SitlJsonServer(plant, servo_map, host=host, port=int(port or 9002),
                             initial_pitch_rad=math.radians(-90.0 if cfg.pitch_deg is None else cfg.pitch_deg),
                                 stand=cfg.stand, recorder=rec)
        stack.callback(srv.close)
        say(f"hil serve: JSON SITL physics on udp {host}:{srv.port}; run: arducopter --model JSON:{host} "
            f"--defaults fixtures/ardupilot/doublebee_bicopter.parm (docs/sitl.md; its MAVLink is its own, "
            f"tcp:127.0.0.1:5760){'; on a take-off stand' if cfg.stand else ''}")
        say(f"  recording: {mcap}   (Ctrl-C to stop)")
        with _until_stopped():
            while ph.time_s < cfg.seconds:
                srv.serve_once(1.0)
    st = srv.stats
    say(f"hil serve: frames {st.frames} (placeholders before SITL's outputs were ready: {st.placeholders}), "
        f"duplicates {st.duplicates}, lost {st.lost}, resets {st.resets}, bad packets {st.bad_packets}; "
        f"recording closed: {mcap}" + (f"; recording failed: {rec.failed}" if rec.failed else ""))
    return 0


def _listen_url(url: str, scheme: str) -> str:
    """The address a peer listens on to hear a `udpout:HOST:PORT` link."""
    return scheme + url.split(":", 1)[1]
