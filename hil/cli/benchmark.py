"""`hil bench`: how fast is the bench, and where does a control period go.

Figures come from one run on this machine, as ratios, never as a pass/fail test:
- rtf_physics: the same MuJoCo model stepped alone (mj_step, no Python per step);
- rtf_full: the whole loopback stack in lockstep (FC process, pty link, recording on),
  running the ground-recovery scenario;
- a per-period breakdown of the full stack;
- rtf_floor: this machine's native lockstep floor in the same run (hil/cli/floor.py): mj_step on
  the same model plus a frame round trip over a pty to a native echo process, no Python.
`--realtime` prints the native real-time floor (an empty 400 Hz loop) beside its figures.
`--fc ardupilot-sitl` measures ArduPilot SITL paced over its JSON backend at SITL speed-ups of
1, 5, 10 and 100: the speed achieved, and a frame's wall time split into the bench's handling
and the rest (SITL's own loop, two UDP hops and two wake-ups). `--fc ardupilot-sitl,can=dronecan`
measures it on DroneCAN and over JSON alone, in turn.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import termios
import tty
import time
from pathlib import Path

import mujoco

from bridges.link import LOCKSTEP_SPIN_S
from sim_server.physics import DoubleBeePhysics
from sim_server.vehicle import DEFAULT_VEHICLE, load_vehicle

from hil.bench.bench import Bench, BenchConfig
from hil.bench.pacing import FreeRunLockstepPacing
from hil.bench.realtime import RealtimePacing
from hil.plans.pilot import stand_up_and_arm
from hil.campaign.cluster import LocalCluster, Node
from hil.campaign.model import load_campaign
from hil.campaign.runner import run_campaign
from hil.cli.floor import lockstep_floor, realtime_floor
from hil.inspect.view import convert
from hil.targets.registry import fc_spec

FLOOR_PERIODS = 4000


def reset_timing(b: Bench) -> None:
    """Zero the wall-time counters of the bench and its HIL endpoint: steady stepping only."""
    b.timing.reset()
    if b.fc.endpoint is not None:
        st = b.fc.endpoint.stats
        st.pack_s = st.write_s = st.read_s = st.parse_s = 0.0


def physics_rtf(vehicle_path: Path, sim_s: float) -> float:
    ph = DoubleBeePhysics(load_vehicle(vehicle_path))
    ph.place_on_wheels(0.0)
    n = int(sim_s / ph.model.opt.timestep)
    t = time.perf_counter()
    mujoco.mj_step(ph.model, ph.data, nstep=n)
    return n * ph.model.opt.timestep / (time.perf_counter() - t)


def full_stack(vehicle_path: Path, sim_s: float, out_dir: Path, fc: str, record: bool = True) -> Bench:
    b = Bench(BenchConfig(out_dir=out_dir, fc=fc, vehicle_path=vehicle_path, record=record))
    with b:
        stand_up_and_arm(b, pitch_deg=-20.0)  # the ground-recovery scenario's start
        reset_timing(b)  # measure steady stepping only, not the start-up
        b.run_for(sim_s)
    return b


def run_benchmark(sim_s: float = 20.0, out_dir: Path | None = None, fc: str = "loopback",
                  vehicle_path: Path = DEFAULT_VEHICLE) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = out_dir or Path(tmp)
        b = full_stack(vehicle_path, sim_s, out, fc)
        # the floors on the same model, from a copy of its final state: right after the run and
        # again at the end, as the machine's speed drifts from one minute to the next
        floors = [(lockstep_floor(b.physics, FLOOR_PERIODS // 2),
                   lockstep_floor(b.physics, FLOOR_PERIODS // 2, spin_s=LOCKSTEP_SPIN_S))]
        rtf_phys = physics_rtf(vehicle_path, sim_s)
        mcap_bytes = b.mcap_path.stat().st_size
        # the same run with the recorder off: what recording costs per period, measured here
        quiet = full_stack(vehicle_path, sim_s, out / "no_recording", fc, record=False)
        view = convert(b.mcap_path, out / "run.rrd")
        floors.append((lockstep_floor(b.physics, FLOOR_PERIODS // 2),
                       lockstep_floor(b.physics, FLOOR_PERIODS // 2, spin_s=LOCKSTEP_SPIN_S)))
        floor = _merged([f for f, _ in floors])
        floor_spin = _merged([f for _, f in floors])
    tm, ls = b.timing, b.fc.endpoint.stats
    n = tm.cycles
    per = lambda s: s / n * 1e6
    fc_busy_us = b.fc_stats.get("busy_s", math.nan) / max(1, b.fc_stats.get("cycles", 1)) * 1e6
    parse_us, pack_us, write_us = per(ls.parse_s), per(ls.pack_s), per(ls.write_s)
    round_trip_us = per(tm.reply_s) - parse_us - per(tm.can_rx_s)  # HIL_SENSOR written -> reply in hand
    return {
        "sim_s": tm.sim_s, "cycles": n, "rtf_full": b.timing.real_time_factor, "rtf_physics": rtf_phys,
        "period_us": per(tm.wall_s), "physics_us": per(tm.physics_s), "sensors_us": per(tm.sensors_s),
        "build_us": per(tm.send_s) - pack_us - write_us - per(tm.can_tx_s), "pack_us": pack_us, "parse_us": parse_us,
        "write_us": write_us, "apply_us": per(tm.apply_s), "record_us": per(tm.record_s),
        "round_trip_us": round_trip_us, "fc_busy_us": fc_busy_us,
        "link_and_wakeups_us": round_trip_us - fc_busy_us, "mcap_bytes": mcap_bytes,
        "can_tx_us": per(tm.can_tx_s), "can_rx_us": per(tm.can_rx_s),
        "fc_can_us": b.fc_stats.get("can_s", 0.0) / max(1, b.fc_stats.get("cycles", 1)) * 1e6,
        "sim_rate_hz": 1.0 / b.physics.control_period_s,
        "period_norec_us": quiet.timing.wall_s / max(1, quiet.timing.cycles) * 1e6,
        "rtf_norec": quiet.timing.real_time_factor,
        "view_s": view["seconds"], "view_rows": sum(view["rows"].values()),
        "rtf_floor": floor["rtf"], "floor_ratio": b.timing.real_time_factor / floor["rtf"],
        "floor_periods": floor["periods"], "floor_period_us": floor["period_us_mean"],
        "floor_period_p50_us": floor["period_us_p50"], "floor_period_p99_us": floor["period_us_p99"],
        "floor_physics_us": floor["physics_us_mean"], "floor_link_us": floor["link_us_mean"],
        "floor_period_us_each": floor["period_us_each"],
        "rtf_floor_spin": floor_spin["rtf"], "floor_ratio_spin": b.timing.real_time_factor / floor_spin["rtf"],
        "floor_spin_period_us": floor_spin["period_us_mean"], "floor_spin_link_us": floor_spin["link_us_mean"],
        "spin_s": LOCKSTEP_SPIN_S, "bench_waits_spun_pct": b.pacing.waiter.spun_pct,
        "fc_waits_spun_pct": b.fc_stats.get("waits_spun_pct", math.nan),
    }


def _merged(runs: list[dict]) -> dict:
    """Lockstep floor runs taken as one: periods and wall time summed; means weighted by
    periods; p50 and p99 the worst run's; each run's own period kept in `period_us_each`."""
    n = sum(r["periods"] for r in runs)
    wall = sum(r["wall_s"] for r in runs)
    mean = lambda key: sum(r[key] * r["periods"] for r in runs) / n
    period_s = runs[0]["control_period_s"]
    return {"periods": n, "wall_s": wall, "rtf": n * period_s / wall, "period_us_mean": mean("period_us_mean"),
            "physics_us_mean": mean("physics_us_mean"), "link_us_mean": mean("link_us_mean"),
            "period_us_p50": max(r["period_us_p50"] for r in runs), "period_us_p99": max(r["period_us_p99"] for r in runs),
            "period_us_each": [r["period_us_mean"] for r in runs]}


def format_report(r: dict) -> str:
    lines = [
        f"full loopback stack, lockstep, recording on: {r['sim_s']:.1f} s sim, {r['cycles']} periods "
        f"at {r['sim_rate_hz']:.0f} Hz",
        f"  wall per control period: {r['period_us']:.0f} us, on the bench's critical path:",
        f"    physics (mj_step x substeps)   {r['physics_us']:7.1f} us",
        f"    sensor models                  {r['sensors_us']:7.1f} us",
        f"    codec: build messages          {r['build_us']:7.1f} us",
        f"    codec: pack + frame (native)   {r['pack_us']:7.1f} us",
        f"    link: write to the pty         {r['write_us']:7.1f} us",
        f"    round trip to the FC           {r['round_trip_us']:7.1f} us (written -> reply read)",
        f"      FC process busy              {r['fc_busy_us']:7.1f} us (its parse, estimator, controller, encode, write)",
        f"        of which CAN (encode, send) {r['fc_can_us']:6.1f} us",
        f"      CAN: read + decode FC commands {r['can_rx_us']:5.1f} us (after the HIL reply)",
        f"      link hops + wake-ups         {r['link_and_wakeups_us']:7.1f} us",
        f"      recorder, overlapped         {r['record_us']:7.1f} us (hidden while shorter than the round trip)",
        f"    codec: frame + decode reply    {r['parse_us']:7.1f} us",
        f"    apply actuator commands        {r['apply_us']:7.1f} us",
        f"    CAN: node statuses sent        {r['can_tx_us']:7.1f} us",
        f"  CAN share of the period: {r['can_tx_us'] + r['can_rx_us'] + r['fc_can_us']:.0f} us "
        f"(bench nodes {r['can_tx_us'] + r['can_rx_us']:.0f}, FC {r['fc_can_us']:.0f}); the hub is served in the bench's reads",
        f"  recording: {r['mcap_bytes'] / 1e6:.2f} MB; without it a period takes {r['period_norec_us']:.0f} us "
        f"(rtf {r['rtf_norec']:.2f}): recording costs {100 * (r['period_us'] / r['period_norec_us'] - 1):+.1f} % a period",
        f"  hil view of it: {r['view_rows']} rows in {r['view_s']:.2f} s "
        f"({r['sim_s'] / r['view_s']:.0f} s of sim per second of conversion)",
        f"  native floor of this machine, same model, same run ({r['floor_periods']} periods, no Python, half right "
        f"after the run and half at the end: {r['floor_period_us_each'][0]:.1f} and {r['floor_period_us_each'][1]:.1f} us): "
        f"{r['floor_period_us']:.1f} us a period (p50 {r['floor_period_p50_us']:.1f}, p99 {r['floor_period_p99_us']:.1f}): "
        f"physics {r['floor_physics_us']:.1f} us + pty round trip to an echo process {r['floor_link_us']:.1f} us",
        f"  lockstep waits spin up to {r['spin_s'] * 1e6:.0f} us before they sleep, while that pays "
        f"(spun: bench {r['bench_waits_spun_pct']:.0f} %, FC {r['fc_waits_spun_pct']:.0f} % of waits); the floor with "
        f"the same spin: {r['floor_spin_period_us']:.1f} us a period (pty round trip {r['floor_spin_link_us']:.1f} us), "
        f"rtf_floor_spin={r['rtf_floor_spin']:.1f} floor_ratio_spin={r['floor_ratio_spin']:.4f}",
        f"recording_overhead_pct={100 * (r['period_us'] / r['period_norec_us'] - 1):.1f} "
        f"ratio={r['rtf_full'] / r['rtf_physics']:.4f}",
        f"rtf_full={r['rtf_full']:.2f} rtf_physics={r['rtf_physics']:.1f} rtf_floor={r['rtf_floor']:.1f} "
        f"floor_ratio={r['floor_ratio']:.4f}",
    ]
    return "\n".join(lines)


def _quantile_ms(xs: list[float], q: float) -> float:
    if not xs:
        return math.nan
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))] * 1e3


def run_realtime_benchmark(sim_s: float = 10.0, fc: str = "loopback:realtime",
                           vehicle_path: Path = DEFAULT_VEHICLE, view: str | None = None) -> dict:
    """On the wall clock: period error, round trips, and the periods that went on with an older
    command (its reply missed the target's window). The emulated FC runs the ground-recovery
    scenario; another firmware (PX4) boots held upright and is measured from its first reply."""
    with tempfile.TemporaryDirectory() as tmp:
        # a measurement, not a stall test: a hiccup of the machine shows in the figures (max
        # period error, missed deadlines) instead of ending the run at the 100 ms stall limit
        b = Bench(BenchConfig(out_dir=Path(tmp), fc=fc, vehicle_path=vehicle_path, stall_timeout_s=1.0, realtime=True,
                              view=view))
        with b:
            pacing = b.pacing
            assert isinstance(pacing, RealtimePacing), f"{fc}: not a real-time target"
            if b.target.firmware == "doublebee":
                stand_up_and_arm(b, pitch_deg=-20.0)  # the ground-recovery scenario's start
            else:
                b.hold_at_pitch(0.0)
                b.run_until(lambda: pacing.replies > 0, 60.0, f"{fc}: the firmware's first HIL_ACTUATOR_CONTROLS")
            n0, r0 = len(pacing.errors_s), len(pacing.rtt_s)
            missed0, stale0 = pacing.missed_deadlines, pacing.stale_commands
            b.run_for(sim_s)
        live = b.tap.live
    # after the bench's run, in the same process, for as long
    floor = realtime_floor(1.0 / b.physics.control_period_s, sim_s)
    errors = pacing.errors_s[n0:]
    rtt = pacing.rtt_s[r0:]
    return {"periods": len(errors), "replies": len(rtt), "pitch_deg": math.degrees(b.physics.pitch_rad()),
            "period_err_p50_ms": _quantile_ms(errors, 0.5), "period_err_p99_ms": _quantile_ms(errors, 0.99),
            "period_err_max_ms": max(errors) * 1e3 if errors else math.nan,
            "rtt_p50_ms": _quantile_ms(rtt, 0.5), "rtt_p99_ms": _quantile_ms(rtt, 0.99),
            "missed_deadlines": pacing.missed_deadlines - missed0, "policy": pacing.policy,
            "stale_commands": pacing.stale_commands - stale0, "reply_window_ms": pacing.reply_window_s * 1e3,
            "fc": b.target.describe(), "firmware": b.target.firmware,
            "rate_hz": 1.0 / b.physics.control_period_s,
            "floor_periods": floor["periods"], "floor_p50_ms": floor["err_p50_ms"], "floor_p99_ms": floor["err_p99_ms"],
            "floor_max_ms": floor["err_max_ms"], "floor_missed": floor["missed"], "floor_late_1ms": floor["late_1ms"],
            "floor_policy": floor["policy"], "floor_spin_ms": floor["spin_s"] * 1e3,
            "live_sent_rows": live.sent_rows if live else 0, "live_dropped_rows": live.dropped if live else 0}


def run_realtime_alone(sim_s: float = 10.0, vehicle_path: Path = DEFAULT_VEHICLE) -> dict:
    """The bench alone in real time, as with real hardware: its serial target on a pty whose far
    end is a peer that only echoes (hil/cli/echo_peer.py); the robot held still. The bench's own CPU
    per period (sensors to actuators, recording included) and its period error, beside the floor."""
    master, slave = os.openpty()
    tty.setraw(slave, termios.TCSANOW)
    slave_path = os.ttyname(slave)
    peer = subprocess.Popen([sys.executable, "-m", "hil.cli.echo_peer", "--fd", str(master)], pass_fds=(master,),
                            stdin=subprocess.DEVNULL)
    os.close(master)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            b = Bench(BenchConfig(out_dir=Path(tmp), fc=f"serial:{slave_path},921600", vehicle_path=vehicle_path,
                                  stall_timeout_s=1.0))
            with b:
                os.close(slave)  # the bench has its own: the peer sees the bench close
                slave = -1
                b.hold_at_pitch(0.0)
                b.run_for(0.5)  # start-up out of the figures
                reset_timing(b)
                pacing = b.pacing
                assert isinstance(pacing, RealtimePacing)
                n0 = len(pacing.errors_s)
                missed0 = pacing.missed_deadlines
                b.run_for(sim_s)
                cpu = sorted(b.timing.cpu_s)
    finally:
        if slave >= 0:
            os.close(slave)
        try:
            peer.wait(timeout=5)
        except subprocess.TimeoutExpired:
            peer.kill()
            peer.wait()
    floor = realtime_floor(1.0 / b.physics.control_period_s, sim_s)
    # the CPU floor of a period thread that sleeps to each deadline: one wake-up, no work
    wake = realtime_floor(1.0 / b.physics.control_period_s, min(sim_s, 5.0), spin_s=0.0)
    errors = pacing.errors_s[n0:]
    return {"periods": len(errors), "bench_cpu_us": cpu[len(cpu) // 2] * 1e6 if cpu else math.nan,
            "bench_cpu_p99_us": cpu[min(len(cpu) - 1, int(0.99 * len(cpu)))] * 1e6 if cpu else math.nan,
            "period_err_p50_ms": _quantile_ms(errors, 0.5), "period_err_p99_ms": _quantile_ms(errors, 0.99),
            "missed_deadlines": pacing.missed_deadlines - missed0, "rate_hz": 1.0 / b.physics.control_period_s,
            "floor_p99_ms": floor["err_p99_ms"], "floor_missed": floor["missed"], "floor_policy": floor["policy"],
            "wake_cpu_us": wake["cpu_us_per_period"]}


SITL_SPEEDUPS = (1, 5, 10, 100)


def run_campaign_benchmark(campaign: Path, plans: str | None = None, seeds: str = "1-4") -> dict:
    """The same slice of a campaign (its first plan unless told, seeds 1-4), in the same run: one
    Ray worker, two on one node, and one on each of two nodes (a second Ray node on this machine,
    hil/campaign/cluster.py; its runs' files come over Ray). Runs per minute each, the ratio to
    one worker (the scaling here), and each run's bytes over Ray and the time to fetch them."""
    c = load_campaign(campaign, plans=plans, seeds=seeds)
    if plans is None:
        c = dataclasses.replace(c, plans=c.plans[:1])
    out = {"plans": [Path(p).stem.removeprefix("test_") for p in c.plans], "seeds": list(c.seeds),
           "variants": [v.name for v in c.variants], "runs": len(c.runs()), "setups": {}}
    setups = {"1 worker": (1, None), "2 workers, one node": (2, None), "1 worker on each of 2 nodes": (1, 2)}
    for name, (workers, nodes) in setups.items():
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            if nodes is None:
                summary = run_campaign(c, Path(tmp) / "out", workers=workers, say=lambda s: None)
            else:
                # a campaign of its own, as a user starts one: Ray keeps one token a process, and this
                # process has used the local Ray's
                with LocalCluster(Path(tmp) / "cluster", [Node(cpus=1) for _ in range(nodes)]) as cluster:
                    subprocess.run([sys.executable, "-m", "hil.cli", "campaign", str(c.source), "--out",
                                    str(Path(tmp) / "out"), "--address", cluster.address, "--plans", ",".join(c.plans),
                                    "--seeds", f"{c.seeds[0]}-{c.seeds[-1]}"], env=cluster.env, check=True,
                                   capture_output=True, timeout=3600)
                summary = json.loads((Path(tmp) / "out" / "campaign.json").read_text())
            wall = time.perf_counter() - t0
            recs = [json.loads(p.read_text()) for p in (Path(tmp) / "out").glob("runs/*/*/seed-*/record.json")]
        out["setups"][name] = {"wall_s": wall, "runs_per_min": summary["runs"] / wall * 60.0,
                               "bytes": statistics.median(r.get("shipped_bytes", 0) for r in recs),
                               "transfer_s": statistics.median(r.get("transfer_s", 0.0) for r in recs)}
    base = out["setups"]["1 worker"]["runs_per_min"]
    for row in out["setups"].values():
        row["scaling"] = row["runs_per_min"] / base
    return out


def format_campaign_report(r: dict) -> str:
    lines = [f"campaign slice: {', '.join(r['plans'])} x seeds {r['seeds'][0]}-{r['seeds'][-1]} x "
             f"{len(r['variants'])} variants = {r['runs']} runs, Ray's start included:"]
    for name, row in r["setups"].items():
        lines.append(f"  {name:<28} {row['wall_s']:6.1f} s, {row['runs_per_min']:5.1f} runs/min "
                     f"(x{row['scaling']:.2f}); a run's files over Ray: {row['bytes'] / 1e6:.2f} MB in "
                     f"{row['transfer_s'] * 1e3:.0f} ms (median)")
    lines.append(" ".join(f"{k.replace(' ', '_').replace(',', '')}={v['runs_per_min']:.2f}" for k, v in r["setups"].items()))
    return "\n".join(lines)


CARRY_SWEEP = [(30, 0, 0), (-30, 0, 0), (0, 30, 0), (0, -30, 0), (0, 0, 90), (0, 0, 0)]  # deg: roll, pitch, yaw


def run_free_start_benchmark(sim_s: float = 30.0, fc: str = "px4-sitl", vehicle_path: Path = DEFAULT_VEHICLE) -> dict:
    """Lockstep with firmware that boots free (PX4): held still while it boots, then carried
    through the estimator plan's sweep (+-30 deg of roll and pitch, a quarter yaw turn) for
    sim_s; the real-time factor from its first reply on, and its replies, each matched to its
    own HIL_SENSOR. The machine's lockstep floor (the same model, a pty peer) in the same run."""
    with tempfile.TemporaryDirectory() as tmp:
        b = Bench(BenchConfig(out_dir=Path(tmp), fc=fc, vehicle_path=vehicle_path))
        with b:
            pacing = b.pacing
            assert isinstance(pacing, FreeRunLockstepPacing), f"{fc}: not a free-start lockstep target"
            b.hold_at_pitch(0.0)
            w0 = time.perf_counter()
            b.run_until(lambda: pacing.replying, 60.0, f"{fc}: the firmware's first HIL_ACTUATOR_CONTROLS")
            boot_wall_s, boot_sim_s = time.perf_counter() - w0, b.time_s
            reset_timing(b)
            m0, u0 = pacing.matched, pacing.unmatched
            move_s = sim_s / (2 * len(CARRY_SWEEP))
            while b.timing.sim_s < sim_s - 1e-9:
                for roll, pitch, yaw in CARRY_SWEEP:
                    b.carry(math.radians(roll), math.radians(pitch), math.radians(yaw), 0.6, move_s)
                    b.run_for(move_s)
        floor = lockstep_floor(b.physics, FLOOR_PERIODS // 2)
    tm = b.timing
    return {"fc": b.target.describe(), "sim_s": tm.sim_s, "wall_s": tm.wall_s, "rtf_full": b.timing.real_time_factor,
            "periods": tm.cycles, "matched": pacing.matched - m0, "unmatched": pacing.unmatched - u0,
            "free_periods": pacing.free_periods, "boot_wall_s": boot_wall_s, "boot_sim_s": boot_sim_s,
            "rtf_floor": floor["rtf"], "floor_ratio": b.timing.real_time_factor / floor["rtf"]}


def format_free_start_report(r: dict) -> str:
    return "\n".join([
        f"lockstep, free start: {r['fc']}",
        f"  boot: {r['free_periods']} periods run free ({r['boot_sim_s']:.2f} s sim in {r['boot_wall_s']:.2f} s wall) "
        f"until its first HIL_ACTUATOR_CONTROLS",
        f"  then carried through the estimator plan's sweep: {r['sim_s']:.1f} s sim in {r['wall_s']:.2f} s wall, "
        f"{r['rtf_full']:.2f}x real time",
        f"  replies: {r['matched']} of {r['periods']} periods matched to their own HIL_SENSOR, "
        f"{r['unmatched']} with another period's time",
        f"  lockstep floor of this machine (the same model, a pty peer that answers at once): {r['rtf_floor']:.1f}x",
        f"rtf_full={r['rtf_full']:.2f} replies_matched={r['matched']}/{r['periods']} unmatched={r['unmatched']} "
        f"rtf_floor={r['rtf_floor']:.1f} floor_ratio={r['floor_ratio']:.3f}",
    ])


def run_sitl_benchmark(sim_s: float = 20.0, fc: str = "ardupilot-sitl", speedups: tuple[int, ...] = SITL_SPEEDUPS,
                       vehicle_path: Path = DEFAULT_VEHICLE) -> dict:
    """ArduCopter SITL on the stand, booting and idling, `sim_s` at each SITL speed-up. A target
    on DroneCAN (`can=dronecan`) is measured beside the same SITL over JSON alone, in turn at each
    speed-up, so both see the same minutes of this machine."""
    name, _, args = fc.replace(",", ":", 1).partition(":")
    options = [a for a in args.split(",") if a]
    variants = {"json": ",".join(a for a in options if not a.startswith("can="))}
    if len(variants["json"]) != len(",".join(options)):
        variants["dronecan"] = ",".join(options)
    rows = []
    for s in speedups:
        for variant, opts in variants.items():
            spec = fc_spec(name + (":" + opts if opts else ""), {"speedup": s})
            rows.append({"speedup": s, "variant": variant, **_sitl_run(spec, sim_s, vehicle_path)})
    return {"sim_s": sim_s, "rows": rows}


def _sitl_run(spec: str, sim_s: float, vehicle_path: Path) -> dict:
    with tempfile.TemporaryDirectory() as d:
        b = Bench(BenchConfig(out_dir=Path(d), fc=spec, vehicle_path=vehicle_path))
        with b:
            b.stand(0.0)
            b.run_for(2.0)  # past SITL's start-up
            st = b.pacing.stats
            f0, h0, t0 = st()["frames"], b.pacing.server.stats.handle_s, time.perf_counter()
            b.run_for(sim_s)
            wall = time.perf_counter() - t0
            frames, handle_s = st()["frames"] - f0, b.pacing.server.stats.handle_s - h0
    return {"achieved": sim_s / wall, "frames": frames, "frame_us": wall / frames * 1e6,
            "bench_us": handle_s / frames * 1e6}


def format_sitl_report(r: dict) -> str:
    lines = [f"ArduPilot SITL, lockstep at its frame rate, {r['sim_s']:.0f} s of sim a speed-up, on the stand "
             f"(json: over JSON alone; dronecan: actuators and sensors on its DroneCAN bus too):"]
    for row in r["rows"]:
        lines.append(f"  --speedup {row['speedup']:>3} {row['variant']:>8}: {row['achieved']:.2f}x real time, "
                     f"{row['frames']} frames, {row['frame_us']:.0f} us a frame: the bench's handling "
                     f"{row['bench_us']:.0f} us, the rest {row['frame_us'] - row['bench_us']:.0f} us "
                     f"(SITL's loop, two UDP hops and wake-ups)")
    lines.append(" ".join(f"{row['variant']}_speedup_{row['speedup']}={row['achieved']:.2f}" for row in r["rows"]))
    return "\n".join(lines)


def format_realtime_alone_report(r: dict) -> str:
    return "\n".join([
        f"the bench alone in real time, {r['rate_hz']:.0f} Hz, against a peer that only echoes (serial target, pty):",
        f"  {r['periods']} periods, {r['missed_deadlines']} missed deadlines; the bench's own CPU a period "
        f"(sensors to actuators, recording included) p50 {r['bench_cpu_us']:.0f} us, p99 {r['bench_cpu_p99_us']:.0f} us",
        f"  period error p50 {r['period_err_p50_ms']:.3f} ms, p99 {r['period_err_p99_ms']:.3f} ms; native floor "
        f"({r['floor_policy']}) p99 {r['floor_p99_ms']:.3f} ms, {r['floor_missed']} missed",
        f"  a native loop that only sleeps to each deadline takes {r['wake_cpu_us']:.1f} us of CPU a period here "
        f"(its wake-ups): what the period thread, which sleeps once a period, pays for that sleep",
        f"bench_cpu_us={r['bench_cpu_us']:.0f} period_err_p99_ms={r['period_err_p99_ms']:.3f} "
        f"floor_p99_ms={r['floor_p99_ms']:.3f}",
    ])


def format_realtime_report(r: dict) -> str:
    return "\n".join([
        f"real time, {r['rate_hz']:.0f} Hz sensor packets on the wall clock, without lockstep: {r['fc']}",
        f"  {r['periods']} periods, {r['replies']} replies matched to their HIL_SENSOR, {r['missed_deadlines']} missed deadlines",
        f"  {r['stale_commands']} periods went on with an older command (their reply came after the "
        f"{r['reply_window_ms']:.2f} ms window)",
        f"  period error p50 {r['period_err_p50_ms']:.3f} ms, p99 {r['period_err_p99_ms']:.3f} ms, max {r['period_err_max_ms']:.3f} ms",
        f"  round trip (HIL_SENSOR written -> its HIL_ACTUATOR_CONTROLS read) p50 {r['rtt_p50_ms']:.3f} ms, p99 {r['rtt_p99_ms']:.3f} ms",
        f"  pitch at the end {r['pitch_deg']:.2f} deg "
        + ("(balancing on the latest command received)" if r["firmware"] == "doublebee" else "(held upright)"),
        f"  native floor of this machine, same run after it: an empty {r['rate_hz']:.0f} Hz loop "
        f"({r['floor_policy']}, sleep then spin {r['floor_spin_ms']:.1f} ms), {r['floor_periods']} periods: "
        f"error p50 {r['floor_p50_ms']:.3f} ms, p99 {r['floor_p99_ms']:.3f} ms, max {r['floor_max_ms']:.3f} ms, "
        f"{r['floor_late_1ms']} over 1 ms late, {r['floor_missed']} missed (late by over a period, plus the skipped)",
        f"period_err_p99_ms={r['period_err_p99_ms']:.3f} floor_p99_ms={r['floor_p99_ms']:.3f} "
        f"missed={r['missed_deadlines']} floor_missed={r['floor_missed']} "
        f"rtt_p50_ms={r['rtt_p50_ms']:.3f} rtt_p99_ms={r['rtt_p99_ms']:.3f} stale={r['stale_commands']}",
    ])
