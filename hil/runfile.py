"""Reading a run.mcap back into columns, for `hil view` and the HTML report.

It reads a file that was closed properly, and one whose writer was killed (no summary): then
every complete chunk is recovered and the rest is reported, not raised. Our protobuf channels
decode with the classes built from the file's own schema (hil.recorder.proto_classes).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.Log_pb2 import Log
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader

from .recorder import PROTO_MESSAGES, TOPICS, proto_classes

_BY_TOPIC = {topic: (key, schema) for key, (topic, _, schema) in TOPICS.items()}


@dataclass
class RunData:
    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    # our protobuf channels as columns: key -> field -> array (rows x width)
    columns: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    log: list[tuple[float, str, str, str]] = field(default_factory=list)      # (t, level, name, text)
    events: list[dict] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)                      # messages per topic
    truncated: str | None = None                                              # why reading stopped early

    def series(self, key: str, name: str) -> np.ndarray:
        return self.columns.get(key, {}).get(name, np.empty((0,)))


def mode_names(run: RunData) -> dict[int, str]:
    """HEARTBEAT.custom_mode -> name, in the recorded firmware's own modes (DoubleBee's by
    default; ArduCopter's for a run of `--fc ardupilot-sitl`)."""
    from bridges.mavlink_hil import Mode
    from .plan import CopterMode, Px4Mode
    firmware = run.metadata.get("run", {}).get("firmware", "doublebee")
    return {int(m): m.name for m in {"ardupilot": CopterMode, "px4": Px4Mode}.get(firmware, Mode)}


def read_run(path: Path | str) -> RunData:
    path = Path(path)
    run = RunData(path)
    classes = proto_classes()
    rows: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            for schema, channel, msg in reader.iter_messages(log_time_order=False):
                topic = channel.topic
                run.counts[topic] = run.counts.get(topic, 0) + 1
                key, schema_name = _BY_TOPIC.get(topic, (None, None))
                if key is None:
                    continue
                if schema_name and schema_name.startswith("doublebee.") and key in _PROTO_KEYS:
                    rows.setdefault(key, []).append(classes[schema_name.split(".", 1)[1]].FromString(msg.data))
                elif key == "log":
                    m = Log.FromString(msg.data)
                    run.log.append((msg.log_time * 1e-9, Log.Level.Name(m.level), m.name, m.message))
                elif key == "events":
                    run.events.append(json.loads(msg.data))
        except (McapError, EOFError, ValueError) as exc:
            run.truncated = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    for rec in _records(path, "iter_metadata"):
        run.metadata[rec.name] = dict(rec.metadata)
    for att in _records(path, "iter_attachments"):
        run.attachments[att.name] = bytes(att.data)
    for key, msgs in rows.items():
        msgs.sort(key=lambda m: m.time_s)
        layout = PROTO_MESSAGES[TOPICS[key][2].split(".", 1)[1]]
        run.columns[key] = {name: np.array([list(getattr(m, name)) if n > 1 else getattr(m, name) for m in msgs])
                            for name, n in layout}
    return run


def _records(path: Path, which: str) -> list:
    """Metadata or attachment records, as many as a (perhaps cut-off) file has."""
    out: list = []
    with open(path, "rb") as f:
        try:
            out.extend(getattr(NonSeekingReader(f), which)())
        except (McapError, EOFError, ValueError):
            pass
    return out


def roll_yaw_deg(quat_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll about body x and yaw about world up (ZYX) of body FLU -> world NWU quaternions (rows w x y z)."""
    w, x, y, z = (quat_wxyz[:, k] for k in range(4))
    return (np.degrees(np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))),
            np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))))


_PROTO_KEYS = {key for key, (_, enc, schema) in TOPICS.items() if enc == "protobuf" and schema
               and schema.startswith("doublebee.")}
