"""Same seed and same inputs give the same recording; the MCAP holds what docs/recording.md says."""
import hashlib
import time

from mcap.reader import make_reader
from pymavlink.dialects.v20 import common as mavlink

from hil import FcRestart
from hil.record.recorder import REALTIME_ONLY, TOPICS, proto_classes

from conftest import ground_scenario


def _messages(path):
    with open(path, "rb") as f:
        return [(ch.topic, m.log_time, m.sequence, m.data) for _, ch, m in make_reader(f).iter_messages()]


def _digest(messages):
    h = hashlib.sha256()
    for topic, t, seq, data in messages:
        h.update(f"{topic}|{t}|{seq}|".encode() + data)
    return h.hexdigest()


def _first_difference(a, b):
    """Where two recordings part: the topic and the first message that differs, for the failure message."""
    for topic in sorted({m[0] for m in a} | {m[0] for m in b}):
        x, y = [m for m in a if m[0] == topic], [m for m in b if m[0] == topic]
        for i, (p, q) in enumerate(zip(x, y)):
            if p != q:
                at = next((k for k, (u, v) in enumerate(zip(p[3], q[3])) if u != v), min(len(p[3]), len(q[3])))
                lo = max(0, at - 20)
                return (f"{topic} message {i}, byte {at}: {p[1:3]} ...{p[3][lo:at + 40]!r} vs "
                        f"{q[1:3]} ...{q[3][lo:at + 40]!r}")
        if len(x) != len(y):
            return f"{topic}: {len(x)} vs {len(y)} messages"
    return "no difference found"


def test_same_seed_same_recording_other_seed_other_recording(make_bench):
    runs, paths = {}, {}
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        b = make_bench(name, seed=seed)
        ground_scenario(b, 1.5)
        b.close()
        runs[name] = _messages(b.mcap_path)
        paths[name] = b.mcap_path
    assert len(runs["a"]) > 1000
    assert _digest(runs["a"]) == _digest(runs["b"]), _first_difference(runs["a"], runs["b"])
    # and the same metadata and attachments: nothing in them is wall-clock time
    from hil.record.runfile import read_run
    a, b = read_run(paths["a"]), read_run(paths["b"])
    assert a.metadata == b.metadata and a.attachments == b.attachments and a.metadata["run"]["seed"] == "5"
    assert _digest(runs["a"]) != _digest(runs["c"])


def test_recording_layout_and_contents(make_bench):
    b = make_bench()
    ground_scenario(b, 1.0)
    t_end_ns = round(b.physics.time_s * 1e9)
    periods = b.timing.cycles
    b.close()
    msgs = _messages(b.mcap_path)
    topics = {t for t, *_ in msgs}
    assert {spec[0] for key, spec in TOPICS.items() if key not in REALTIME_ONLY} <= topics
    # log_time is sim time: monotonic per topic and never beyond the end of the run
    for topic in topics:
        times = [t for tp, t, *_ in msgs if tp == topic]
        assert times == sorted(times) and times[-1] <= t_end_ns
    mav = mavlink.MAVLink(None, 1, 1)
    mav.robust_parsing = True
    tx = [m for tp, _, _, d in msgs if tp == "/hil/mavlink/tx" for m in mav.parse_buffer(d) or []]
    rx = [m for tp, _, _, d in msgs if tp == "/hil/mavlink/rx" for m in mav.parse_buffer(d) or []]
    assert not [m for m in tx + rx if m.get_type() == "BAD_DATA"]
    sensors = [m for m in tx if m.get_type() == "HIL_SENSOR"]
    replies = [m for m in rx if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
    assert periods >= round(2.2 / 0.0025)  # 1.2 s hold + 1.0 s, plus the periods waiting for acks
    assert len(sensors) == len(replies) == periods  # one each per control period
    assert [m.time_usec for m in sensors] == [m.time_usec for m in replies]  # lockstep: one reply per sample
    assert {"HEARTBEAT", "DISTANCE_SENSOR", "WHEEL_DISTANCE"} <= {m.get_type() for m in tx}
    assert "HEARTBEAT" in {m.get_type() for m in rx}
    # the pilot's side: commands and sticks out, acks and telemetry back, on the GCS link
    gcs_tx = [m for tp, _, _, d in msgs if tp == "/gcs/mavlink/tx" for m in mav.parse_buffer(d) or []]
    gcs_rx = [m for tp, _, _, d in msgs if tp == "/gcs/mavlink/rx" for m in mav.parse_buffer(d) or []]
    assert {"COMMAND_LONG", "MANUAL_CONTROL"} <= {m.get_type() for m in gcs_tx}
    assert {"HEARTBEAT", "COMMAND_ACK", "ATTITUDE", "SYS_STATUS", "EXTENDED_SYS_STATE",
            "SERVO_OUTPUT_RAW"} <= {m.get_type() for m in gcs_rx}
    GroundTruth = proto_classes()["GroundTruth"]
    truth = [GroundTruth.FromString(d) for tp, _, _, d in msgs if tp == "/sim/ground_truth"]
    assert len(truth) == len(sensors) and len(truth[0].quat_wxyz) == 4
    assert abs(truth[-1].pitch_rad) < 0.3 and truth[0].pitch_rad < -0.3  # held at -20 deg, then balancing
    Applied = proto_classes()["ActuatorsApplied"]
    applied = [Applied.FromString(d) for tp, _, _, d in msgs if tp == "/sim/actuators_applied"]
    assert len(applied) == len(replies)
    assert any(abs(a.wheel_voltage_v[0]) > 0.1 for a in applied)  # the FC drove the wheels


def test_an_fc_restart_loses_no_period_and_replays_the_same(make_bench):
    """The FC killed and booted again: every period is still recorded, nothing reaches the dead
    FC, the fault and the restart are on record, and the same seed gives the same recording."""
    runs = {}
    for name in ("a", "b"):
        b = make_bench(name, seed=3)
        if name == "b":
            time.sleep(1.2)  # a slow start (a loaded CI machine) must leave no trace in the recording
        b.hold_at_pitch(0.0)
        b.run_for(0.5)
        pid = b.target.proc.pid
        b.inject(FcRestart(0.3))
        b.run_for(0.6)
        assert b.target.proc.pid != pid and b.target.health() is None
        assert b.gcs.dropped_while_fc_down > 0  # the pilot's stick keep-alive went nowhere
        b.close()
        runs[name] = _messages(b.mcap_path)
    assert _digest(runs["a"]) == _digest(runs["b"]), _first_difference(runs["a"], runs["b"])
    msgs = runs["a"]
    gt = [t for topic, t, *_ in msgs if topic == "/sim/ground_truth"]
    assert len(gt) == round(1.1 / 0.0025) and set(b - a for a, b in zip(gt, gt[1:])) == {2_500_000}
    start = gt[0]  # the clock starts one period in (docs/wire.md)
    assert start == 2_500_000
    down = [t for topic, t, _, data in msgs if topic == "/hil/mavlink/tx" and start + 0.5e9 <= t < start + 0.8e9]
    assert not down  # no HIL frame written while the FC was gone
    after = [t for topic, t, *_ in msgs if topic == "/hil/mavlink/rx" and t >= start + 0.8e9]
    assert after and min(after) == start + 800_000_000  # the new FC answers from the period it is back
    from hil.record.runfile import read_run
    run = read_run(b.mcap_path)
    kinds = [(e["event"], e.get("target")) for e in run.events]
    assert ("fault", "fc") in kinds and ("fc_restarted", None) in kinds
