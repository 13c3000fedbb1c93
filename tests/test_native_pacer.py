"""The native deadline writer of real-time pacing (native/src/pacer.rs) on a real pty: frames
leave at their absolute deadlines, never before, in order; late submissions are counted; a
dead peer is an error naming the link, not a hang; what the peer sends is read as it comes,
byte for byte, and its replies (real pymavlink frames) are timestamped, a bad one ignored.
No test asserts how fast anything is."""
import os
import select
import time

import hil_core
import pytest

from pymavlink.dialects.v20 import common as mavlink

from bridges.link import LinkClosedError, PtyLink

PERIOD_S = 0.0025
REPLY = (mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS, mavlink.MAVLink_hil_actuator_controls_message.crc_extra)


def _read_all(fd: int, n: int, timeout_s: float = 5.0) -> bytes:
    out = b""
    end = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        if select.select([fd], [], [], 0.1)[0]:
            out += os.read(fd, 4096)
    return out


@pytest.fixture
def pty():
    link = PtyLink()
    peer = os.open(link.slave_path, os.O_RDWR | os.O_NOCTTY)  # raw already (PtyLink)
    yield link, peer
    os.close(peer)
    link.close()


def test_frames_go_out_at_their_deadlines_in_order_never_early(pty):
    link, peer = pty
    w = hil_core.DeadlineWriter(link.fileno(), PERIOD_S, REPLY, name=link.url)
    try:
        t0 = hil_core.monotonic_ns() + 20_000_000
        seqs = [w.submit(bytes([k]) * 10, t0 + k * round(PERIOD_S * 1e9)) for k in range(40)]
        got = [w.wait(s, 5.0) for s in seqs]
        assert _read_all(peer, 400) == b"".join(bytes([k]) * 10 for k in range(40))
        assert all(written >= deadline for deadline, written in got)
        assert [d for d, _ in got] == [t0 + k * round(PERIOD_S * 1e9) for k in range(40)]
        errors = w.take_errors()
        assert len(errors) == 40 and all(e >= 0 for e in errors) and w.take_errors() == []
        periods, late, missed = w.counts
        assert periods == 40 and 0 <= missed <= late <= 40
        assert w.policy.startswith("SCHED_")
    finally:
        w.close()
        w.close()  # twice is fine


def test_a_late_submission_is_written_at_once_and_counted_missed(pty):
    link, peer = pty
    w = hil_core.DeadlineWriter(link.fileno(), PERIOD_S, REPLY, name=link.url)
    try:
        past = hil_core.monotonic_ns() - 10 * round(PERIOD_S * 1e9)  # ten periods ago
        deadline, written = w.wait(w.submit(b"late", past), 5.0)
        assert deadline == past and written - past >= 10 * PERIOD_S * 1e9
        assert w.counts == (1, 1, 1) and _read_all(peer, 4) == b"late"
        assert w.wait(w.submit(b"now"), 5.0)[0] == 0 and w.counts[0] == 1  # 0: not a period
    finally:
        w.close()


def test_a_closed_peer_is_an_error_naming_the_link_and_later_waits_say_so_too():
    r, wfd = os.pipe()
    os.set_blocking(wfd, False)
    os.close(r)  # EPIPE on the first write (Python ignores SIGPIPE)
    w = hil_core.DeadlineWriter(wfd, PERIOD_S, REPLY, name="pipe:test")
    try:
        with pytest.raises(OSError, match="link pipe:test: write failed"):
            w.wait(w.submit(b"x"), 5.0)
        with pytest.raises(OSError, match="pipe:test"):
            w.wait(w.submit(b"y"), 5.0)
    finally:
        w.close()
        os.close(wfd)


def test_a_peer_that_stops_reading_fails_the_wait_within_its_timeout(pty):
    link, peer = pty
    w = hil_core.DeadlineWriter(link.fileno(), PERIOD_S, REPLY, name=link.url)
    try:
        with pytest.raises((OSError, TimeoutError), match=link.url):
            for _ in range(10_000):  # fills the pty until the writer gives up (2 s) or the wait does
                w.wait(w.submit(b"z" * 4096), 4.0)
    finally:
        w.close()


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="period_s > 0"):
        hil_core.DeadlineWriter(1, 0.0, REPLY)
    with pytest.raises(ValueError, match="fd >= 0"):
        hil_core.DeadlineWriter(-1, PERIOD_S, REPLY)


def _reply(time_usec: int, seq: int = 0) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.seq = seq
    return mavlink.MAVLink_hil_actuator_controls_message(time_usec, [0.5] * 16, 0, 0).pack(mav)


def test_replies_are_read_as_they_come_and_timestamped_and_a_bad_one_is_not_a_reply(pty):
    link, peer = pty
    w = hil_core.DeadlineWriter(link.fileno(), PERIOD_S, REPLY, name=link.url)
    try:
        t0 = hil_core.monotonic_ns() + 20_000_000
        seq = w.submit(b"sensor", t0)
        assert _read_all(peer, 6) == b"sensor"
        bad = bytearray(_reply(2500))
        bad[-1] ^= 0xFF  # its CRC broken
        heartbeat = mavlink.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3).pack(mavlink.MAVLink(None))
        good = _reply(2500, seq=1)
        os.write(peer, b"\x00junk" + bytes(bad) + heartbeat + good[:7])  # the reply cut mid-header
        time.sleep(0.02)
        os.write(peer, good[7:])
        deadline, written, reply_ns = w.wait_reply(seq, 5.0, 2500, 1.0)
        assert deadline == t0 and written >= t0 and reply_ns > written
        replies = w.take_replies()
        assert [t for t, _ in replies] == [2500] and replies[0][1] == reply_ns and w.take_replies() == []
        data = b""
        while len(data) < 5 + len(bad) + len(heartbeat) + len(good):
            data += w.read(1.0)
        assert data == b"\x00junk" + bytes(bad) + heartbeat + good  # every byte, for the codec
        assert w.read(0.0) == b""
        # no reply for this period: the window passes, reply_ns 0
        seq = w.submit(b"sensor2")
        _, written, reply_ns = w.wait_reply(seq, 5.0, 5000, 0.05)
        assert reply_ns == 0 and hil_core.monotonic_ns() - written >= 0.05e9
    finally:
        w.close()


def test_a_peer_that_closes_its_end_is_a_read_error_naming_the_link():
    link = PtyLink()
    peer = os.open(link.slave_path, os.O_RDWR | os.O_NOCTTY)
    link.release_slave()  # the peer's is the only slave end left: its close is EIO on the master
    w = hil_core.DeadlineWriter(link.fileno(), PERIOD_S, REPLY, name=link.url)
    try:
        os.write(peer, b"last words")
        os.close(peer)
        got, end = b"", time.monotonic() + 5.0
        with pytest.raises(OSError, match=link.url):
            while time.monotonic() < end:
                got += w.read(0.5)  # what came before the close is handed over first
        assert got == b"last words"
    finally:
        w.close()
        link.close()


def test_closing_the_deadline_link_stops_its_thread_before_its_fd_closes():
    """The thread polls the fd; closed after it, a reused fd number is never read."""
    from hil.bench.realtime import DeadlineLink
    link = PtyLink()
    peer = os.open(link.slave_path, os.O_RDWR | os.O_NOCTTY)
    w = hil_core.DeadlineWriter(link.fileno(), PERIOD_S, REPLY, name=link.url)
    dl = DeadlineLink(link, w)
    try:
        os.write(peer, b"before")
        got, end = b"", time.monotonic() + 5.0
        while got != b"before" and time.monotonic() < end:
            got += dl.read(0.5)
        assert got == b"before"
        dl.close()
        with pytest.raises(LinkClosedError, match=f"link {link.url}: closed"):
            dl.read(0.1)
        with pytest.raises(OSError, match="closed"):
            w.submit(b"x")
    finally:
        os.close(peer)
