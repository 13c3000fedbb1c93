"""Real-time scheduling of the period thread (bridges/sched.py): raised for a real-time bench,
given back when it closes, so the process (a test run, hil serve's caller) goes on as before."""
import os

import pytest

from bridges import sched


def test_raise_to_fifo_and_restore():
    before = os.sched_getscheduler(0)
    s = sched.raise_to_fifo(10)
    try:
        if s.note.startswith("SCHED_FIFO"):
            assert os.sched_getscheduler(0) == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 10
        else:  # not root, no CAP_SYS_NICE: said so, and nothing changed
            assert "refused" in s.note and os.sched_getscheduler(0) == before
    finally:
        sched.restore(s)
    assert os.sched_getscheduler(0) == before


def test_a_real_time_bench_runs_its_period_thread_fifo_and_gives_it_back(make_bench):
    from conftest import LENIENT_STALL_S, ground_scenario
    before = os.sched_getscheduler(0)
    b = make_bench("rt", fc="loopback:realtime", stall_timeout_s=LENIENT_STALL_S)
    ground_scenario(b, 0.2)
    policy = b.pacing.policy
    assert "period thread" in policy and "deadline writer" in policy, policy
    if "refused" not in policy:
        assert os.sched_getscheduler(0) == os.SCHED_FIFO
    fc_log = b.target.log_path
    b.close()
    assert os.sched_getscheduler(0) == before
    assert "emulated FC: real time, SCHED_" in fc_log.read_text()
