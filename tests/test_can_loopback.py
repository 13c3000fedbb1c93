"""The servo and wheel commands the sim applies really come over CAN, and node loss is handled."""
import math

import pytest
from mcap.reader import make_reader

from bridges.can import dronecan_codec as dc
from bridges.mavlink_hil import Mode
from hil.record.recorder import proto_classes

from conftest import ground_scenario


def _applied_vs_hil(mcap_path):
    Applied = proto_classes()["ActuatorsApplied"]
    with open(mcap_path, "rb") as f:
        return [Applied.FromString(m.data) for _, ch, m in make_reader(f).iter_messages(topics=["/sim/actuators_applied"])]


@pytest.mark.parametrize("dtid, what", [(dc.DTID_RAW_COMMAND, "wheel"), (dc.DTID_ARRAY_COMMAND, "servo")])
def test_scaling_the_can_command_in_the_hub_scales_what_the_sim_applies(make_bench, dtid, what):
    b = make_bench(f"scaled_{what}", fc=f"loopback:hub_scale={dtid}:0.5")
    b.place_at_pitch(-math.pi / 2)
    b.run_for(1.2)
    b.vehicle.set_sticks(throttle=(-60 / 90 + 1) / 2, pitch=0.3)  # decoupled: tilts and wheels both busy
    b.vehicle.set_mode(Mode.DECOUPLED)
    b.vehicle.arm()
    b.run_for(1.0)
    b.close()
    rows = _applied_vs_hil(b.mcap_path)
    servo_range = b.params.servo.range_rad
    volt = b.params.wheel_motor.voltage_max_v
    checked = 0
    for a in rows[-200:]:
        # controls[] are what the FC put in HIL_ACTUATOR_CONTROLS; the applied values came from CAN
        if what == "wheel" and abs(a.controls[4]) > 0.05:
            assert a.wheel_voltage_v[0] == pytest.approx(0.5 * a.controls[4] * volt, abs=2e-3 * volt)
            checked += 1
        if what == "servo" and abs(a.controls[2]) > 0.05:
            assert a.tilt_rad[0] != pytest.approx(a.controls[2] * servo_range, abs=0.05)  # not what HIL said
            checked += 1
    assert checked > 50


def test_a_silent_wheel_node_is_reported_and_the_fc_disarms(make_bench):
    b = make_bench()
    ground_scenario(b, 1.0)
    assert b.vehicle.armed
    b.can.nodes.silence("wheel_left")
    t0 = b.physics.time_s
    b.run_until(lambda: any("CAN node 13 lost" in t for t in b.vehicle.status_texts), 5.0, "node-loss report")
    detect_s = b.physics.time_s - t0
    assert 1.0 <= detect_s <= 3.5  # CAN_NODE_TIMEOUT = 2 s after the last NodeStatus (sent at 1 Hz)
    b.run_for(0.05)
    assert not b.vehicle.armed


def test_can_frames_and_bus_statistics_are_recorded(make_bench):
    import json
    b = make_bench()
    ground_scenario(b, 2.0)
    b.close()
    with open(b.mcap_path, "rb") as f:
        msgs = [(ch.topic, m.data) for _, ch, m in make_reader(f).iter_messages()]
    rx = [d for t, d in msgs if t == "/can/frames/rx"]
    tx = [d for t, d in msgs if t == "/can/frames/tx"]
    stats = [json.loads(d) for t, d in msgs if t == "/can/stats"]
    assert len(rx) > 400 * 3 and len(tx) > 20
    ids = {int.from_bytes(d[:4], "little") & 0x1FFFFFFF for d in rx}
    assert any((i >> 8) & 0xFFFF == dc.DTID_RAW_COMMAND for i in ids)
    assert any((i >> 8) & 0xFFFF == dc.DTID_ARRAY_COMMAND for i in ids)
    assert len(stats) >= 3
    last = stats[-1]
    assert 500 < last["frames_rx_per_s"] < 1500  # RawCommand at 400 Hz + ArrayCommand at 200 Hz (2 frames)
    assert 0 < last["bus_load_pct"] < 100 and last["lost_transfers"] == 0 and last["bad_transfers"] == 0


def test_the_fc_learns_each_node_by_get_node_info(make_bench):
    b = make_bench()
    b.run_for(2.5)
    named = sorted(t for t in b.vehicle.status_texts if t.startswith("CAN node "))
    assert named == ["CAN node 11: doublebee.tilt_left", "CAN node 12: doublebee.tilt_right",
                     "CAN node 13: doublebee.wheel_left", "CAN node 14: doublebee.wheel_right"]


def test_real_actuator_mode_feeds_the_measured_servo_angle_into_the_sim(tmp_path):
    """A separate process plays the real left tilt servo; the bench does not emulate it."""
    import select
    import subprocess
    import sys
    import time
    from hil.bench.bench import Bench, BenchConfig
    b = Bench(BenchConfig(out_dir=tmp_path / "real", real_can_nodes=("tilt_left",))).start()
    player = None
    try:
        spec = ",".join(f"{k}={v}" for k, v in b.can.nodes.bus_kwargs.items())
        player = subprocess.Popen([sys.executable, "-m", "bridges.can.play_node", "--bus", spec, "--node-id", "11",
                                   "--actuator-id", "0", "--offset-rad", "0.3", "--seconds", "60"],
                                  stdout=subprocess.PIPE, text=True)
        # the player runs on the wall clock and the bench in sim time: step until it has sent its
        # first Status, however long a loaded machine takes to start it (the bench serves its CAN
        # hub as it steps, so the player's handshake goes on only while the bench runs)
        deadline = time.monotonic() + 120.0
        while not select.select([player.stdout], [], [], 0)[0] and time.monotonic() < deadline:
            assert player.poll() is None, f"play_node exited with {player.returncode} before it was on the bus"
            b.run_for(0.01)
        assert select.select([player.stdout], [], [], 0)[0], "play_node printed nothing in 120 s"
        assert player.stdout.readline().strip() == "on the bus"
        b.run_for(1.0)  # idle: the FC commands 0 tilt; the real servo reports 0 + 0.3 rad
        b.run_until(lambda: 0 in b.can.nodes.measured_tilt_rad, 5.0, "a Status from the real node")
        b.run_for(0.5)
        gt = b.plant.ground_truth()
        assert b.can.nodes.measured_tilt_rad[0] == pytest.approx(0.3, abs=0.02)
        assert gt.tilt_rad[0] == pytest.approx(0.3, abs=0.05)   # the sim follows the measurement
        assert gt.tilt_rad[1] == pytest.approx(0.0, abs=0.02)   # the emulated right servo follows the FC
    finally:
        if player is not None:
            player.terminate()
            player.wait(timeout=30)
        b.close()
