"""MAVLink 2 signing on the HIL and GCS links: key files, signed frames, rejected frames counted."""
import hashlib

import pytest
from mcap.reader import make_reader
from pymavlink.dialects.v20 import common as mavlink

from bridges.mavlink_hil import Mode
from bridges.signing import SigningConfig, SigningError
from hil import FcRestart
from hil.bench.bench import FcLinkError
from hil.plans.pilot import stand_up_and_arm
from hil.targets.base import TargetOptions

from conftest import LENIENT_STALL_S

SIGNED = 0x01  # MAVLINK_IFLAG_SIGNED


@pytest.fixture
def key(tmp_path):
    """A passphrase key file, as MAVProxy's `signing setup PASSPHRASE` takes it."""
    path = tmp_path / "bench.key"
    path.write_text("correct horse battery staple")
    return path


def test_key_file_forms(tmp_path):
    hexkey = tmp_path / "hex.key"
    hexkey.write_text("00" * 31 + "ff\n")
    assert SigningConfig.from_key_file(hexkey).key == bytes(31) + b"\xff"
    phrase = tmp_path / "phrase.key"
    phrase.write_text("doublebee bench\n")
    assert SigningConfig.from_key_file(phrase).key == hashlib.sha256(b"doublebee bench").digest()  # as MAVProxy
    empty = tmp_path / "empty.key"
    empty.write_text("")
    with pytest.raises(SigningError, match="empty.key.*empty"):
        SigningConfig.from_key_file(empty)
    with pytest.raises(SigningError, match="missing.key"):
        SigningConfig.from_key_file(tmp_path / "missing.key")


def _raw(path, topic):
    with open(path, "rb") as f:
        return [m.data for _, _, m in make_reader(f).iter_messages(topics=[topic])]


def test_signed_links_work_and_unsigned_or_badly_signed_frames_are_rejected_and_counted(make_bench, key):
    b = make_bench(signing_key=key)
    stand_up_and_arm(b, pitch_deg=-20.0)  # arms and sets a mode over the signed GCS link: accepted
    b.run_for(0.5)
    assert b.vehicle.mode == Mode.GROUND and b.vehicle.armed
    # a ground station without the key: an unsigned disarm, then one signed with another key
    intruder = mavlink.MAVLink(None, 255, 190)
    unsigned = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
    b.gcs.queue_raw(unsigned.pack(intruder), 1)
    b.run_for(0.05)
    SigningConfig(hashlib.sha256(b"wrong").digest(), wall_clock=False).apply(intruder)
    b.gcs.queue_raw(unsigned.pack(intruder), 1)
    b.run_for(0.05)
    assert b.vehicle.armed, "a frame without the key disarmed the FC"
    assert b.fc.endpoint.stats.unsigned_rejected == 0 and b.fc.endpoint.stats.badsig_rejected == 0
    b.close()
    stats = b.fc_stats
    assert stats["gcs_rejected"] == [[1, 1]]  # the unsigned one and the badly signed one
    assert stats["unsigned_rejected"] == 1 and stats["badsig_rejected"] == 1
    for topic in ("/hil/mavlink/tx", "/hil/mavlink/rx", "/gcs/mavlink/rx"):
        frames = _raw(b.mcap_path, topic)
        assert frames and all(f[0] == 0xFD and f[2] & SIGNED for f in frames), topic


def test_bench_rejects_an_fc_with_another_key(make_bench, tmp_path):
    mine, theirs = tmp_path / "mine.key", tmp_path / "theirs.key"
    mine.write_text("mine")
    theirs.write_text("theirs")
    from hil.bench.bench import Bench, BenchConfig
    # the default 30 s to boot: a loaded machine takes seconds to start the FC; it fails 2 s after
    # the first frame signing rejects, not at the timeout
    b = Bench(BenchConfig(out_dir=tmp_path / "r", signing_key=mine))
    b.target.options = TargetOptions(signing_key=theirs)  # the FC was provisioned with another key
    try:
        with pytest.raises(FcLinkError, match="no HEARTBEAT on the HIL and GCS links within 2 s after its first "
                                              "frame rejected by signing .[1-9][0-9]* frames rejected by signing"):
            b.start()
        assert b.fc.endpoint.stats.badsig_rejected >= 1
    finally:
        b.close()


def test_signed_lockstep_run_replays_byte_for_byte(make_bench, key):
    runs = []
    for name in ("a", "b"):
        b = make_bench(name, signing_key=key)
        stand_up_and_arm(b, pitch_deg=-20.0)
        b.run_for(0.3)
        b.close()
        runs.append(_raw(b.mcap_path, "/hil/mavlink/tx") + _raw(b.mcap_path, "/hil/mavlink/rx"))
    assert runs[0] == runs[1]


def _signed_restart(make_bench, key, name, **kw):
    b = make_bench(name, signing_key=key, seed=4, **kw)
    stand_up_and_arm(b, pitch_deg=-20.0)
    b.run_for(0.3)
    b.inject(FcRestart(0.2))
    b.run_until(lambda: b.life.up, 10.0, "the restarted FC heard")
    assert b.vehicle.mode == Mode.IDLE and not b.vehicle.armed  # a new life: booted disarmed
    stand_up_and_arm(b, pitch_deg=-20.0)  # commands over the signed GCS link reach the new FC and are answered
    b.run_for(0.3)
    assert b.vehicle.mode == Mode.GROUND and b.vehicle.armed
    b.close()
    # nothing either side rejected: the new FC's timestamps went on past its previous life's
    assert b.fc.endpoint.stats.unsigned_rejected == 0 and b.fc.endpoint.stats.badsig_rejected == 0
    assert b.gcs.endpoint.stats.unsigned_rejected == 0 and b.gcs.endpoint.stats.badsig_rejected == 0
    assert b.fc_stats["unsigned_rejected"] == 0 and b.fc_stats["badsig_rejected"] == 0
    return b


def test_a_restarted_fc_signs_on_and_a_signed_run_still_replays(make_bench, key):
    runs = []
    for name in ("a", "b"):
        b = _signed_restart(make_bench, key, name)
        runs.append({t: _raw(b.mcap_path, t) for t in ("/hil/mavlink/tx", "/hil/mavlink/rx", "/gcs/mavlink/rx")})
        assert all(f[0] == 0xFD and f[2] & SIGNED for frames in runs[-1].values() for f in frames)
    assert runs[0] == runs[1]


def test_a_restarted_fc_signs_on_in_real_time(make_bench, key):
    _signed_restart(make_bench, key, "rt", fc="loopback:realtime", stall_timeout_s=LENIENT_STALL_S)
