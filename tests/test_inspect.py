"""Inspecting a run: the decoded and Foxglove channels of run.mcap, its metadata, `rerun mcap
convert` of it, `hil view` to an .rrd read back, and the HTML report's plot (the page itself:
tests/test_cli_and_report.py)."""
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Log_pb2 import Log
from mcap.reader import make_reader

from bridges.mavlink_hil import Mode
from hil.plans.pilot import stand_up_and_arm
from hil.record.runfile import read_run

RERUN = str(Path(sys.executable).with_name("rerun"))


def _rerun(tmp_path, *args):
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "xdg"))
    subprocess.run([RERUN, "analytics", "disable"], env=env, capture_output=True, timeout=60)
    return subprocess.run([RERUN, *args], env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A short ground run with sticks and a mode change, recorded."""
    from hil.bench.bench import Bench, BenchConfig
    out = tmp_path_factory.mktemp("inspect")
    b = Bench(BenchConfig(out_dir=out, plan="inspect_probe")).start()
    try:
        stand_up_and_arm(b, pitch_deg=-20.0)
        b.vehicle.set_sticks(pitch=0.3)
        b.run_for(1.0)
        b.event("measurement", name="probe_pitch_deg", value=1.0, unit="deg", low=-5.0, high=5.0, passed=True)
    finally:
        b.close()
    return b


def test_the_run_reader_splits_chunks_as_the_mcap_library_does_whole_and_cut_off(recorded, tmp_path):
    """hil.record.runfile splits a chunk's message records itself (the library's per-record parsing was
    most of a report's time): every topic's messages, in order, as the library reads them; and a
    file cut mid-chunk yields what the library yields before it gives up."""
    from mcap.reader import NonSeekingReader
    from hil.record.runfile import iter_messages

    def library(path):
        got = []
        with open(path, "rb") as f:
            try:
                for _, ch, m in NonSeekingReader(f).iter_messages(log_time_order=False):
                    got.append((ch.topic, m.log_time, bytes(m.data)))
            except Exception:
                pass
        return got

    whole = library(recorded.mcap_path)
    topics = {t for t, _, _ in whole}
    assert len(topics) >= 10 and list(iter_messages(recorded.mcap_path, topics)) == whole
    assert [m for m in whole if m[0] == "/tf"] == list(iter_messages(recorded.mcap_path, ["/tf"]))
    data = recorded.mcap_path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) * 2 // 3])
    prefix = library(cut)
    assert 0 < len(prefix) < len(whole) and list(iter_messages(cut, topics)) == prefix
    assert read_run(cut).truncated


def test_decoded_channels_and_foxglove_schemas(recorded):
    b = recorded
    with open(b.mcap_path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values() if ch.schema_id}
        tf = [FrameTransforms.FromString(m.data) for _, ch, m in reader.iter_messages(topics=["/tf"])]
    with open(b.mcap_path, "rb") as f:
        logs = [Log.FromString(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/hil/log"])]
    assert schemas["/tf"] == "foxglove.FrameTransforms" and schemas["/hil/log"] == "foxglove.Log"
    # 100 Hz of transforms: the chassis in the world, the pods and wheels on the chassis
    periods = b.timing.cycles
    assert abs(len(tf) - periods / 4) <= 1
    frames = {(t.parent_frame_id, t.child_frame_id) for t in tf[-1].transforms}
    assert frames == {("world", "base_link"), *(("base_link", n) for n in
                                                ("tilt_left", "tilt_right", "wheel_left", "wheel_right"))}
    last = tf[-1].transforms[0]
    q = (last.rotation.w, last.rotation.x, last.rotation.y, last.rotation.z)
    assert abs(sum(v * v for v in q) - 1) < 1e-9 and last.timestamp.ToNanoseconds() > 0
    assert any("Mode GROUND" in entry.message for entry in logs)  # the FC's STATUSTEXT
    assert any(entry.message.startswith("measurement") for entry in logs)
    run = read_run(b.mcap_path)
    fc, sp, st, se = (run.columns[k] for k in ("fc_state", "setpoints", "sticks", "sensors"))
    assert len(se["time_s"]) == periods and se["accel_frd_m_s2"].shape == (periods, 3)
    sim_s = b.physics.time_s
    assert abs(len(fc["time_s"]) - 10 * sim_s) <= 2 and abs(len(sp["time_s"]) - 10 * sim_s) <= 2  # 10 Hz telemetry
    assert fc["mode"][-1] == Mode.GROUND and fc["armed"][-1] == 1.0
    # the FC's estimate agrees with the truth at the end (balancing, within a few degrees)
    assert abs(fc["theta_rad"][-1] - run.series("ground_truth", "pitch_rad")[-1]) < math.radians(3)
    assert st["pitch"][-1] == pytest.approx(0.3) and st["throttle"][-1] == 0.0
    # the ground speed loop asks for a forward lean to drive forward
    assert sp["theta_rad"][-1] > 0


def test_metadata_and_vehicle_attachment(recorded):
    run = read_run(recorded.mcap_path)
    meta = run.metadata
    assert meta["run"]["plan"] == "inspect_probe" and meta["run"]["fc"] == "loopback"
    assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?|unknown", meta["run"]["git_revision"])
    assert meta["versions"]["mujoco"] != "not installed" and "python" in meta["versions"]
    assert meta["vehicle"]["vehicle.mass_total_kg"] == "2.78"
    assert b"mass_total_kg" in run.attachments["vehicle.toml"]


def test_rerun_mcap_convert_yields_the_transforms(recorded, tmp_path):
    out = tmp_path / "converted.rrd"
    r = _rerun(tmp_path, "mcap", "convert", str(recorded.mcap_path), "-o", str(out))
    assert r.returncode == 0, r.stderr
    from rerun.chunk import RrdReader
    components = {}
    for chunk in RrdReader(out).stream():
        components.setdefault(chunk.entity_path, set()).update(f.name for f in chunk.to_record_batch().schema)
    assert {"Transform3D:translation", "Transform3D:quaternion", "Transform3D:child_frame"} <= components["/tf"]
    assert "TextLog:text" in components["/hil/log"]


def test_hil_view_writes_a_verified_rrd_whose_rows_match_the_mcap(recorded, tmp_path):
    out = tmp_path / "view.rrd"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "view", str(recorded.mcap_path), "-o", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert out.with_suffix(".rbl").exists()  # the saved blueprint
    v = _rerun(tmp_path, "rrd", "verify", str(out))
    assert v.returncode == 0, v.stderr
    from rerun.chunk import RrdReader
    rows, static = {}, set()
    reader = RrdReader(out)
    for chunk in reader.stream():
        if chunk.is_static:
            static.add(chunk.entity_path)
        else:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert reader.blueprints(), "the blueprint travels in the .rrd"
    run = read_run(recorded.mcap_path)
    n_truth = run.counts["/sim/ground_truth"]
    for entity in ("/world/robot", "/world/robot/tilt_left", "/world/robot/wheel_right", "/attitude/theta_deg/truth",
                   "/actuators/thrust_n/left", "/wheels/torque_nm/right", "/position/altitude_m"):
        assert rows[entity] == n_truth, entity
    assert rows["/attitude/theta_deg/fc"] == rows["/fc/mode"] == run.counts["/fc/state"]
    assert rows["/attitude/theta_deg/setpoint"] == run.counts["/fc/setpoints"]
    assert rows["/pilot/sticks/pitch"] == run.counts["/pilot/sticks"]
    assert rows["/log/all"] == run.counts["/hil/log"]
    assert rows["/log/measurements"] == 1 and rows["/log/modes"] == 2  # IDLE, then GROUND
    assert {"/world/robot/chassis", "/world/robot/wheel_left/wheel_left"} <= static  # drawn from the MJCF


def test_the_axle_tilt_is_roll_when_upright_and_stays_defined_lying_down():
    """report.html plots the axle's tilt, not Euler roll: lying on its back (pitch -90 deg, the
    decoupled mode's start) Euler roll jumps by 180 deg from one period to the next."""
    import numpy as np
    from hil.record.runfile import axle_tilt_deg, roll_yaw_deg

    def quat(roll, pitch, yaw):  # Rz(yaw) Ry(pitch) Rx(roll), w x y z
        cr, sr, cp, sp, cy, sy = (f(a / 2) for a in (roll, pitch, yaw) for f in (np.cos, np.sin))
        return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                cr * cp * sy - sr * sp * cy]

    upright = np.array([quat(np.radians(r), np.radians(3.0), 0.4) for r in (-10.0, 0.0, 5.0)])
    assert np.allclose(axle_tilt_deg(upright), roll_yaw_deg(upright)[0], atol=0.05)
    # a small sideways wobble through pitch -90 deg: roll flips sign through 180, the axle does not
    lying = np.array([quat(0.002 * (-1) ** k, np.radians(-90.0 + 0.01 * (k - 3)), 0.3) for k in range(7)])
    assert np.ptp(np.abs(roll_yaw_deg(lying)[0])) > 90
    assert np.all(np.abs(axle_tilt_deg(lying)) < 0.2)
