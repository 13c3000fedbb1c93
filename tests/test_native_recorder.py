"""The native MCAP writer (hil_core.McapWriter, native/src/recorder.rs), read back with the
`mcap` package's reader: the records, their order and sequence numbers, metadata and
attachments, byte-identical files from the same inputs, and clear errors."""
import json

import hil_core
import pytest
from mcap.reader import make_reader


def _write(path, n=1000):
    w = hil_core.McapWriter(str(path), 4096, "doublebee-hil-test")
    w.add_schema(1, "doublebee.Event", "jsonschema", json.dumps({"type": "object"}).encode())
    w.add_channel(0, 0, "/raw", "mavlink2")
    w.add_channel(1, 1, "/events", "json")
    w.add_metadata("run", {"seed": "3", "fc": "loopback"})
    w.add_attachment("vehicle.toml", "application/toml", b"[mass]\nkg = 1.2\n")
    for i in range(n):
        t_ns = i * 2_500_000
        w.write(0, t_ns, bytes([i % 256]) * (i % 40 + 1))
        if i % 10 == 0:
            w.write(1, t_ns, json.dumps({"time_s": t_ns * 1e-9, "event": "tick", "i": i}).encode())
        if i % 400 == 399:
            w.flush(t_ns)
    w.close()
    return w


def test_what_the_native_writer_writes_the_mcap_reader_reads(tmp_path):
    path = tmp_path / "a.mcap"
    w = _write(path)
    assert w.error is None and w.messages_written == 1000 + 100
    assert w.flushed_ns == 799 * 2_500_000  # the last flush before close
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        assert summary.statistics.message_count == 1100 and len(summary.chunk_indexes) > 3  # 4 KiB chunks
        topics = {c.topic: c for c in summary.channels.values()}
        assert topics["/events"].message_encoding == "json"
        assert summary.schemas[topics["/events"].schema_id].name == "doublebee.Event"
        raw = [(m.sequence, m.log_time, m.data) for _, ch, m in r.iter_messages(topics=["/raw"])]
        assert [s for s, _, _ in raw] == list(range(1000))  # per-channel sequence, in order
        assert raw[7] == (7, 7 * 2_500_000, bytes([7]) * 8)
        events = [json.loads(m.data) for _, _, m in r.iter_messages(topics=["/events"])]
        assert [e["i"] for e in events] == list(range(0, 1000, 10))
        (meta,) = list(r.iter_metadata())
        assert meta.name == "run" and meta.metadata == {"seed": "3", "fc": "loopback"}
        (att,) = list(r.iter_attachments())
        assert att.name == "vehicle.toml" and att.data == b"[mass]\nkg = 1.2\n"


def test_the_same_records_give_the_same_bytes(tmp_path):
    _write(tmp_path / "a.mcap")
    _write(tmp_path / "b.mcap")
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_bad_use_is_a_clear_error(tmp_path):
    with pytest.raises(OSError) as e:
        hil_core.McapWriter(str(tmp_path / "no_such_dir" / "x.mcap"), 4096, "t")
    assert e.value.strerror == "No such file or directory"
    w = hil_core.McapWriter(str(tmp_path / "x.mcap"), 4096, "t")
    with pytest.raises(ValueError, match="channel 3 was never added"):
        w.write(3, 0, b"x")
    with pytest.raises(ValueError, match="schema id 0"):
        w.add_schema(0, "s", "jsonschema", b"{}")
    w.close()
    with pytest.raises(ValueError, match="closed"):
        w.add_metadata("late", {})
    with open(tmp_path / "x.mcap", "rb") as f:
        assert make_reader(f).get_summary() is not None  # closed properly
