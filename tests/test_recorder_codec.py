"""The recorder's hand-written protobuf encoder against protobuf's own decoder."""
import math

import pytest

from hil.record.recorder import PROTO_MESSAGES, FixedDoubles, proto_classes


@pytest.mark.parametrize("name", sorted(PROTO_MESSAGES))
def test_fixed_layout_bytes_decode_with_protobuf(name):
    layout = PROTO_MESSAGES[name]
    codec = FixedDoubles(layout)
    values = [(-1) ** i * (i + 0.125) * 1e3 for i in range(codec.width)]
    values[0] = 0.0          # a zero is written, and decodes as zero
    values[-1] = math.nan    # NaN travels (no range, say)
    msg = proto_classes()[name].FromString(codec.pack(values))
    i = 0
    for field, n in layout:
        got = list(getattr(msg, field)) if n > 1 else [getattr(msg, field)]
        want = values[i:i + n]
        assert len(got) == n
        assert all((math.isnan(a) and math.isnan(b)) or a == b for a, b in zip(got, want)), field
        i += n
    # the same as protobuf's own encoding, field by field
    fields = {f: (values[j:j + n] if n > 1 else values[j]) for (f, n), j in
              zip(layout, [sum(m for _, m in layout[:k]) for k in range(len(layout))])}
    again = proto_classes()[name].FromString(codec.pack_fields(fields))
    assert again.SerializeToString() == msg.SerializeToString()  # (NaN != NaN, so compare the bytes)


def test_a_wrong_layout_or_a_short_record_is_refused_naming_it(tmp_path):
    import hil_core
    with pytest.raises(ValueError, match="1-15 fields"):
        hil_core.DoublesLayout([1, 16])
    layout = FixedDoubles(PROTO_MESSAGES["Power"])
    with pytest.raises(ValueError, match="13 values for a layout of 14"):
        layout.pack([0.0] * 13)
    w = hil_core.McapWriter(str(tmp_path / "x.mcap"), 1024, "test")
    w.add_channel(0, 0, "/sim/power", "protobuf")
    with pytest.raises(ValueError, match=r"x.mcap: MCAP channel 0: 15 values"):
        w.write_doubles(0, 0, layout.native, [0.0] * 15)
    w.close()
