"""hil_core.wait_readable and hil_core.Waiter (native/src/wait.rs): the lockstep waits."""
import os
import threading
import time

import hil_core
import pytest

from bridges.link import LOCKSTEP_SPIN_S, LinkClosedError, PtyLink


def test_a_pipe_with_data_is_readable_at_once_and_an_empty_one_times_out():
    r, w = os.pipe()
    try:
        t0 = time.monotonic()
        assert hil_core.wait_readable(r, 0.05) is False
        assert time.monotonic() - t0 >= 0.05
        os.write(w, b"x")
        assert hil_core.wait_readable(r, 0.0) is True
        waiter = hil_core.Waiter(LOCKSTEP_SPIN_S)
        assert waiter.spinning and waiter.wait(r, 1.0) is True and waiter.waits_spun == 1 and waiter.spun_pct == 100.0
    finally:
        os.close(r)
        os.close(w)


def test_a_waiter_spins_then_sleeps_until_the_peer_writes():
    r, w = os.pipe()
    try:
        waiter = hil_core.Waiter(0.001)
        threading.Timer(0.05, os.write, (w, b"x")).start()  # long after the spin: the sleep sees it
        t0 = time.monotonic()
        assert waiter.wait(r, 2.0) is True
        assert 0.04 <= time.monotonic() - t0 < 1.5
        os.read(r, 1)
        t0 = time.monotonic()
        assert waiter.wait(r, 0.02) is False and time.monotonic() - t0 >= 0.02  # spin, then the rest asleep
        never = hil_core.Waiter(0.0)
        assert never.spinning is False and never.wait(r, 0.0) is False and never.waits_spun == 0 and never.spun_pct == 0.0
    finally:
        os.close(r)
        os.close(w)


def test_a_peer_that_closes_wakes_the_wait_and_the_read_names_the_link():
    link = PtyLink()
    slave = os.open(link.slave_path, os.O_RDWR | os.O_NOCTTY)
    link.release_slave()
    os.close(slave)  # the far end goes away: the wait returns, the read says so
    waiter = hil_core.Waiter(LOCKSTEP_SPIN_S)
    t0 = time.monotonic()
    with pytest.raises(LinkClosedError, match=f"link pty:{link.slave_path}"):
        link.read(2.0, waiter.wait)
    assert time.monotonic() - t0 < 1.0
    link.close()
    with pytest.raises(LinkClosedError, match="need an open fd"):
        link.read(0.1, waiter.wait)  # closed here: fd -1


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="spin_s 0.5 must be in 0..0.1"):
        hil_core.Waiter(0.5)
    with pytest.raises(ValueError, match="timeout_s Some\\(-1.0\\)"):
        hil_core.wait_readable(0, -1.0)
