"""ArduPilot on DroneCAN (`--fc ardupilot-sitl,can=dronecan`, docs/can.md): the node map as data,
the bench's sensor and actuator nodes checked against the dronecan library on a python-can bus,
and real ArduCopter in its own network namespace driving them, everything on CAN recorded with
its source node. The flights are plans: test_plans/test_ardupilot_dronecan_*.py."""
import json
import math

import can
import dronecan
import pytest
from dronecan.transport import Frame, Transfer

from bridges.can import dronecan_codec as dc
from bridges.can.dsdl import dsdl_bytes
from devices.can_nodes import CanNodes
from devices.node_map import load_node_map
from devices.sensor_nodes import UTC_EPOCH_US
from devices.sensor_source import SensorSource
from hil.record.runfile import iter_messages
from hil.targets import netns
from hil.targets.ardupilot import DRONECAN_NODES, find_binary
from sim_server.faults import SensorFaults
from sim_server.gps import GpsModel
from sim_server.plant import Plant
from sim_server.vehicle import DEFAULT_VEHICLE, ConfigError, load_vehicle

uavcan = dronecan.uavcan
BINARY, LOOKED = find_binary()
WHY = ("ArduPilot SITL binary not found; looked at: " + "; ".join(LOOKED)) if BINARY is None else netns.unavailable()
needs_sitl_on_can = pytest.mark.skipif(WHY is not None, reason=WHY or "")


def test_the_ardupilot_node_map_puts_each_actuator_on_its_command():
    m = load_node_map(DRONECAN_NODES)
    by_name = {n.name: n for n in m.nodes}
    assert m.fc_node == 10 and len({n.node_id for n in m.nodes}) == len(m.nodes) == 8
    # ArduPilot's ArrayCommand ids are output numbers (SERVO3, SERVO4), RawCommand slots from output 1
    assert [(by_name[a].kind, by_name[a].output.index) for a in ("tilt_left", "tilt_right")] == [("servo", 3), ("servo", 4)]
    assert [(by_name[a].kind, by_name[a].output.index) for a in ("thrust_left", "thrust_right")] == [("esc", 0), ("esc", 1)]
    assert by_name["thrust_left"].output.unit(8191) == 1.0 and by_name["thrust_left"].output.unit(0) == 0.0
    assert {by_name[s].kind for s in ("gnss", "compass", "baro", "rangefinder")} == {"gnss", "compass", "baro", "rangefinder"}


@pytest.mark.parametrize("text, field", [
    ("fc_node = 10\n[nodes.tilt_left]\nnode = 10\ncommand = 'actuator'\nindex = 3\nrange = [-1, 1]\n", "nodes"),
    ("fc_node = 10\n[nodes.gnss]\nnode = 30\nsensor = 'lidar'\nrate_hz = 10\n", "nodes.gnss.sensor"),
    ("fc_node = 10\n[nodes.wing]\nnode = 30\ncommand = 'esc'\nindex = 0\nrange = [0, 8191]\n", "nodes.wing"),
    ("fc_node = 10\n[nodes.tilt_left]\nnode = 20\ncommand = 'actuator'\nindex = 3\nrange = [-1, 1]\n"
     "[nodes.tilt_right]\nnode = 21\ncommand = 'actuator'\nindex = 3\nrange = [-1, 1]\n", "nodes.tilt_right.index"),
    ("fc_node = 10\n[nodes.baro]\nnode = 32\nsensor = 'baro'\n", "nodes.baro.rate_hz"),
    ("fc_node = 300\n", "fc_node"),
])
def test_a_wrong_node_map_names_its_file_and_field(tmp_path, text, field):
    path = tmp_path / "nodes.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_node_map(path)
    assert err.value.field_name == field and str(path) in str(err.value)


@pytest.fixture
def buses():
    fc, nodes = (can.Bus(interface="virtual", channel="ardupilot-dronecan") for _ in range(2))
    yield fc, nodes
    fc.shutdown()
    nodes.shutdown()


def _nodes(bus):
    params = load_vehicle(DEFAULT_VEHICLE)
    plant = Plant(params, seed=1)
    plant.physics.place_on_wheels(0.0)
    m = load_node_map(DRONECAN_NODES)
    return plant, CanNodes(plant, bus, m.fc_node, m.nodes, sensors=SensorSource(plant, SensorFaults(1), GpsModel(params, 1)))


def _transfers(bus):
    """Every transfer on the bus, reassembled by the dronecan library (the reference) and decoded."""
    frames, out = [], []
    while (msg := bus.recv(0.0)) is not None:
        frames.append(msg)
    partial: dict = {}
    for msg in frames:
        key = (msg.arbitration_id, msg.data[-1] & 0x1F)
        partial.setdefault(key, []).append(msg)
        if msg.data[-1] & 0x40:
            t = Transfer()
            t.from_frames([Frame(m.arbitration_id, bytes(m.data)) for m in partial.pop(key)])
            out.append(t)
    return out


def test_the_sensor_nodes_say_what_the_plant_measures_at_their_rates(buses):
    fc, bus = buses
    plant, nodes = _nodes(bus)
    for t_us in range(0, 1_000_000, 2500):  # one second of 400 Hz periods
        nodes.publish(t_us)
    got = _transfers(fc)
    sources = {n.spec.name: n.spec.node_id for n in nodes.nodes}
    count = lambda name, dtype: sum(t.source_node_id == sources[name] and t.payload._type.full_name == dtype for t in got)
    assert count("gnss", "uavcan.equipment.gnss.Fix2") == 10 and count("gnss", "uavcan.equipment.gnss.Auxiliary") == 10
    assert count("compass", "uavcan.equipment.ahrs.MagneticFieldStrength2") == 50
    assert count("baro", "uavcan.equipment.air_data.StaticPressure") == 50
    assert count("baro", "uavcan.equipment.air_data.StaticTemperature") == 50
    assert count("rangefinder", "uavcan.equipment.range_sensor.Measurement") == 50
    assert all(count(n, "uavcan.protocol.NodeStatus") == 1 for n in sources)
    last = lambda dtype: [t.payload for t in got if t.payload._type.full_name == dtype][-1]
    fix, sent = last("uavcan.equipment.gnss.Fix2"), nodes.sensors.last_fix
    assert (fix.latitude_deg_1e8, fix.longitude_deg_1e8) == (round(sent.lat_deg * 1e8), round(sent.lon_deg * 1e8))
    assert fix.status == 3 and fix.sats_used == sent.satellites and len(fix.covariance) == 6
    assert fix.gnss_timestamp.usec == UTC_EPOCH_US + 900_000  # the last fix, at 0.9 s of sim time
    row = nodes.last_sensors.row
    assert last("uavcan.equipment.air_data.StaticPressure").static_pressure == pytest.approx(row[10] * 100.0, rel=1e-6)
    assert list(last("uavcan.equipment.ahrs.MagneticFieldStrength2").magnetic_field_ga) == pytest.approx(row[7:10], abs=1e-3)
    rng = last("uavcan.equipment.range_sensor.Measurement")
    assert rng.reading_type == 1 and rng.range == pytest.approx(row[13], abs=2e-3)  # float16


def _send(bus, payload, source=10):
    t = Transfer(transfer_id=0, source_node_id=source, payload=payload, transfer_priority=16, service_not_message=False)
    for f in t.to_frames():
        bus.send(can.Message(arbitration_id=f.message_id, data=bytes(f.bytes), is_extended_id=True))


def test_ardupilots_commands_drive_the_actuators_its_node_map_names(buses):
    fc, bus = buses
    plant, nodes = _nodes(bus)
    _send(fc, uavcan.equipment.actuator.ArrayCommand(commands=[
        uavcan.equipment.actuator.Command(actuator_id=3, command_type=0, command_value=0.25),
        uavcan.equipment.actuator.Command(actuator_id=4, command_type=0, command_value=-0.5)]))
    _send(fc, uavcan.equipment.esc.RawCommand(cmd=[8191, 4096]))
    _send(fc, uavcan.equipment.esc.RawCommand(cmd=[8191, 8191]), source=11)  # not the FC: not obeyed
    nodes.take_commands(1000, block=False)
    assert nodes.command["tilt_left"] == pytest.approx(0.25, abs=1e-3)  # float16 on the wire
    assert nodes.command["tilt_right"] == pytest.approx(-0.5, abs=1e-3)
    assert (nodes.command["thrust_left"], nodes.command["thrust_right"]) == (1.0, pytest.approx(4096 / 8191))
    assert nodes.rx_transfers == {"10:1010": 1, "10:1030": 1, "11:1030": 1}
    # an ESC that hears no command for its timeout stops, a servo holds its angle
    nodes.take_commands(1000 + round(plant.params.can.command_timeout_s * 1e6) + 1, block=False)
    assert nodes.command["thrust_left"] == 0.0 and nodes.command["tilt_left"] == pytest.approx(0.25, abs=1e-3)


@needs_sitl_on_can
def test_real_ardupilot_in_its_namespace_commands_the_nodes_and_every_frame_is_recorded(make_bench):
    b = make_bench("ardupilot_can", fc="ardupilot-sitl,can=dronecan,speedup=100")  # no flight: as fast as it goes
    assert "DroneCAN" in b.target.describe() and "namespace" in b.target.describe()
    b.stand(0.0)
    b.run_for(12.0)  # its outputs are ready after ~7 s of boot: ArrayCommand and RawCommand (zeros) flow
    ids = {n.spec.name: n.spec.node_id for n in b.can.nodes.nodes}
    b.close()
    codec, heard = dc.DroneCanCodec(0), {"rx": set(), "tx": set()}
    for topic, _, data in iter_messages(b.mcap_path, ["/can/frames/rx", "/can/frames/tx"]):
        can_id = int.from_bytes(data[:4], "little")
        r = codec.feed(can.Message(arbitration_id=can_id & 0x1FFFFFFF, data=data[4:], is_extended_id=True))
        if r is not None and not r.service:
            heard["rx" if topic.endswith("rx") else "tx"].add((r.source_node_id, dc.type_name(r.data_type_id)))
    assert {(10, "uavcan.equipment.actuator.ArrayCommand"), (10, "uavcan.equipment.esc.RawCommand")} <= heard["rx"]
    assert {(ids["thrust_left"], "uavcan.equipment.esc.Status"), (ids["tilt_left"], "uavcan.equipment.actuator.Status"),
            (ids["gnss"], "uavcan.equipment.gnss.Fix2"), (ids["compass"], "uavcan.equipment.ahrs.MagneticFieldStrength2"),
            (ids["baro"], "uavcan.equipment.air_data.StaticPressure")} <= heard["tx"]
    stats = [json.loads(d) for _, _, d in iter_messages(b.mcap_path, ["/can/stats"])]
    assert stats[-1]["rx_transfers_per_s"]["10:1030"] >= 300  # RawCommand every main loop (400 Hz)
    assert all(stats[-1]["node_frames_per_s"][name] > 0 for name in ids)
    assert sum(1 for _ in iter_messages(b.mcap_path, ["/sitl/servo"])) > 10_000  # SITL's servo packets: recorded too
    assert not math.isnan(stats[-1]["bus_load_pct"])


def test_a_node_without_an_id_asks_for_one_in_three_anonymous_parts():
    """devices/dna.py against the allocator's side written with the dronecan library's DSDL."""
    from devices.dna import DnaAllocatee
    uid = bytes(range(100, 116))
    node = DnaAllocatee(uid)
    assert node.frames(999_999) == []  # the spec's request period first
    parts, t = [], 1_000_000
    for echoed in (6, 12, 16):
        [frame] = node.frames(t)
        assert frame.arbitration_id & 0x7F == 0 and (frame.arbitration_id >> 8) & 0x3 == 1  # anonymous, type 1
        assert frame.data[-1] & 0xC0 == 0xC0  # a single-frame transfer
        msg = uavcan.protocol.dynamic_node_id.Allocation()
        msg._unpack(dronecan.transport.bits_from_bytes(bytes(frame.data[:-1])), True)
        parts.append(bytes(msg.unique_id))
        answer = uavcan.protocol.dynamic_node_id.Allocation(node_id=125 if echoed == 16 else 0,
                                                             unique_id=list(uid[:echoed]))
        got = node.on_allocation(dsdl_bytes(answer), t)
        t += 20_000
    assert parts == [uid[:6], uid[6:12], uid[12:]] and got == 125 and node.node_id == 125
    other = DnaAllocatee(uid)
    other.frames(1_000_000)
    assert other.on_allocation(dsdl_bytes(uavcan.protocol.dynamic_node_id.Allocation(unique_id=list(b"another")),
                                              ), 1_000_000) is None
    assert other.confirmed == 0 and other.frames(1_100_000) == []  # another node's echo: it waits, then starts over


@needs_sitl_on_can
def test_real_ardupilot_allocates_an_id_to_a_node_without_one(make_bench, tmp_path):
    nodes = tmp_path / "nodes.toml"
    nodes.write_text(DRONECAN_NODES.read_text().replace("node = 33", "node = 0"))  # the rangefinder
    b = make_bench("ardupilot_dna", fc=f"ardupilot-sitl,can=dronecan,can_nodes={nodes},speedup=100")
    b.stand(0.0)
    b.run_until(lambda: any("RangeFinder" in t for t in b.vehicle.status_texts), 20.0, "ArduPilot finding the rangefinder")
    ids = {n.spec.name: n.spec.node_id for n in b.can.nodes.nodes}
    assert ids["rangefinder"] == 125  # ArduPilot's DNA server gives the highest free id
    assert "RangeFinder[0]: added DroneCAN node 125 addr 0" in b.vehicle.status_texts
    assert b.can.nodes.rx_transfers["10:1"] == 3  # its three echoes: 6, 12 and 16 bytes of the unique id
