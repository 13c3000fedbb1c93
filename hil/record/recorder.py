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
- /sitl/servo, /sitl/state: ArduPilot SITL's JSON backend (hil/targets/sitl_json.py), each servo
  packet as received and each JSON reply as sent.

The bench hands its records over in the window where it waits for the FC's reply (in
lockstep that costs no time while it is quicker than the FC's round trip). Each record is
one call into the native writer (hil_core.McapWriter, native/src/recorder.rs), which queues
its bytes; chunking, LZ4 and the file writes run on the writer's own thread, without the
GIL. (A separate recorder process was tried: on 2 cores it competes with the bench and the
FC and made the lockstep loop slower; a thread that needs no GIL does not hold up the
period.) Chunks are 256 KiB, about a second of data, and one is closed every sim second, so
a killed bench loses at most the open chunk.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import hil_core

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Log_pb2 import Log

from sim_server.physics import ACTUATORS_LAYOUT, GROUND_TRUTH_LAYOUT
from sim_server.power import POWER_LAYOUT

CHUNK_SIZE = 256 * 1024
FLUSH_EVERY_NS = 1_000_000_000  # at most this much sim time sits in the open chunk
PROTO_PACKAGE = "doublebee"

# message name -> [(field, number of doubles)]; the same layouts the bench packs
PROTO_MESSAGES: dict[str, list[tuple[str, int]]] = {
    "GroundTruth": GROUND_TRUTH_LAYOUT,
    "ActuatorsApplied": ACTUATORS_LAYOUT,
    # what the sim's sensor models produced this period, before encoding (body FRD, as sent)
    "Sensors": [("time_s", 1), ("accel_frd_m_s2", 3), ("gyro_frd_rad_s", 3), ("mag_frd_gauss", 3),
                ("abs_pressure_hpa", 1), ("pressure_alt_m", 1), ("temperature_c", 1), ("range_m", 1),
                ("wheel_distance_m", 2)],
    # the FC as it reports itself on its GCS link: HEARTBEAT, ATTITUDE (its estimate), TRANS_C
    "FcState": [("time_s", 1), ("mode", 1), ("armed", 1), ("roll_rad", 1), ("pitch_rad", 1), ("yaw_rad", 1),
                ("theta_rad", 1), ("trans_c", 1)],
    # the FC's set-points from ATTITUDE_TARGET: roll (aviation), theta (paper pitch), yaw (world NWU)
    "Setpoints": [("time_s", 1), ("roll_rad", 1), ("theta_rad", 1), ("yaw_rad", 1), ("thrust", 1)],
    # electrical power per branch (W), the pack's voltage, current, SOC and charge used (sim_server/power.py)
    "Power": POWER_LAYOUT,
    # the pilot's sticks as sent (MANUAL_CONTROL / 1000): roll, pitch, yaw -1..1, throttle 0..1
    "Sticks": [("time_s", 1), ("roll", 1), ("pitch", 1), ("throttle", 1), ("yaw", 1)],
}
FOXGLOVE = {"foxglove.FrameTransforms": FrameTransforms, "foxglove.Log": Log}

CAN_STATS_SCHEMA = {"type": "object", "description": "CAN bus statistics of the last second, from the bench's nodes",
                    "properties": {k: {"type": "number"} for k in (
                        "time_s", "frames_rx_per_s", "frames_tx_per_s", "bus_load_pct", "lost_transfers",
                        "bad_transfers", "error_frames")}
                    | {"node_frames_per_s": {"type": "object", "description": "frames/s of each bench node, by name"},
                       "rx_transfers_per_s": {"type": "object",
                                              "description": "transfers/s heard from other nodes, by 'node:type'"}}}

FAULT_SCHEMA = {"type": "object", "description": "A fault injected by the bench (docs/faults.md)",
                "properties": {"time_s": {"type": "number"}, "target": {"type": "string"}}}

LINK_STATS_SCHEMA = {"type": "object", "description": "Link statistics of the last second, per link (hil, gcs)",
                     "properties": {"time_s": {"type": "number"}, "hil": {"type": "object"}, "gcs": {"type": "object"}}}

REALTIME_SCHEMA = {"type": "object", "description": "Real-time jitter of the last second of wall-clock running",
                   "properties": {k: {"type": "number"} for k in (
                       "time_s", "periods", "period_err_p50_ms", "period_err_p99_ms", "period_err_max_ms",
                       "latency_p50_ms", "latency_p99_ms", "latency_max_ms", "missed_deadlines",
                       "stale_commands")}}

EVENT_SCHEMA = {"type": "object", "description": "Plan and bench events",
                "properties": {"time_s": {"type": "number"}, "event": {"type": "string"}}}
JSON_SCHEMAS = {"doublebee.Fault": FAULT_SCHEMA, "doublebee.LinkStats": LINK_STATS_SCHEMA,
                "doublebee.Event": EVENT_SCHEMA, "doublebee.CanStats": CAN_STATS_SCHEMA,
                "doublebee.RealtimeStats": REALTIME_SCHEMA}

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
    "sensors": ("/sim/sensors", "protobuf", f"{PROTO_PACKAGE}.Sensors"),
    "power": ("/sim/power", "protobuf", f"{PROTO_PACKAGE}.Power"),
    "fc_state": ("/fc/state", "protobuf", f"{PROTO_PACKAGE}.FcState"),
    "setpoints": ("/fc/setpoints", "protobuf", f"{PROTO_PACKAGE}.Setpoints"),
    "sticks": ("/pilot/sticks", "protobuf", f"{PROTO_PACKAGE}.Sticks"),
    "tf": ("/tf", "protobuf", "foxglove.FrameTransforms"),
    "log": ("/hil/log", "protobuf", "foxglove.Log"),
    "link_stats": ("/hil/link_stats", "json", "doublebee.LinkStats"),
    "events": ("/hil/events", "json", "doublebee.Event"),
    "can_stats": ("/can/stats", "json", "doublebee.CanStats"),
    "realtime": ("/hil/realtime", "json", "doublebee.RealtimeStats"),
    "faults": ("/hil/faults", "json", "doublebee.Fault"),
    # ArduPilot SITL's JSON backend: each servo packet as received, each JSON reply as sent
    "sitl_rx": ("/sitl/servo", "ardupilot.sitl_json.servo", None),
    "sitl_tx": ("/sitl/state", "json", None),
}
# channels that only some runs fill (wall clock; injected faults; ArduPilot SITL over JSON)
REALTIME_ONLY = {"realtime", "faults", "sitl_rx", "sitl_tx"}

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


def _foxglove_descriptor_set(cls: type) -> bytes:
    """The FileDescriptorSet of a Foxglove message: its file and every file it imports."""
    files: dict[str, descriptor_pb2.FileDescriptorProto] = {}

    def add(fd) -> None:
        if fd.name in files:
            return
        for dep in fd.dependencies:
            add(dep)
        fdp = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(fdp)
        files[fd.name] = fdp

    add(cls.DESCRIPTOR.file)
    return descriptor_pb2.FileDescriptorSet(file=list(files.values())).SerializeToString()


class FixedDoubles:
    """One of our all-double messages: its layout, flattened from named fields, and packed by
    the native encoder (`hil_core.DoublesLayout`: protobuf's wire format, every field present,
    repeated fields packed as proto3 does), so the bytes are valid protobuf that any decoder
    reads: tested against the protobuf classes in tests/test_recorder_codec.py. A protobuf
    message object in Python costs ~20 us to build, and the bench writes several per period.
    """

    def __init__(self, layout: list[tuple[str, int]]) -> None:
        self.layout = layout
        self.native = hil_core.DoublesLayout([n for _, n in layout])
        self.width = self.native.width

    def flatten(self, fields: dict[str, Any]) -> list[float]:
        flat: list[float] = []
        for name, n in self.layout:
            v = fields[name]
            if n == 1:
                flat.append(v)
            else:
                flat += v
        return flat

    def pack(self, values: list[float] | tuple[float, ...]) -> bytes:
        """values: the flat doubles in layout order."""
        return self.native.pack(values)

    def pack_fields(self, fields: dict[str, Any]) -> bytes:
        return self.native.pack(self.flatten(fields))


def proto_classes() -> dict[str, type]:
    """Message classes built from the descriptor, in a private pool (no global registration)."""
    pool = descriptor_pool.DescriptorPool()
    pool.Add(_file_descriptor())
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PROTO_PACKAGE}.{name}"))
            for name in PROTO_MESSAGES}


class RecordingError(OSError):
    """Writing the recording failed (a full disk, say); the message says where and what is kept."""


class McapRecorder:
    """Writes one run.mcap; close() (or the context manager) finishes the summary.

    The file is written by the native writer (hil_core.McapWriter, the `mcap` crate) on a
    thread of its own: a record costs the period one call that queues its bytes. If a write
    fails (ENOSPC, EFBIG, EIO) the recorder stops and raises RecordingError once, naming the
    file and how far it got: every chunk written before is complete and readable
    (hil.record.runfile.read_run), so at most the last second is lost."""

    def __init__(self, path: Path, metadata: dict[str, str],
                 extra_metadata: dict[str, dict[str, str]] | None = None,
                 attachments: dict[str, tuple[str, bytes]] | None = None) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self.failed: str | None = None
        try:
            self._w = hil_core.McapWriter(str(path), CHUNK_SIZE, "doublebee-hil")
        except OSError as exc:
            raise RecordingError(exc.errno, f"recording {path}: cannot open it: {exc.strerror or exc}") from exc
        fds = descriptor_pb2.FileDescriptorSet(file=[_file_descriptor()]).SerializeToString()
        schemas: dict[str, tuple[str, bytes]] = {f"{PROTO_PACKAGE}.{name}": ("protobuf", fds) for name in PROTO_MESSAGES}
        schemas.update({name: ("protobuf", _foxglove_descriptor_set(cls)) for name, cls in FOXGLOVE.items()})
        for name, schema in JSON_SCHEMAS.items():
            schemas[name] = ("jsonschema", json.dumps(schema).encode())
        schema_ids = {name: i for i, name in enumerate(schemas, start=1)}
        for name, (encoding, data) in schemas.items():
            self._w.add_schema(schema_ids[name], name, encoding, data)
        self._ch = {key: i for i, key in enumerate(TOPICS)}
        for key, (topic, enc, schema) in TOPICS.items():
            self._w.add_channel(self._ch[key], schema_ids[schema] if schema else 0, topic, enc)
        self._proto = {key: FixedDoubles(PROTO_MESSAGES[schema.rsplit(".", 1)[1]])
                       for key, (_, enc, schema) in TOPICS.items() if enc == "protobuf" and schema in schema_ids
                       and schema.startswith(PROTO_PACKAGE + ".")}
        for name, data in (extra_metadata or {}).items():
            self._w.add_metadata(name, data)
        for name, (media_type, blob) in (attachments or {}).items():  # e.g. the vehicle file itself
            self._w.add_attachment(name, media_type, blob)
        self._w.add_metadata("run", metadata)
        self._next_flush_ns = FLUSH_EVERY_NS
        self.closed = False
        # a second reader of every decoded row (the live view, hil/inspect/live.py): take(key, t_ns, value)
        self.tee: Any = None

    def raw(self, key: str, t_ns: int, data: bytes) -> None:
        if self.failed is not None:
            return
        try:
            self._w.write(self._ch[key], t_ns, data)
        except OSError as exc:
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        self.failed = f"{exc.strerror or exc}"
        raise RecordingError(exc.errno, f"recording {self.path}: writing failed ({self.failed}); the file is "
                                        f"readable up to its last complete chunk, sim time "
                                        f"{self._w.flushed_ns * 1e-9:.3f} s") from exc

    def proto(self, key: str, t_ns: int, fields: dict[str, Any]) -> None:
        self.proto_flat(key, t_ns, self._proto[key].flatten(fields))

    def proto_flat(self, key: str, t_ns: int, values: list[float]) -> None:
        """The same from the flat doubles in layout order (the cheapest path, per period):
        packed and queued by the native writer in one call."""
        if self.tee is not None:
            self.tee.take(key, t_ns, values)
        if self.failed is not None:
            return
        try:
            self._w.write_doubles(self._ch[key], t_ns, self._proto[key].native, values)
        except OSError as exc:
            self._fail(exc)

    def json(self, key: str, t_ns: int, obj: dict) -> None:
        if self.tee is not None:
            self.tee.take(key, t_ns, obj)
        self.raw(key, t_ns, json.dumps(obj, separators=(",", ":")).encode())

    def frame_transforms(self, t_ns: int, transforms: list[tuple[str, str, tuple, tuple]]) -> None:
        """foxglove.FrameTransforms: (parent, child, translation xyz m, rotation wxyz) each."""
        msg = FrameTransforms()
        for parent, child, t, q in transforms:
            ft = msg.transforms.add(parent_frame_id=parent, child_frame_id=child)
            ft.timestamp.FromNanoseconds(t_ns)
            ft.translation.x, ft.translation.y, ft.translation.z = t
            ft.rotation.w, ft.rotation.x, ft.rotation.y, ft.rotation.z = q
        self.raw("tf", t_ns, msg.SerializeToString())

    def log(self, t_ns: int, level: str, text: str, name: str) -> None:
        """foxglove.Log: a line for the log panels of Foxglove and Rerun."""
        if self.tee is not None:
            self.tee.take("log", t_ns, (level, text, name))
        msg = Log(level=Log.Level.Value(level), message=text, name=name)
        msg.timestamp.FromNanoseconds(t_ns)
        self.raw("log", t_ns, msg.SerializeToString())

    def event(self, t_ns: int, kind: str, fields: dict[str, Any], source: str = "bench",
              level: str = "INFO") -> None:
        """A plan or bench event: on /hil/events as JSON, and as a line on /hil/log."""
        self.json("events", t_ns, {"time_s": t_ns * 1e-9, "event": kind, **fields})
        detail = " ".join(f"{k}={v}" for k, v in fields.items())
        self.log(t_ns, level, f"{kind} {detail}".strip(), source)

    def maybe_flush(self, t_ns: int) -> None:
        """Close the open chunk once per sim second: a killed bench loses at most that second."""
        if t_ns >= self._next_flush_ns and self.failed is None:
            self._next_flush_ns = t_ns + FLUSH_EVERY_NS
            try:
                self._w.flush(t_ns)
            except OSError as exc:
                self._fail(exc)

    def close(self) -> None:
        """Finish the summary and wait for the writer thread. A write that failed and was not yet
        reported (it failed after the last record) is kept in `failed`: the chunks before stand."""
        if not self.closed:
            self.closed = True
            try:
                self._w.close()
            except OSError as exc:
                self.failed = self.failed or f"{exc.strerror or exc}"

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
