"""Hostile input: the bench's receive paths fuzzed (hypothesis, a bounded run here; a longer
one with HYPOTHESIS_PROFILE=long), and a 1 %-corrupted HIL stream through a real pty."""
import math
import os
import random
import struct
import tempfile
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.can import dronecan_codec as dc
from bridges.faults import FaultStats, corrupt_bytes
from bridges.link import PtyLink
from ci.fc import FlightController
from ci.params import ParamStore
from hil.scenario.scenario import load_scenario
from sim_server.vehicle import DEFAULT_VEHICLE, ConfigError, load_vehicle

from conftest import LENIENT_STALL_S

settings.register_profile("ci", max_examples=150, deadline=None,
                          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
settings.register_profile("long", max_examples=20_000, deadline=None,
                          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def _fc_frames(n: int) -> tuple[list[bytes], bytes]:
    """What an FC sends: n HIL_ACTUATOR_CONTROLS with a HEARTBEAT every 100, packed by pymavlink."""
    fc = mavlink.MAVLink(None, hil.FC_SYSTEM_ID, hil.FC_COMPONENT_ID)
    frames = []
    for k in range(n):
        if k % 100 == 0:
            frames.append(bytes(hil.heartbeat(mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_GENERIC, 0, 1, 4).pack(fc)))
        controls = [math.sin(0.01 * k + i) for i in range(6)] + [0.0] * 10
        frames.append(bytes(hil.hil_actuator_controls(k * 2500, controls, 0xA1, True).pack(fc)))
    return frames, b"".join(frames)


def _through_pty(stream: bytes) -> tuple[list[bytes], hil.LinkStats]:
    """Write a byte stream into a real pty's far end; the bench's endpoint reads the near end."""
    link = PtyLink()
    ep = hil.MavlinkEndpoint(link, hil.SIM_SYSTEM_ID, hil.SIM_COMPONENT_ID)
    got = []
    try:
        for i in range(0, len(stream), 1024):
            os.write(link._slave_fd, stream[i:i + 1024])
            got += [f.raw for f in ep.receive(0.05)]
        while True:
            more = ep.receive(0.05)
            if not more and not link.read(0.0):
                break
            got += [f.raw for f in more]
    finally:
        link.close()
    return got, ep.stats


def test_one_percent_corruption_delivers_every_intact_frame_and_counts_the_bad():
    frames, stream = _fc_frames(5000)
    stats = FaultStats()
    bad_stream = corrupt_bytes(stream, 0.01, random.Random(7), stats)
    hit = set(stats.corrupted_offsets)
    intact, pos = [], 0
    for f in frames:
        if not any(o in hit for o in range(pos, pos + len(f))):
            intact.append(f)
        pos += len(f)
    got, ls = _through_pty(bad_stream)
    delivered_intact = [g for g in got if g in set(intact)]
    false_accepts = [g for g in got if g not in set(frames)]
    ratio = len(delivered_intact) / len(intact)
    print(f"\n1 % byte corruption: {len(frames)} frames sent, {len(intact)} intact, {len(delivered_intact)} delivered "
          f"(delivered/intact {ratio:.4f}, delivered/sent {len(got) / len(frames):.4f}), {ls.bad_frames} bad pieces, "
          f"{ls.bad_bytes} bad bytes counted")
    assert not false_accepts  # the CRC kept every damaged frame out
    assert ratio == 1.0, f"only {ratio:.4f} of the intact frames got through"
    # every byte is accounted for: in a delivered frame, or counted as bad data
    assert ls.bad_bytes + sum(len(g) for g in got) == len(stream) and ls.bad_frames > 0


@given(st.binary(min_size=0, max_size=600))
def test_mavlink_receive_and_fc_dispatch_survive_any_bytes(data):
    """Random bytes into pymavlink's robust parser and whatever decodes into the FC's dispatch."""
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    fc = FlightController(ParamStore.defaults())
    for m in mav.parse_buffer(data) or ():
        if m.get_type() != "BAD_DATA":
            fc.handle(m)


@given(st.integers(0, 600), st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=7, max_size=7),
       st.integers(-32768, 32767), st.integers(-32768, 32767), st.text(max_size=20), st.floats(width=32))
def test_fc_handles_hostile_command_stick_and_param_values(cmd, params, x, z, name, value):
    fc = FlightController(ParamStore.defaults())
    for m in (mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *params),
              mavlink.MAVLink_manual_control_message(1, x, x, z, z, 0),
              mavlink.MAVLink_param_set_message(1, 1, name.encode()[:16], value, mavlink.MAV_PARAM_TYPE_REAL32),
              mavlink.MAVLink_param_request_read_message(1, 1, name.encode()[:16], -1)):
        fc.handle(mavlink.MAVLink(None).decode(bytearray(m.pack(mavlink.MAVLink(None, 255, 190)))))
    assert all(0.0 <= fc.sticks[k] <= 1.0 or -1.0 <= fc.sticks[k] <= 1.0 for k in fc.sticks)
    assert not any(math.isnan(getattr(fc.params, n)) for n in ("GND_KP", "AIR_RLL_P")) or math.isnan(value)


@given(st.lists(st.tuples(st.integers(0, (1 << 29) - 1), st.binary(max_size=8), st.booleans()), max_size=60))
def test_dronecan_reassembly_survives_any_frames(frames):
    codec = dc.DroneCanCodec(10)
    for can_id, data, err in frames:
        codec.feed(can.Message(arbitration_id=can_id, data=data, is_extended_id=True, is_error_frame=err))
    s = codec.stats
    # every frame is counted once, as an error frame or a data frame, and none is taken for a
    # transfer it cannot be: a transfer needs at least its tail byte
    assert s.error_frames == sum(err for _, _, err in frames)
    assert s.frames_rx == len(frames) - s.error_frames
    assert s.transfers_rx <= sum(1 for _, d, err in frames if d and not err)


@pytest.fixture(scope="module")
def sitl_server():
    from sim_server.plant import Plant
    from hil.targets.sitl_json import DEFAULT_SERVO_MAP, SitlJsonServer
    from sim_server.vehicle import load_outputs
    srv = SitlJsonServer(Plant(load_vehicle(DEFAULT_VEHICLE), 1), load_outputs(DEFAULT_SERVO_MAP), port=0)
    yield srv
    srv.close()


@given(st.one_of(st.binary(max_size=100),
                 st.builds(lambda pwm, fc: struct.pack("<HHI16H", 18458, 400, fc, *pwm),
                           st.lists(st.integers(0, 65535), min_size=16, max_size=16), st.integers(0, 2 ** 32 - 1))))
def test_sitl_json_servo_packets_survive_anything(sitl_server, data):
    reply = sitl_server.handle(data)
    assert reply is None or reply.endswith(b"\n")


_YAML_BITS = st.sampled_from(["name: x\n", "phases:\n", "  - name: a\n", "    duration_s: 1\n", "    mode: GROUND\n",
                              "    sticks: {throttle: [0, 1]}\n", "    until: {pitch_deg: [1]}\n", "expect: {order: [a]}\n",
                              "start: {pitch_deg: nan}\n", "  - 3\n", "]]\n", "    duration_s: -1\n", ": :\n",
                              "    pilot: {altitude_m: x}\n", "\t\n"])


@given(st.lists(_YAML_BITS, max_size=12))
def test_scenario_loader_says_config_error_or_loads(parts):
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "s.yaml"
        p.write_text("".join(parts))
        try:
            load_scenario(p)
        except ConfigError as exc:
            assert str(p) in str(exc)


_TOML = DEFAULT_VEHICLE.read_text().splitlines()


@given(st.integers(0, len(_TOML) - 1), st.sampled_from(["-1", "\"x\"", "[1, 2]", "nan", "1e400", "0", "{}", "true"]))
def test_vehicle_loader_says_config_error_or_loads(line, value):
    lines = list(_TOML)
    if "=" not in lines[line] or lines[line].lstrip().startswith("#"):
        return
    key = lines[line].split("=", 1)[0]
    lines[line] = f"{key}= {value}"
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "v.toml"
        p.write_text("\n".join(lines) + "\n")
        try:
            load_vehicle(p)
        except ConfigError as exc:
            assert str(p) in str(exc)


def test_a_corrupted_hil_link_in_real_time_is_survived_and_counted(make_bench):
    """The emulated FC in real time behind a link that corrupts 1 % of the bytes it delivers:
    the bench keeps running on the intact replies and counts the bad data."""
    from bridges.faults import LinkFaults
    from hil.plans.pilot import stand_up_and_arm
    b = make_bench("faulty", fc="loopback:realtime", stall_timeout_s=LENIENT_STALL_S, hil_link_faults=LinkFaults(corrupt=0.01, directions=("rx",)))
    stand_up_and_arm(b, pitch_deg=-20.0)
    b.run_for(1.0)
    st, fst = b.fc.endpoint.stats, b.fc.faulty["hil"].stats
    assert fst.bytes_corrupted > 100 and st.bad_frames > 0 and st.bad_bytes > 0
    assert st.frames_rx > 0.3 * b.timing.cycles  # about 40 % of the 60-byte replies arrive whole
    assert abs(math.degrees(b.physics.pitch_rad())) < 10  # still balancing on the intact ones


def test_link_faults_reorder_duplicate_and_delay_on_real_sockets():
    import time as _time
    from bridges.faults import FaultyLink, LinkFaults
    from bridges.link import open_link
    rx = open_link("udpin:127.0.0.1:0")
    tx = FaultyLink(open_link(f"udpout:127.0.0.1:{rx.port}"), LinkFaults(reorder=1.0, directions=("tx",)), seed=3)
    try:
        tx.write(b"one")    # held back
        tx.write(b"two")    # goes, then the held one
        got = [rx.read(1.0), rx.read(1.0)]
        assert got == [b"two", b"one"] and tx.stats.chunks_reordered == 1
        tx.faults = LinkFaults(duplicate=1.0, directions=("tx",))
        tx.write(b"x")
        assert [rx.read(1.0), rx.read(1.0)] == [b"x", b"x"]
        # latency on what a link receives: the bytes come, but 50 ms later, and in order
        slow = FaultyLink(rx, LinkFaults(latency_s=0.05, jitter_s=0.02, directions=("rx",)), seed=4)
        tx.faults = LinkFaults()
        t0 = _time.monotonic()
        tx.write(b"a")
        tx.write(b"b")
        first = slow.read(1.0)
        waited = _time.monotonic() - t0
        rest = first + (slow.read(1.0) if first == b"a" else b"")
        assert rest == b"ab" and 0.05 <= waited < 0.5
    finally:
        tx.close()
        rx.close()


def test_real_time_with_link_latency_and_jitter_still_balances(make_bench):
    """2 ms (+0-1 ms jitter) on every reply in real time, inside the bench (after the native
    reader's stamp, so the wire's round trip is unchanged): every reply reaches the bench after
    its 0.5 ms window, so each period goes on with an older command, and the balance loop copes."""
    from bridges.faults import LinkFaults
    from hil.plans.pilot import stand_up_and_arm
    b = make_bench("latency", fc="loopback:realtime", stall_timeout_s=LENIENT_STALL_S,
                   hil_link_faults=LinkFaults(latency_s=0.002, jitter_s=0.001, directions=("rx",)))
    stand_up_and_arm(b, pitch_deg=-20.0)
    b.run_for(2.0)
    stale0, n0 = b.pacing.stale_commands, len(b.pacing.errors_s)
    b.run_for(1.0)
    assert b.fc.faulty["hil"].stats.chunks_delayed > 100
    periods = len(b.pacing.errors_s) - n0
    assert b.pacing.stale_commands - stale0 == periods  # a delay longer than the window: never this period's
    assert abs(math.degrees(b.physics.pitch_rad())) < 10
