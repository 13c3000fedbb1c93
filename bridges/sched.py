"""Real-time scheduling of the thread that serves a link on the wall clock.

In real time the bench's period thread and the FC's loop must run when their deadline comes,
whatever else the machine is doing (a build, a browser, `yes > /dev/null`): the Linux
scheduler's SCHED_FIFO gives a thread its core as soon as it is runnable, ahead of every
ordinary process. Both only block between their periods (reads with timeouts, waits on the
deadline writer), so they take only what their period needs. SCHED_FIFO needs root or
CAP_SYS_NICE; without it the thread stays as it was, and `Scheduling.note` says why.
"""
from __future__ import annotations

import os
from dataclasses import dataclass


@dataclass(frozen=True)
class Scheduling:
    """What a thread ran with before `raise_to_fifo`, to give back in `restore`."""
    policy: int
    priority: int
    note: str   # "SCHED_FIFO <priority>", or why it is not


def raise_to_fifo(priority: int) -> Scheduling:
    """SCHED_FIFO at `priority` (1-99) for the calling thread, where the system allows it."""
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))  # pid 0: this thread
        note = f"SCHED_FIFO {priority}"
    except OSError as exc:
        note = f"SCHED_OTHER (SCHED_FIFO refused: {exc.strerror or exc})"
    return Scheduling(before[0], before[1], note)


def restore(s: Scheduling) -> None:
    """Give the calling thread back the policy it had (a test process runs on after a bench)."""
    try:
        os.sched_setscheduler(0, s.policy, os.sched_param(s.priority))
    except OSError:
        pass
