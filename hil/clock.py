"""Clocks that pace the bench: lockstep for an FC that follows HIL time, real time for hardware."""
from __future__ import annotations

import time
from abc import ABC, abstractmethod


class Clock(ABC):
    """Decides when the bench may start the control period that begins at sim_time_s."""

    lockstep: bool

    @abstractmethod
    def wait_until(self, sim_time_s: float) -> None: ...


class LockstepClock(Clock):
    """Sim time advances only when the FC has answered; the bench never waits on the wall."""

    lockstep = True

    def wait_until(self, sim_time_s: float) -> None:
        return None


class RealtimeClock(Clock):
    """Sim time follows the wall clock from the first call; late periods are counted, not skipped."""

    lockstep = False

    def __init__(self) -> None:
        self._wall0: float | None = None
        self._sim0 = 0.0
        self.late_periods = 0

    def wait_until(self, sim_time_s: float) -> None:
        now = time.perf_counter()
        if self._wall0 is None:
            self._wall0, self._sim0 = now, sim_time_s
            return
        target = self._wall0 + (sim_time_s - self._sim0)
        delay = target - now
        if delay > 0:
            time.sleep(delay)
        else:
            self.late_periods += 1
