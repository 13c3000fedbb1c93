"""`hil bench --realtime --fc px4-hitl`: real time against an FC that streams its commands (PX4
HITL on a serial port), beside this machine's real-time floor in the same run.

PX4 is armed in Stabilized on the hand that holds the robot upright, its throttle at half, so
its rate loop drives the motors without a flight. Then, every half second, the gyro reading
steps by a bias (SensorFault, ±BIAS_RAD_S on every axis): the causal latency is from the
write of the first HIL_SENSOR with the step (native stamp) to the arrival of the first
HIL_ACTUATOR_CONTROLS whose motor differential moved the step's way by more than MOVED.
"""
from __future__ import annotations

import math
import tempfile
from pathlib import Path

from bridges.mavlink_hil import Px4Mode
from sim_server.vehicle import DEFAULT_VEHICLE

from hil.bench.bench import Bench, BenchConfig
from hil.bench.faults import SensorFault
from hil.bench.streaming import StreamingRealtimePacing
from hil.cli.floor import realtime_floor
from hil.plans.px4_flights import px4_prearm_ok

BIAS_RAD_S = 0.5     # the gyro step, every axis (the README's probe: a 0.5 rad/s roll-rate step)
MOVED = 0.02         # of the 0..1 motor command: the differential's move that counts as a response
STEPS = 20


def _q_ms(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[round(p * (len(xs) - 1))] * 1e3 if xs else math.nan


def _step_latency(b: Bench, pacing: StreamingRealtimePacing, sign: float) -> float | None:
    """One gyro step: its write to the first command that answered it, s (None: no answer in 0.5 s)."""
    log = pacing.command_log
    assert log is not None
    base = log[-1][1][0] - log[-1][1][1] if log else 0.0
    fault = b.inject(SensorFault("imu", "bias", sign * BIAS_RAD_S))
    b.step()  # the first HIL_SENSOR with the step
    written, seen = pacing.written_ns, len(log)
    latency = None
    for _ in range(round(0.5 / b.period_s)):
        b.step()
        moved = [at for at, c in log[seen:] if at > written and abs((c[0] - c[1]) - base) > MOVED]
        if moved:
            latency = (moved[0] - written) * 1e-9
            break
    b.end_fault(fault)
    b.run_for(0.5)
    return latency


def run_stream_benchmark(sim_s: float = 20.0, fc: str = "px4-hitl", vehicle_path: Path = DEFAULT_VEHICLE) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        b = Bench(BenchConfig(out_dir=Path(tmp), fc=fc, vehicle_path=vehicle_path, stall_timeout_s=1.0, realtime=True))
        with b:
            pacing = b.pacing
            if not isinstance(pacing, StreamingRealtimePacing):
                raise ValueError(f"hil bench: --fc {fc} does not stream its commands (hil/bench/streaming.py)")
            b.hold_at_pitch(0.0)
            px4_prearm_ok(b, b.vehicle)
            b.vehicle.set_sticks(throttle=0.5)
            b.vehicle.set_mode(Px4Mode.STABILIZED)
            b.vehicle.arm()
            b.run_for(2.0)
            e0, a0, g0, n0, c0 = len(pacing.errors_s), len(pacing.ages_s), len(pacing.gaps_s), pacing.no_new_cmd, pacing.commands
            missed0, t0 = pacing.missed_deadlines, b.time_s
            pacing.command_log = []
            latencies = [lat for k in range(STEPS) if (lat := _step_latency(b, pacing, 1 if k % 2 else -1)) is not None]
            b.run_for(max(0.0, sim_s - (b.time_s - t0)))
            span_s = b.time_s - t0
    floor = realtime_floor(1.0 / b.physics.control_period_s, span_s)
    errors, ages, gaps = pacing.errors_s[e0:], pacing.ages_s[a0:], pacing.gaps_s[g0:]
    return {"fc": b.target.describe(), "rate_hz": 1.0 / b.physics.control_period_s, "span_s": span_s,
            "periods": len(errors), "missed_deadlines": pacing.missed_deadlines - missed0,
            "period_err_p50_ms": _q_ms(errors, 0.5), "period_err_p99_ms": _q_ms(errors, 0.99),
            "actuator_rate_hz": (pacing.commands - c0) / span_s, "actuator_gap_p99_ms": _q_ms(gaps, 0.99),
            "actuator_gap_max_ms": max(gaps) * 1e3 if gaps else math.nan,
            "cmd_age_p50_ms": _q_ms(ages, 0.5), "cmd_age_p99_ms": _q_ms(ages, 0.99),
            "no_new_cmd": pacing.no_new_cmd - n0, "steps": STEPS, "answered": len(latencies),
            "latency_p50_ms": _q_ms(latencies, 0.5), "latency_p99_ms": _q_ms(latencies, 0.99),
            "floor_p99_ms": floor["err_p99_ms"], "floor_missed": floor["missed"], "floor_policy": floor["policy"]}


def format_stream_report(r: dict) -> str:
    return "\n".join([
        f"real time, {r['rate_hz']:.0f} Hz sensor packets, the FC's commands streamed at its own rate: {r['fc']}",
        f"  {r['periods']} periods over {r['span_s']:.1f} s, {r['missed_deadlines']} missed deadlines; period error "
        f"p50 {r['period_err_p50_ms']:.3f} ms, p99 {r['period_err_p99_ms']:.3f} ms",
        f"  actuator stream {r['actuator_rate_hz']:.1f} Hz, gap p99 {r['actuator_gap_p99_ms']:.2f} ms, max "
        f"{r['actuator_gap_max_ms']:.2f} ms; {r['no_new_cmd']} periods with no new command",
        f"  command age at apply p50 {r['cmd_age_p50_ms']:.2f} ms, p99 {r['cmd_age_p99_ms']:.2f} ms",
        f"  gyro step -> first motor command that moved: {r['answered']}/{r['steps']} answered, p50 "
        f"{r['latency_p50_ms']:.2f} ms, p99 {r['latency_p99_ms']:.2f} ms",
        f"  native floor, same run after it: an empty {r['rate_hz']:.0f} Hz loop ({r['floor_policy']}): error p99 "
        f"{r['floor_p99_ms']:.3f} ms, {r['floor_missed']} missed",
        f"period_err_p99_ms={r['period_err_p99_ms']:.3f} floor_p99_ms={r['floor_p99_ms']:.3f} "
        f"actuator_rate_hz={r['actuator_rate_hz']:.1f} cmd_age_p50_ms={r['cmd_age_p50_ms']:.2f} "
        f"cmd_age_p99_ms={r['cmd_age_p99_ms']:.2f} latency_p50_ms={r['latency_p50_ms']:.2f} "
        f"latency_p99_ms={r['latency_p99_ms']:.2f} no_new_cmd={r['no_new_cmd']}",
    ])
