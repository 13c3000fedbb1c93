"""Clocks that pace the bench: lockstep for an FC that follows HIL time, real time for hardware."""
from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import Callable


class Clock(ABC):
    """Decides when the bench may start the control period that begins at sim_time_s."""

    lockstep: bool

    @abstractmethod
    def wait_until(self, sim_time_s: float, idle: Callable[[float], None] | None = None) -> None:
        """Return when the period may start; `idle(timeout_s)` may be called to spend waiting time."""


class LockstepClock(Clock):
    """Sim time advances only when the FC has answered; the bench never waits on the wall."""

    lockstep = True

    def wait_until(self, sim_time_s: float, idle: Callable[[float], None] | None = None) -> None:
        return None


class RealtimeClock(Clock):
    """Sim time follows the wall clock from the first call; late periods are counted, not skipped.

    It sleeps until shortly before the deadline, then spins: time.sleep alone overshoots by
    ~0.1 ms here, more than the 0.2 ms period-error budget."""

    lockstep = False
    SPIN_S = 0.0005

    def __init__(self, period_s: float | None = None) -> None:
        self._wall0: float | None = None
        self._sim0 = 0.0
        self.period_s = period_s
        self.late_periods = 0             # started after their deadline
        self.missed_deadlines = 0         # started a whole period or more late
        self.errors_s: list[float] = []   # start time minus deadline, per period

    def wait_until(self, sim_time_s: float, idle: Callable[[float], None] | None = None) -> None:
        now = time.perf_counter()
        if self._wall0 is None:
            self._wall0, self._sim0 = now, sim_time_s
            self.errors_s.append(0.0)
            return
        target = self._wall0 + (sim_time_s - self._sim0)
        delay = target - now
        wait = idle or time.sleep
        while (left := target - time.perf_counter()) > self.SPIN_S:
            wait(left - self.SPIN_S)  # e.g. the bench reading replies as they arrive
        while time.perf_counter() < target:
            pass
        error = time.perf_counter() - target
        self.errors_s.append(error)
        if delay < 0:
            self.late_periods += 1
            if self.period_s is not None and -delay >= self.period_s:
                self.missed_deadlines += 1
