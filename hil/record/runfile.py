"""Reading a run.mcap back into columns, for `hil view` and the HTML report.

It reads a file that was closed properly, and one whose writer was killed (no summary): then
every complete chunk is recovered and the rest is reported, not raised. Our protobuf channels
decode with the classes built from the file's own schema (hil.record.recorder.proto_classes).

The records come from the mcap library's StreamReader; the message records inside a chunk are
split here (`iter_messages`), not by the library: its per-field Python parsing of every record
was 70 % of reading a run (2.6 s for a 28 s run), most of it wire frames nobody decodes. The
layout split here is MCAP's fixed Message record, checked against the library in tests.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np
from foxglove_schemas_protobuf.Log_pb2 import Log
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Message, Metadata
from mcap.stream_reader import StreamReader, get_chunk_data_stream

from bridges.mavlink_hil import CopterMode, Mode, Px4Mode

from hil.record.recorder import PROTO_MESSAGES, TOPICS, proto_classes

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
    return modes_of(run.metadata.get("run", {}).get("firmware", "doublebee"))


def modes_of(firmware: str) -> dict[int, str]:
    """HEARTBEAT.custom_mode -> name for a firmware (the run's metadata `firmware`)."""
    return {int(m): m.name for m in {"ardupilot": CopterMode, "px4": Px4Mode}.get(firmware, Mode)}


def read_run(path: Path | str) -> RunData:
    path = Path(path)
    run = RunData(path)
    classes = proto_classes()
    rows: dict[str, list] = {}
    can: list[dict] = []

    def on_message(topic: str, log_time_ns: int, data: bytes) -> None:
        key, schema_name = _BY_TOPIC.get(topic, (None, None))
        if key in _PROTO_KEYS:
            rows.setdefault(key, []).append(classes[schema_name.split(".", 1)[1]].FromString(data))
        elif key == "log":
            m = Log.FromString(data)
            run.log.append((log_time_ns * 1e-9, Log.Level.Name(m.level), m.name, m.message))
        elif key == "events":
            run.events.append(json.loads(data))
        elif key == "can_stats":
            can.append(json.loads(data))

    def wanted(topic: str) -> bool:
        run.counts[topic] = run.counts.get(topic, 0) + 1
        return _BY_TOPIC.get(topic, (None,))[0] in _DECODED_KEYS

    run.truncated = _read(path, wanted, on_message, run.metadata, run.attachments)
    for key, msgs in rows.items():
        msgs.sort(key=lambda m: m.time_s)
        layout = PROTO_MESSAGES[TOPICS[key][2].split(".", 1)[1]]
        run.columns[key] = {name: np.array([list(getattr(m, name)) if n > 1 else getattr(m, name) for m in msgs])
                            for name, n in layout}
    if can:
        run.columns["can_stats"] = can_columns(can)
    return run


def flat_columns(key: str, rows: list[list[float]]) -> dict[str, np.ndarray]:
    """Rows of one of our protobuf channels as flat doubles in layout order (what the bench
    hands the recorder) -> the same columns read_run gives: field -> array (rows x width)."""
    layout = PROTO_MESSAGES[TOPICS[key][2].split(".", 1)[1]]
    a = np.array(rows, dtype=float).reshape(len(rows), -1)
    out, i = {}, 0
    for name, n in layout:
        out[name] = a[:, i] if n == 1 else a[:, i:i + n]
        i += n
    return out


def can_columns(stats: list[dict]) -> dict[str, np.ndarray]:
    """/can/stats rows (a second of the bus each) -> columns of their scalar fields."""
    keys = [k for k, v in stats[0].items() if isinstance(v, (int, float))]
    return {k: np.array([s.get(k, np.nan) for s in stats], dtype=float) for k in keys}


def iter_messages(path: Path | str, topics: Iterable[str]) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log time in ns, data) of the given topics, in file order; a cut-off file yields what
    it has."""
    topics = set(topics)
    out: list[tuple[str, int, bytes]] = []
    _read(Path(path), topics.__contains__, lambda t, ns, d: out.append((t, ns, d)), {}, {})
    return iter(out)


def axle_tilt_deg(quat_wxyz: np.ndarray) -> np.ndarray:
    """The wheel axle's (body y's) angle above the horizontal, left wheel up positive, of body
    FLU -> world NWU quaternions (rows w x y z). Roll where the pitch is small, and well defined
    at any pitch, where Euler roll is not: lying on its back (pitch -90 deg) roll and yaw are
    one rotation, and the plotted roll jumped by 180 deg."""
    w, x, y, z = (quat_wxyz[:, k] for k in range(4))
    return np.degrees(np.arcsin(np.clip(2 * (y * z + w * x), -1.0, 1.0)))


_RECORD = struct.Struct("<BQ")            # opcode, length
_MESSAGE = struct.Struct("<HIQQ")         # channel id, sequence, log time, publish time; then the data


def _read(path: Path, wanted: Callable[[str], bool], on_message: Callable[[str, int, bytes], None],
          metadata: dict[str, dict[str, str]], attachments: dict[str, bytes]) -> str | None:
    """One pass over the file: messages of wanted topics to on_message, metadata and attachments
    into the dicts. None, or why the file ended early (a writer killed mid-chunk)."""
    topics: dict[int, str] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, emit_chunks=True).records:
                if isinstance(record, Chunk):
                    _split_chunk(record, topics, wanted, on_message)
                elif isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = topics.get(record.channel_id, "")
                    if wanted(topic):
                        on_message(topic, record.log_time, bytes(record.data))
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment):
                    attachments[record.name] = bytes(record.data)
        except (McapError, EOFError, ValueError, struct.error) as exc:
            return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return None


def _split_chunk(chunk: Chunk, topics: dict[int, str], wanted: Callable[[str], bool],
                 on_message: Callable[[str, int, bytes], None]) -> None:
    stream, size = get_chunk_data_stream(chunk)
    data = stream.read(size)
    pos = 0
    while pos < size:
        opcode, length = _RECORD.unpack_from(data, pos)
        body = pos + _RECORD.size
        pos = body + length
        if opcode == Opcode.MESSAGE:
            channel_id, _, log_time, _ = _MESSAGE.unpack_from(data, body)
            topic = topics.get(channel_id, "")
            if wanted(topic):
                on_message(topic, log_time, data[body + _MESSAGE.size:pos])
        elif opcode == Opcode.CHANNEL:
            channel = Channel.read(ReadDataStream(BytesIO(data[body:pos])))
            topics[channel.id] = channel.topic


def roll_yaw_deg(quat_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll about body x and yaw about world up (ZYX) of body FLU -> world NWU quaternions (rows w x y z)."""
    w, x, y, z = (quat_wxyz[:, k] for k in range(4))
    return (np.degrees(np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))),
            np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))))


_PROTO_KEYS = {key for key, (_, enc, schema) in TOPICS.items() if enc == "protobuf" and schema
               and schema.startswith("doublebee.")}
_DECODED_KEYS = _PROTO_KEYS | {"log", "events", "can_stats"}
