"""Real-time mode, as with real hardware: wall-clock sensor packets, no lockstep flag, the
latest command applied. Run against the emulated FC over a pty; no timing is asserted here
(figures come from `hil bench --realtime`)."""
import json
import math

from mcap.reader import make_reader
from pymavlink.dialects.v20 import common as mavlink

from hil import FcRestart

from conftest import LENIENT_STALL_S, ground_scenario


def test_realtime_loop_against_the_emulated_fc_without_lockstep(make_bench):
    b = make_bench("rt", fc="loopback:realtime", stall_timeout_s=LENIENT_STALL_S)
    assert not b.pacing.lockstep and b.fc.endpoint.link.url.startswith("pty:/dev/pts/")
    ground_scenario(b, 2.0)
    assert abs(math.degrees(b.physics.pitch_rad())) < 5.0  # balances on the latest command received
    periods = b.timing.cycles
    assert len(b.pacing.errors_s) >= periods - 1 and len(b.pacing.rtt_s) > 0.9 * periods
    assert all(r > 0 for r in b.pacing.rtt_s)
    b.close()
    mav = mavlink.MAVLink(None, 1, 1)
    mav.robust_parsing = True
    with open(b.mcap_path, "rb") as f:
        replies = [m for _, ch, msg in make_reader(f).iter_messages(topics=["/hil/mavlink/rx"])
                   for m in mav.parse_buffer(msg.data) or [] if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
    assert len(replies) > 0.9 * periods
    assert all(not (m.flags & 1) for m in replies)  # no lockstep flag from a real-time FC
    with open(b.mcap_path, "rb") as f:
        stats = [json.loads(msg.data) for _, _, msg in make_reader(f).iter_messages(topics=["/hil/realtime"])]
    assert len(stats) >= 3  # once a second: the scenario's 1.2 s hold and 2 s of balancing
    assert sum(s["periods"] for s in stats) <= periods and stats[-1]["periods"] >= 390
    for s in stats[1:]:
        assert 0 <= s["period_err_p50_ms"] <= s["period_err_p99_ms"] <= s["period_err_max_ms"]
        assert 0 < s["latency_p50_ms"] <= s["latency_p99_ms"] <= s["latency_max_ms"]
        assert s["missed_deadlines"] >= 0 and 0 <= s["stale_commands"] <= s["periods"]


def test_hil_bench_realtime_prints_the_figures_line():
    import subprocess
    import sys
    from pathlib import Path
    r = subprocess.run([sys.executable, "-m", "hil.cli", "bench", "--realtime", "--seconds", "2"],
                       cwd=Path(__file__).resolve().parent.parent, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    last = r.stdout.strip().splitlines()[-1]
    keys = [kv.split("=")[0] for kv in last.split()]
    assert keys == ["period_err_p99_ms", "floor_p99_ms", "missed", "floor_missed", "rtt_p50_ms", "rtt_p99_ms", "stale"]
    assert all(float(kv.split("=")[1]) >= 0 for kv in last.split())


def test_hil_bench_realtime_no_fc_measures_the_bench_alone_and_leaves_no_peer():
    import subprocess
    import sys
    from pathlib import Path
    r = subprocess.run([sys.executable, "-m", "hil.cli", "bench", "--realtime", "--no-fc", "--seconds", "1"],
                       cwd=Path(__file__).resolve().parent.parent, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    keys = [kv.split("=")[0] for kv in lines[-1].split()]
    assert keys == ["bench_cpu_us", "period_err_p99_ms", "floor_p99_ms"]
    assert float(lines[-1].split()[0].split("=")[1]) > 0  # the bench did work in its periods
    assert "400 periods" in r.stdout  # 1 s at 400 Hz, each one answered by the peer
    left = subprocess.run(["pgrep", "-f", "hil.cli.echo_peer"], capture_output=True, text=True).stdout.split()
    assert not left, f"echo peers left behind: {left}"
    bad = subprocess.run([sys.executable, "-m", "hil.cli", "bench", "--no-fc"], capture_output=True, text=True,
                         timeout=60, cwd=Path(__file__).resolve().parent.parent)
    assert bad.returncode == 2 and "--no-fc measures the bench alone in real time" in bad.stderr


def test_a_restarted_fc_in_real_time_boots_while_the_sim_runs_on(make_bench):
    b = make_bench("rt_restart", fc="loopback:realtime", stall_timeout_s=LENIENT_STALL_S)
    b.hold_at_pitch(0.0)
    b.run_for(0.5)
    pid = b.target.proc.pid
    b.inject(FcRestart(0.2))
    t0 = b.physics.time_s
    b.run_until(lambda: b.life.up, 10.0, "the restarted FC heard")
    boot_s = b.physics.time_s - t0  # sim time is wall time: the kill, 0.2 s, and the new process's start-up
    assert 0.2 <= boot_s < 8.0 and b.target.proc.pid != pid and b.target.health() is None
    replies = len(b.pacing.rtt_s)
    b.run_for(0.5)
    assert len(b.pacing.rtt_s) - replies > 0.8 * 200  # the new FC answers (no stall, no lost link)
    assert b.vehicle.mode == 0 and not b.vehicle.armed  # booted in IDLE, disarmed
    b.close()
    from hil.record.runfile import read_run
    ev = [e for e in read_run(b.mcap_path).events if e["event"] == "fc_restarted"]
    assert len(ev) == 1 and ev[0]["boot_wall_s"] >= 0.0
