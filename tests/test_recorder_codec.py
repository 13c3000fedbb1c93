"""The recorder's hand-written protobuf encoder against protobuf's own decoder."""
import math

import pytest

from hil.recorder import PROTO_MESSAGES, FixedDoubles, proto_classes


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
