"""`hil run` end to end in a subprocess: exit codes, report.json and report.html, JUnit XML, MCAP per plan."""
import json
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _hil(*args, cwd=REPO):
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def test_hil_run_ground_recovery_writes_report_junit_html_and_mcap(tmp_path):
    r = _hil("run", "test_plans/ground_recovery", "--fc", "loopback", "--out", str(tmp_path))
    assert r.returncode == 0, r.stdout + r.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    (plan,) = report["plans"]
    assert plan["name"] == "ground_recovery" and plan["passed"] is True
    names = {m["name"]: m for m in plan["measurements"]}
    assert set(names) == {"settle_time_s", "overshoot_deg", "steady_pitch_rms_deg", "wheel_torque_buzz_rms_nm"}
    for m in names.values():
        assert set(m) == {"name", "value", "unit", "low", "high", "passed"}
    assert names["settle_time_s"]["high"] == 3.0 and names["steady_pitch_rms_deg"]["high"] == 3.0
    assert (tmp_path / "ground_recovery" / "run.mcap").stat().st_size > 10_000
    junit = (tmp_path / "junit.xml").read_text()
    assert "settle_time_s" in junit and 'failures="0"' in junit
    # the run's report.html and the plan's, and the plan's own JUnit with each measurement a property
    run = tmp_path / "ground_recovery"
    for page in (tmp_path / "report.html", run / "report.html"):
        text = page.read_text()
        assert text.count("data:image/png;base64,") == 1 and "settle_time_s" in text and "PASS" in text
        assert "http" not in text.replace("http-equiv", "")  # self-contained: nothing fetched
    suite = ET.parse(run / "junit.xml").getroot()
    assert suite.get("tests") == "1" and suite.get("failures") == "0"
    props = {p.get("name"): json.loads(p.get("value")) for p in suite.iter("property")}
    assert props["settle_time_s"]["passed"] and props["settle_time_s"]["unit"] == "s"


def test_a_measurement_out_of_limits_fails_the_plan_and_the_exit_code(tmp_path):
    plan = tmp_path / "test_too_strict.py"
    plan.write_text(textwrap.dedent("""
        import math
        from bridges.mavlink_hil import Mode

        def test_too_strict(bench, vehicle, measure):
            bench.hold_at_pitch(math.radians(-20))
            bench.run_for(0.1)
            # a real measurement with a limit it cannot meet: it is held at -20 deg
            measure("held_pitch_deg", math.degrees(bench.physics.pitch_rad()), "deg", low=-1.0, high=1.0)
            measure("sim_time_s", bench.physics.time_s, "s", low=0.05)
    """))
    out = tmp_path / "out"
    r = _hil("run", str(plan), "--out", str(out), "--no-traces")  # the plot: the ground_recovery test's
    assert r.returncode == 1, r.stdout + r.stderr
    assert "held_pitch_deg" in r.stdout and "FAIL" in r.stdout
    (rec,) = json.loads((out / "report.json").read_text())["plans"]
    assert rec["passed"] is False and rec["outcome"] == "failed"
    by_name = {m["name"]: m["passed"] for m in rec["measurements"]}
    assert by_name == {"held_pitch_deg": False, "sim_time_s": True}


def test_unknown_plan_and_unknown_fc_are_clear(tmp_path):
    r = _hil("run", "no_such_plan", "--out", str(tmp_path))
    assert r.returncode != 0 and "no plan 'no_such_plan'" in r.stderr
    r = _hil("run", "test_plans/ground_recovery", "--fc", "warp-drive", "--out", str(tmp_path))
    assert r.returncode != 0 and "unknown flight controller target" in r.stderr
    assert "Traceback" not in r.stdout + r.stderr


def test_a_broken_vehicle_file_is_one_line_naming_file_and_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((REPO / "fixtures/vehicles/doublebee.toml").read_text().replace("gear_ratio = 30.0", "gear_ratio = 'x'"))
    r = _hil("run", "test_plans/ground_recovery", "--vehicle", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode != 0
    assert f"{bad}: wheel_motor.gear_ratio: expected a number" in r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    r = _hil("bench", "--seconds", "1", "--vehicle", str(bad))
    assert r.returncode == 2 and r.stderr.strip() == f"hil: {bad}: wheel_motor.gear_ratio: expected a number, got 'x'"


def test_hil_bench_prints_the_lockstep_figures_beside_both_floors():
    r = _hil("bench", "--seconds", "1")
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.strip().splitlines()
    figures = dict(kv.split("=") for kv in lines[-1].split())
    assert list(figures) == ["rtf_full", "rtf_physics", "rtf_floor", "floor_ratio"]
    assert all(float(v) > 0 for v in figures.values())
    assert abs(float(figures["floor_ratio"]) - float(figures["rtf_full"]) / float(figures["rtf_floor"])) < 0.01
    spin = next(line for line in lines if "lockstep waits spin" in line)
    assert "rtf_floor_spin=" in spin and "floor_ratio_spin=" in spin
    assert "half right after the run and half at the end" in r.stdout
    assert "400 periods at 400 Hz" in r.stdout  # 1 s of sim, every period answered


def test_paper_table_comes_from_the_report():
    from hil.plans.paper_table import PAPER_CLAIMS, paper_table
    report = {"meta": {"fc": "loopback", "seed": 1}, "plans": [{"name": "ground_recovery", "measurements": [
        {"name": "settle_time_s", "value": 4.5, "unit": "s", "low": None, "high": 3.0, "passed": False},
        {"name": "overshoot_deg", "value": 1.5, "unit": "deg", "low": None, "high": 20.0, "passed": True}]}]}
    text = paper_table(report, "r.json")
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| plan")]
    assert len(rows) == len(PAPER_CLAIMS)
    assert "| settle_time_s | 4.5 s | [-inf, 3] | FAIL |" in text
    assert "| overshoot_deg | 1.5 deg | [-inf, 20] | pass |" in text
    assert "| steady_pitch_rms_deg | not run |" in text


def test_plans_run_in_parallel_workers_reach_one_report(tmp_path):
    """`hil run --workers 2` (pytest-xdist): each worker's plan records reach the one report.json."""
    for name, high in (("held", 90.0), ("too_strict", 1.0)):
        (tmp_path / f"test_{name}.py").write_text(textwrap.dedent(f"""
            import math, os, pathlib

            def test_{name}(bench, vehicle, measure):
                pathlib.Path(__file__).with_suffix(".pid").write_text(str(os.getpid()))
                bench.hold_at_pitch(math.radians(-20))
                bench.run_for(0.1)
                measure("held_pitch_deg", abs(math.degrees(bench.physics.pitch_rad())), "deg", high={high})
        """))
    out = tmp_path / "out"
    r = _hil("run", str(tmp_path / "test_held.py"), str(tmp_path / "test_too_strict.py"), "--out", str(out),
             "--workers", "2", "--no-traces")
    assert r.returncode == 1, r.stdout + r.stderr
    pids = {(tmp_path / f"test_{n}.pid").read_text() for n in ("held", "too_strict")}
    assert len(pids) == 2  # two xdist workers, not one process
    report = json.loads((out / "report.json").read_text())
    by_name = {p["name"]: p for p in report["plans"]}
    assert set(by_name) == {"held", "too_strict"} and report["passed"] is False
    assert by_name["held"]["passed"] is True and by_name["too_strict"]["outcome"] == "failed"
    (m,) = by_name["held"]["measurements"]
    assert m["unit"] == "deg" and 19.0 < m["value"] < 21.0
    for name in by_name:
        assert (out / name / "run.mcap").stat().st_size > 1000 and (out / name / "junit.xml").exists()
