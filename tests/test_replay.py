"""Power scenarios and replays: the paper's mission I-VI through the bench, its recording
replayed (identical, then with another battery), a bench tlog turned into a scenario, and
what a broken scenario file says."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from hil.scenario.scenario import load_scenario
from hil.record.tlog import read_tlog, scenario_from_tlog
from sim_server.vehicle import DEFAULT_VEHICLE, ConfigError

ROOT = Path(__file__).resolve().parent.parent
MISSION = ROOT / "fixtures" / "scenarios" / "paper_mission.yaml"
TLOG = ROOT / "fixtures" / "recorded" / "ground_drive.tlog"


def _hil(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "hil.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=900, cwd=cwd)


def _hil_both(args_a, args_b):
    """Two independent runs side by side (each is its own bench, FC and hub on free ports):
    the replay test's two half-minute replays take the time of one on two cores."""
    procs = [subprocess.Popen([sys.executable, "-m", "hil.cli", *map(str, a)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, cwd=ROOT) for a in (args_a, args_b)]
    out = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=900)
        out.append(subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr))
    return out


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    out = tmp_path_factory.mktemp("mission")
    r = _hil("replay", MISSION, "--fc", "loopback", "--out", out)
    return r, out / "paper_mission"


def test_paper_mission_ground_below_decoupled_below_aerial(mission):
    r, out = mission
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    doc = json.loads((out / "power.json").read_text())
    by = {p["name"]: p for p in doc["phases"]}
    assert [p["name"] for p in doc["phases"]][:3] == ["I", "II", "III"] and not doc["expectations_failed"]
    assert by["II"]["mean_power_w"] < by["V"]["mean_power_w"] < by["III"]["mean_power_w"]
    assert 520 <= by["III"]["mean_power_w"] <= 700  # hovering above 0.5 m: the momentum-theory band
    assert by["III"]["mode"] == "AERIAL" and by["II"]["mode"] == "GROUND" and by["V"]["mode"] == "DECOUPLED"
    assert by["VIb"]["mode"] == "IDLE"
    for p in doc["phases"]:
        assert p["energy_wh"] == pytest.approx(p["mean_power_w"] * p["duration_s"] / 3600, rel=0.02)
        assert p["min_voltage_v"] < 25.2 and p["charge_mah"] > 0
    assert doc["endurance_min_by_mode"]["GROUND"] > doc["endurance_min_by_mode"]["AERIAL"]
    rows = (out / "power.csv").read_text().splitlines()
    assert rows[0].startswith("name,label,mode") and len(rows) == 1 + len(doc["phases"])
    page = (out / "report.html").read_text()
    assert "data:image/png;base64," in page and "Expectations" in page
    assert "endurance in GROUND" in r.stdout


def test_replaying_the_recording_reproduces_each_phase_and_shows_a_change(mission, tmp_path):
    _, out = mission
    # the same parameters, and a worn pack (four times the internal resistance) with the same sticks
    worn = tmp_path / "worn.toml"
    worn.write_text(DEFAULT_VEHICLE.read_text().replace("internal_resistance_ohm = 0.025", "internal_resistance_ohm = 0.1"))
    # the worn pack only up to the hover, where its sag shows (`--until`)
    same, changed = _hil_both(("replay", out / "run.mcap", "--out", tmp_path / "same"),
                              ("replay", out / "run.mcap", "--out", tmp_path / "worn", "--vehicle", worn, "--until", "III"))
    assert same.returncode == 0, same.stdout[-3000:] + same.stderr[-2000:]
    doc = json.loads((tmp_path / "same" / "paper_mission" / "power.json").read_text())
    original = {o["name"]: o for o in doc["original"]}
    for p in doc["phases"]:
        o = original[p["name"]]
        assert p["energy_wh"] == pytest.approx(o["energy_wh"], rel=0.01), p["name"]  # within 1 %
    mission_modes = [p["mode"] for p in json.loads((out / "power.json").read_text())["phases"]]
    assert [p["mode"] for p in doc["phases"]] == mission_modes  # each phase's mode at its end, as the mission had it
    assert changed.returncode == 0, changed.stdout[-3000:]
    doc2 = json.loads((tmp_path / "worn" / "paper_mission" / "power.json").read_text())
    by2 = {p["name"]: p for p in doc2["phases"]}
    assert list(by2) == ["I", "II", "III"] and [o["name"] for o in doc2["original"]] == ["I", "II", "III"]
    assert by2["III"]["duration_s"] == pytest.approx(original["III"]["duration_s"], abs=0.01)  # the whole of III
    assert doc2["original"][2] == original["III"]  # the original's III, as the whole replay has it
    assert by2["III"]["min_voltage_v"] < original["III"]["min_voltage_v"] - 1.0  # the sag shows
    assert abs(by2["III"]["energy_wh"] / original["III"]["energy_wh"] - 1) > 0.01  # and the table shows it
    assert "original Wh" in changed.stdout and "%" in changed.stdout


def test_replaying_until_a_phase_the_recording_lacks_is_one_line(mission, tmp_path):
    _, out = mission
    r = _hil("replay", out / "run.mcap", "--until", "VII", "--out", tmp_path / "o")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert "--until" in r.stderr and "no phase 'VII'" in r.stderr and "I, II, III" in r.stderr


def test_a_bench_tlog_becomes_a_scenario_that_runs(tmp_path):
    types = {m.get_type() for _, m in read_tlog(TLOG)}
    assert {"MANUAL_CONTROL", "COMMAND_LONG", "HEARTBEAT", "ATTITUDE"} <= types  # both directions of the GCS link
    sc = scenario_from_tlog(TLOG, start_held=True)
    phases = sc["phases"]
    assert [p.get("mode") for p in phases if "mode" in p] == ["GROUND"]
    assert sum(1 for p in phases if p.get("arm")) == 1 and phases[-1].get("disarm")
    drive = [p for p in phases if p["sticks"]["pitch"] == 0.4]
    turn = [p for p in phases if p["sticks"]["yaw"] == 0.5]
    assert len(drive) == 1 and drive[0]["duration_s"] == pytest.approx(2.0, abs=0.01)  # as the script drove
    assert len(turn) == 1 and turn[0]["duration_s"] == pytest.approx(1.0, abs=0.01)
    assert sum(p["duration_s"] for p in phases) == pytest.approx(6.9, abs=0.05)
    path = tmp_path / "from_tlog.yaml"
    path.write_text(yaml.safe_dump(sc, sort_keys=False))
    load_scenario(path)  # a valid scenario file
    r = _hil("replay", TLOG, "--start-held", "--out", tmp_path / "run")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    doc = json.loads((tmp_path / "run" / "ground_drive" / "power.json").read_text())
    assert [p["mode"] for p in doc["phases"]][-1] == "GROUND" and len(doc["phases"]) == len(phases)


@pytest.mark.parametrize("text, field", [
    ("name: x\nphases: [{name: a}]\n", "phases[0]"),
    ("name: x\nphases: [{name: a, duration_s: 1, mode: HOVER}]\n", "phases[0].mode"),
    ("name: x\nphases: [{name: a, duration_s: 1, sticks: {throttl: 0.5}}]\n", "phases[0].sticks.throttl"),
    ("name: x\nphases: [{name: a, duration_s: 1}]\nexpect: {order: [a, b]}\n", "expect.order"),
    ("name: x\nphases: [{name: a, duration_s: 1, colour: red}]\n", "phases[0].colour"),
    ("name: [x\n", "<syntax>"),
])
def test_a_broken_scenario_names_file_field_and_reason(tmp_path, text, field):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_scenario(p)
    assert str(p) in str(e.value) and field in str(e.value)


def test_hil_replay_of_a_broken_scenario_is_one_line(tmp_path):
    """The command line's side of the above: any ConfigError becomes one line and exit code 2."""
    p = tmp_path / "bad.yaml"
    p.write_text("name: x\nphases: [{name: a, duration_s: 1, sticks: {throttl: 0.5}}]\n")
    r = _hil("replay", p, "--out", tmp_path / "o")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "phases[0].sticks.throttl" in r.stderr
    assert str(p) in r.stderr and "Traceback" not in r.stderr
