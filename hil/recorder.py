"""MCAP recording of a run. log_time is sim time in ns, so a recording replays deterministically.

Channels (docs/recording.md):
- /hil/mavlink/tx: the exact bytes of each write to the FC's HIL link (one or more whole
  MAVLink 2 frames). /hil/mavlink/rx: each frame received, byte-exact (and any bad data as
  pymavlink delimited it). Concatenated, each is the wire stream of its direction.
- /gcs/mavlink/tx, /gcs/mavlink/rx: the same for the ground-station link (one datagram each).
- /can/frames/tx, /can/frames/rx: every CAN frame the bench's emulated nodes sent / read:
  u32 little-endian id (bit 31 = extended id), then the data bytes.
- /sim/ground_truth, /sim/actuators_applied: protobuf, schemas shipped in the file as a
  FileDescriptorSet, so Foxglove and `rerun mcap` read them without our code.
- /hil/events: JSON with a JSON schema; low rate.

The recorder runs in the bench process, in the window where the bench waits for the FC's
reply, so it costs no lockstep time as long as it is quicker than the FC's round trip.
(A separate recorder process was tried: on 2 cores it competes with the bench and the FC
and made the lockstep loop slower.) Chunks are 256 KiB, about a second of data, so a killed
bench loses at most the open chunk.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, BinaryIO

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.writer import CompressionType, Writer

from sim_server.physics import ACTUATORS_LAYOUT, GROUND_TRUTH_LAYOUT

CHUNK_SIZE = 256 * 1024
PROTO_PACKAGE = "doublebee"

# message name -> [(field, number of doubles)]; the same layouts the bench packs
PROTO_MESSAGES: dict[str, list[tuple[str, int]]] = {
    "GroundTruth": GROUND_TRUTH_LAYOUT,
    "ActuatorsApplied": ACTUATORS_LAYOUT,
}

CAN_STATS_SCHEMA = {"type": "object", "description": "CAN bus statistics of the last second, from the bench's nodes",
                    "properties": {k: {"type": "number"} for k in (
                        "time_s", "frames_rx_per_s", "frames_tx_per_s", "bus_load_pct", "lost_transfers",
                        "bad_transfers", "error_frames")}}

REALTIME_SCHEMA = {"type": "object", "description": "Real-time jitter of the last second of wall-clock running",
                   "properties": {k: {"type": "number"} for k in (
                       "time_s", "periods", "period_err_p50_ms", "period_err_p99_ms", "period_err_max_ms",
                       "latency_p50_ms", "latency_p99_ms", "latency_max_ms", "missed_deadlines",
                       "stale_commands")}}

EVENT_SCHEMA = {"type": "object", "description": "Plan and bench events",
                "properties": {"time_s": {"type": "number"}, "event": {"type": "string"}}}

# key -> (topic, message encoding, schema name or None)
TOPICS: dict[str, tuple[str, str, str | None]] = {
    "mavlink_tx": ("/hil/mavlink/tx", "mavlink2", None),
    "mavlink_rx": ("/hil/mavlink/rx", "mavlink2", None),
    "gcs_tx": ("/gcs/mavlink/tx", "mavlink2", None),
    "gcs_rx": ("/gcs/mavlink/rx", "mavlink2", None),
    "can_tx": ("/can/frames/tx", "can.frame", None),
    "can_rx": ("/can/frames/rx", "can.frame", None),
    "ground_truth": ("/sim/ground_truth", "protobuf", f"{PROTO_PACKAGE}.GroundTruth"),
    "actuators": ("/sim/actuators_applied", "protobuf", f"{PROTO_PACKAGE}.ActuatorsApplied"),
    "events": ("/hil/events", "json", "doublebee.Event"),
    "can_stats": ("/can/stats", "json", "doublebee.CanStats"),
    "realtime": ("/hil/realtime", "json", "doublebee.RealtimeStats"),
}
REALTIME_ONLY = {"realtime"}  # channels that only wall-clock runs fill

def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=f"{PROTO_PACKAGE}/hil.proto", package=PROTO_PACKAGE,
                                             syntax="proto3")
    F = descriptor_pb2.FieldDescriptorProto
    for name, fields in PROTO_MESSAGES.items():
        m = fdp.message_type.add(name=name)
        for number, (fname, size) in enumerate(fields, start=1):
            m.field.add(name=fname, number=number, type=F.TYPE_DOUBLE,
                        label=F.LABEL_REPEATED if size > 1 else F.LABEL_OPTIONAL)
    return fdp


def proto_classes() -> dict[str, type]:
    """Message classes built from the descriptor, in a private pool (no global registration)."""
    pool = descriptor_pool.DescriptorPool()
    pool.Add(_file_descriptor())
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PROTO_PACKAGE}.{name}"))
            for name in PROTO_MESSAGES}


class McapRecorder:
    """Writes one run.mcap; close() (or the context manager) finishes the summary."""

    def __init__(self, path: Path, metadata: dict[str, str]) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(path, "wb")
        self._w = Writer(self._file, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="doublebee-hil")
        fds = descriptor_pb2.FileDescriptorSet(file=[_file_descriptor()]).SerializeToString()
        schema_ids = {f"{PROTO_PACKAGE}.{name}": self._w.register_schema(f"{PROTO_PACKAGE}.{name}", "protobuf", fds)
                      for name in PROTO_MESSAGES}
        schema_ids["doublebee.Event"] = self._w.register_schema("doublebee.Event", "jsonschema",
                                                                json.dumps(EVENT_SCHEMA).encode())
        schema_ids["doublebee.CanStats"] = self._w.register_schema("doublebee.CanStats", "jsonschema",
                                                                   json.dumps(CAN_STATS_SCHEMA).encode())
        schema_ids["doublebee.RealtimeStats"] = self._w.register_schema("doublebee.RealtimeStats", "jsonschema",
                                                                        json.dumps(REALTIME_SCHEMA).encode())
        self._ch = {key: self._w.register_channel(topic, enc, schema_ids[schema] if schema else 0)
                    for key, (topic, enc, schema) in TOPICS.items()}
        self._seq = {key: 0 for key in TOPICS}
        self._proto = {key: proto_classes()[schema.rsplit(".", 1)[1]]
                       for key, (_, enc, schema) in TOPICS.items() if enc == "protobuf"}
        self._w.add_metadata("run", metadata)
        self.closed = False

    def raw(self, key: str, t_ns: int, data: bytes) -> None:
        seq = self._seq[key]
        self._seq[key] = seq + 1
        self._w.add_message(self._ch[key], t_ns, data, t_ns, seq)

    def proto(self, key: str, t_ns: int, fields: dict[str, Any]) -> None:
        self.raw(key, t_ns, self._proto[key](**fields).SerializeToString())

    def json(self, key: str, t_ns: int, obj: dict) -> None:
        self.raw(key, t_ns, json.dumps(obj, separators=(",", ":")).encode())

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._w.finish()
            self._file.close()

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
