"""The ArduPilot SITL target (hil/targets/ardupilot.py) and its pacing (hil/bench/pacing.py SitlJsonPacing):
where the binary is looked for, bad options, SITL's frame rate against the bench's period, and
the real ArduCopter booting on the bench's physics, recorded like any run. The flights
themselves are plans: test_plans/test_ardupilot_*.py, `hil run --fc ardupilot-sitl`."""
import struct

import pytest

from hil.targets import ardupilot
from hil.targets.ardupilot import ArduPilotSitlFc, find_binary
from hil.targets.base import FcTargetError
from hil.targets.sitl_json import DEFAULT_SERVO_MAP, MAGIC_16, SitlJsonServer, SitlRateError
from sim_server.plant import Plant
from sim_server.vehicle import load_outputs, load_vehicle

BINARY, LOOKED = find_binary()
needs_sitl = pytest.mark.skipif(BINARY is None, reason="ArduPilot SITL binary not found; looked at: " + "; ".join(LOOKED))


def test_a_missing_binary_names_the_three_places_looked(tmp_path, monkeypatch):
    monkeypatch.setenv("ARDUPILOT_SITL", str(tmp_path / "env-arducopter"))
    monkeypatch.setattr(ardupilot, "SHARED_BINARY", tmp_path / "shared-arducopter")
    target = ArduPilotSitlFc(str(tmp_path / "given-arducopter"), tmp_path)
    why = target.unavailable()
    assert why is not None
    for place in ("--fc " + str(tmp_path / "given-arducopter"), "$ARDUPILOT_SITL " + str(tmp_path / "env-arducopter"),
                  "shared " + str(tmp_path / "shared-arducopter")):
        assert place in why
    with pytest.raises(FcTargetError, match="binary not found"):
        target.open()


def test_bad_target_options_are_refused_in_one_line(tmp_path):
    with pytest.raises(FcTargetError, match="unknown option 'rate'"):
        ArduPilotSitlFc("rate=5", tmp_path)
    with pytest.raises(FcTargetError, match="ardupilot-sitl:speedup=fast"):
        ArduPilotSitlFc("speedup=fast", tmp_path)
    with pytest.raises(FcTargetError, match="ATC_RAT_PIT_P=fast: not a number"):
        ArduPilotSitlFc("ATC_RAT_PIT_P=fast", tmp_path)


def test_ardupilot_parameters_on_the_target_spec_are_a_parameter_file_loaded_after_ours(tmp_path):
    """`ardupilot-sitl:NAME=VALUE` (a campaign's variant): a parm file SITL loads after its defaults
    and ours (`--defaults a,b,c`: the later file wins)."""
    t = ArduPilotSitlFc("ATC_RAT_PIT_P=0.12,MOT_SPIN_MIN=0.1", tmp_path)
    assert t.params == {"ATC_RAT_PIT_P": 0.12, "MOT_SPIN_MIN": 0.1}
    t.workdir.mkdir(parents=True)
    [path] = t._overrides()
    assert path.read_text() == "ATC_RAT_PIT_P 0.12\nMOT_SPIN_MIN 0.1\n"
    assert ArduPilotSitlFc("", tmp_path)._overrides() == []


def test_sitl_frames_must_divide_the_bench_period():
    srv = SitlJsonServer(Plant(load_vehicle(), seed=1), load_outputs(DEFAULT_SERVO_MAP), port=0, bench_rate_hz=400.0)
    pkt = struct.pack("<HHI16H", MAGIC_16, 1000, 0, *([1500] * 16))
    with pytest.raises(SitlRateError, match="1000 frames/s.*SIM_RATE_HZ to 1200"):
        srv.handle(pkt)
    assert srv.handle(struct.pack("<HHI16H", MAGIC_16, 1200, 1, *([1500] * 16))).startswith(b"\n{")
    srv.close()


@needs_sitl
def test_real_arducopter_boots_on_the_bench_and_is_recorded(make_bench):
    from hil.record.runfile import read_run
    bench = make_bench(fc="ardupilot-sitl")
    bench.stand(0.0)
    v = bench.vehicle
    bench.run_until(lambda: v.heartbeats > 0 and bench.time_s > 3.0, 30.0, "ArduPilot's HEARTBEAT, and its outputs")
    assert v.custom_mode == 0 and not v.armed          # STABILIZE, disarmed, as it boots
    assert bench.on_stand and abs(bench.plant.ground_truth().pitch_rad) < 0.01
    stats = bench.pacing.stats()
    # 1200 Hz frames: three a 400 Hz period, none lost; the first ~2 s are SITL's placeholders
    assert stats["frames"] == round(bench.time_s * 1200) and stats["lost"] == 0 and stats["duplicates"] == 0
    assert 0 < stats["placeholders"] < stats["frames"]
    bench.close()
    run = read_run(bench.mcap_path)
    assert run.counts["/sitl/servo"] == run.counts["/sitl/state"] == stats["frames"]
    assert run.counts["/sim/ground_truth"] == round(bench.time_s * 400)
    assert [e["event"] for e in run.events if e["event"].startswith("sitl")] == ["sitl_outputs_ready"]
    assert any(t.startswith("ArduPilot Ready") for t in v.status_texts)


@needs_sitl
def test_hil_bench_measures_sitl_speed_and_the_benchs_share_of_a_frame():
    from hil.cli.benchmark import format_sitl_report, run_sitl_benchmark
    r = run_sitl_benchmark(sim_s=1.0, speedups=(100,))
    row = r["rows"][0]
    assert row["frames"] == 1200                     # 1 s of sim at SIM_RATE_HZ 1200, none lost
    assert 0 < row["bench_us"] < row["frame_us"]     # the bench's handling is part of each frame's wall time
    assert abs(row["achieved"] - 1e6 / (1200 * row["frame_us"])) < 1e-6 * row["achieved"] + 1e-9
    assert row["variant"] == "json" and len(r["rows"]) == 1  # no can=: over JSON alone, once
    assert format_sitl_report(r).splitlines()[-1] == f"json_speedup_100={row['achieved']:.2f}"


@needs_sitl
def test_hil_serve_runs_ardupilot_in_real_time_with_no_ground_station_listening(tmp_path):
    from hil.record.runfile import read_run
    from hil.cli.serve import ServeConfig, serve
    from sim_server.stand import StandConfig
    lines: list[str] = []
    # nobody listens on the GCS ports: the router's writes meet ICMP port-unreachable, and go on
    cfg = ServeConfig(fc="ardupilot-sitl", out_dir=tmp_path / "serve", pitch_deg=0.0, seconds=2.0,
                      stand=StandConfig(), gcs_url="udpout:127.0.0.1:9", api_url="udpout:127.0.0.1:9")
    assert serve(cfg, say=lines.append) == 0
    assert "paced by SITL:" in lines[-1] and "0 lost, 0 duplicates" in lines[-1]
    run = read_run(tmp_path / "serve" / "run.mcap")
    periods = run.counts["/sim/ground_truth"]
    assert periods >= 800 and run.counts["/sitl/servo"] == 3 * periods  # 2 s at 400 Hz, three frames each
    assert f"paced by SITL: {3 * periods} frames" in lines[-1] and run.counts["/gcs/mavlink/rx"] > 0
