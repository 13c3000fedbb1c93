"""A firmware's CAN node map: which bench nodes sit on its bus, with which ids, and which of its
commands drives each actuator (fixtures/ardupilot/dronecan.toml). Hardware as data, read once.

    fc_node = 10                          # the firmware's own node id
    [nodes.tilt_left]                     # an actuator node: the actuator it drives
    node = 21                             # 0: no static id, the FC's allocator gives one (devices/dna.py)
    command = "actuator"                  # ArrayCommand (index = actuator_id) or "esc" (RawCommand cmd[index])
    index = 3
    range = [-1.0, 1.0]                   # the command at the two ends of the actuator's unit range
    sign = -1                             # optional: mounted reversed
    [nodes.gnss]                          # a sensor node (devices/sensor_nodes.py)
    node = 30
    sensor = "gnss"
    rate_hz = 10.0
    sensor_id = 0                         # optional (compass, rangefinder: the firmware matches it)
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sim_server.actuators import ACTUATORS, OutputMap, OutputMapError
from sim_server.vehicle import ConfigError, read_toml

from devices.can_nodes import NodeSpec
from devices.sensor_source import SENSOR_KINDS

COMMANDS = {"actuator": "servo", "esc": "esc"}  # the command a node takes -> its kind


@dataclass(frozen=True)
class NodeMap:
    fc_node: int
    nodes: tuple[NodeSpec, ...]

    def node_id(self, name: str) -> int:
        return next(n.node_id for n in self.nodes if n.name == name)


def load_node_map(path: str | Path) -> NodeMap:
    path = Path(path)
    raw = read_toml(path)
    extra = set(raw) - {"fc_node", "nodes"}
    if extra:
        raise ConfigError(path, sorted(extra)[0], "unknown field (expected fc_node, [nodes.NAME])")
    fc_node = raw.get("fc_node")
    if not isinstance(fc_node, int) or isinstance(fc_node, bool) or not 1 <= fc_node <= 125:
        raise ConfigError(path, "fc_node", f"expected a node id 1..125, got {fc_node!r}")
    nodes = [_node(path, name, entry) for name, entry in raw.get("nodes", {}).items()]
    ids = [fc_node, *(n.node_id for n in nodes if n.node_id)]  # 0: none yet, the FC's allocator gives it
    if len(set(ids)) != len(ids):
        raise ConfigError(path, "nodes", f"node ids {ids} (fc_node first) are not distinct")
    for command, kind in COMMANDS.items():  # no two actuators on one actuator id or one RawCommand slot
        table = {n.name: {"index": n.output.index, "range": list(n.output.range)} for n in nodes
                 if n.kind == kind and n.output is not None}
        try:
            OutputMap.from_table(table)
        except OutputMapError as exc:
            raise ConfigError(path, f"nodes.{exc.field}", f"{exc.reason} ({command} commands)") from None
    return NodeMap(fc_node, tuple(nodes))


def _node(path: Path, name: str, e: object) -> NodeSpec:
    where = f"nodes.{name}"
    if not isinstance(e, dict):
        raise ConfigError(path, where, f"expected a table, got {e!r}")
    node = e.get("node")
    if not isinstance(node, int) or isinstance(node, bool) or not 0 <= node <= 125:
        raise ConfigError(path, f"{where}.node", f"expected a node id 1..125 (0: allocated by the FC), got {node!r}")
    if "sensor" in e:
        kind = e["sensor"]
        extra = set(e) - {"node", "sensor", "rate_hz", "sensor_id"}
        if kind not in SENSOR_KINDS:
            raise ConfigError(path, f"{where}.sensor", f"expected one of {list(SENSOR_KINDS)}, got {kind!r}")
        rate = e.get("rate_hz")
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0 < rate <= 1000:
            raise ConfigError(path, f"{where}.rate_hz", f"expected a rate in Hz (0, 1000], got {rate!r}")
        sid = e.get("sensor_id", 0)
        if isinstance(sid, bool) or not isinstance(sid, int) or not 0 <= sid <= 255:
            raise ConfigError(path, f"{where}.sensor_id", f"expected 0..255, got {sid!r}")
        if extra:
            raise ConfigError(path, f"{where}.{sorted(extra)[0]}", "unknown field (expected node, sensor, rate_hz, sensor_id)")
        return NodeSpec(name, node, kind, rate_hz=float(rate), sensor_id=sid)
    command = e.get("command")
    if command not in COMMANDS:
        raise ConfigError(path, f"{where}.command", f"expected one of {list(COMMANDS)} (or sensor = ...), got {command!r}")
    if name not in ACTUATORS:
        raise ConfigError(path, where, f"an actuator node is named for its actuator: one of {list(ACTUATORS)}")
    extra = set(e) - {"node", "command", "index", "range", "sign"}
    if extra:
        raise ConfigError(path, f"{where}.{sorted(extra)[0]}", "unknown field (expected node, command, index, range, sign)")
    try:
        out = OutputMap.from_table({name: {k: e[k] for k in ("index", "range", "sign") if k in e}}).outputs[0]
    except OutputMapError as exc:
        raise ConfigError(path, f"nodes.{exc.field}", exc.reason) from None
    return NodeSpec(name, node, COMMANDS[command], out)
