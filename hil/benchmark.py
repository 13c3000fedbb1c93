"""`hil bench`: how fast is the bench, and where does a control period go.

Figures come from one run on this machine, as ratios, never as a pass/fail test:
- rtf_physics: the same MuJoCo model stepped alone (mj_step, no Python per step);
- rtf_full: the whole loopback stack in lockstep (FC process, pty link, recording on),
  running the ground-recovery scenario;
- a per-period breakdown of the full stack.
"""
from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import mujoco

from bridges.mavlink_hil import Mode
from sim_server.physics import DoubleBeePhysics
from sim_server.vehicle import DEFAULT_VEHICLE, load_vehicle

from .bench import Bench, BenchConfig


def physics_rtf(vehicle_path: Path, sim_s: float) -> float:
    ph = DoubleBeePhysics(load_vehicle(vehicle_path))
    ph.place_on_wheels(0.0)
    n = int(sim_s / ph.model.opt.timestep)
    t = time.perf_counter()
    mujoco.mj_step(ph.model, ph.data, nstep=n)
    return n * ph.model.opt.timestep / (time.perf_counter() - t)


def full_stack(vehicle_path: Path, sim_s: float, out_dir: Path, fc: str) -> Bench:
    b = Bench(BenchConfig(out_dir=out_dir, fc=fc, vehicle_path=vehicle_path))
    with b:
        b.hold_at_pitch(math.radians(-20.0))
        b.run_for(0.5)
        b.vehicle.set_mode(Mode.GROUND)
        b.vehicle.arm()
        b.release()
        b.timing.__init__()  # measure steady stepping only, not the start-up
        b.run_for(sim_s)
    return b


def run_benchmark(sim_s: float = 20.0, out_dir: Path | None = None, fc: str = "loopback",
                  vehicle_path: Path = DEFAULT_VEHICLE) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = out_dir or Path(tmp)
        b = full_stack(vehicle_path, sim_s, out, fc)
        rtf_phys = physics_rtf(vehicle_path, sim_s)
        mcap_bytes = b.mcap_path.stat().st_size
    tm = b.timing
    per = lambda s: s / tm.cycles * 1e6
    fc_busy_us = b.fc_stats.get("busy_s", math.nan) / max(1, b.fc_stats.get("cycles", 1)) * 1e6
    wait_us = per(tm.wait_s)
    # while the FC computes, the bench records; the FC's share of the wait is what it would
    # have left over had recording taken no time
    return {
        "sim_s": tm.sim_s, "cycles": tm.cycles, "rtf_full": b.real_time_factor, "rtf_physics": rtf_phys,
        "period_us": per(tm.wall_s), "physics_us": per(tm.physics_s), "sensors_us": per(tm.sensors_s),
        "encode_write_us": per(tm.encode_s), "record_us": per(tm.record_s), "wait_us": wait_us,
        "decode_apply_us": per(tm.decode_s), "fc_busy_us": fc_busy_us,
        "link_and_wakeups_us": per(tm.record_s) + wait_us - fc_busy_us, "mcap_bytes": mcap_bytes,
    }


def format_report(r: dict) -> str:
    lines = [
        f"full loopback stack, lockstep, recording on: {r['sim_s']:.1f} s sim in {r['cycles']} periods",
        f"  wall per 2.5 ms control period: {r['period_us']:.0f} us",
        f"    physics (mj_step x substeps)  {r['physics_us']:7.1f} us",
        f"    sensor models                 {r['sensors_us']:7.1f} us",
        f"    MAVLink encode + write        {r['encode_write_us']:7.1f} us",
        f"    recorder (overlaps the FC)    {r['record_us']:7.1f} us",
        f"    wait for FC reply after that  {r['wait_us']:7.1f} us",
        f"    MAVLink decode + apply        {r['decode_apply_us']:7.1f} us",
        f"  FC process busy per cycle       {r['fc_busy_us']:7.1f} us (parse, estimator, controller, encode)",
        f"  link hops + wake-ups            {r['link_and_wakeups_us']:7.1f} us (from HIL_SENSOR written to reply read, less FC busy)",
        f"  recording: {r['mcap_bytes'] / 1e6:.2f} MB",
        f"rtf_full={r['rtf_full']:.2f} rtf_physics={r['rtf_physics']:.1f} ratio={r['rtf_full'] / r['rtf_physics']:.4f}",
    ]
    return "\n".join(lines)
