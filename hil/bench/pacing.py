"""How a control period meets the flight controller, in lockstep: the pacings are classes,
one behaviour each, picked by the target's name for it (FcTarget.pacing, hil/bench/bench.py).

- `LockstepPacing`: sim time advances only when the FC has answered. The bench writes the
  period's frames at once and waits for HIL_ACTUATOR_CONTROLS(time_usec) of this period.
- `FreeRunLockstepPacing`: PX4's, as Gazebo's plugin paces it: free until its first reply.
- `SitlJsonPacing`: ArduPilot SITL paces the physics itself over its JSON backend
  (hil/targets/sitl_json.py). It sends a servo frame and waits for the physics' reply before
  its next one, at SIM_RATE_HZ (1200 Hz, three frames a 400 Hz period). The bench's period is
  the frames that fill it: each is taken, applied and stepped as it comes.
- Real time, on the wall clock: hil/bench/realtime.py.

The period (hil/bench/period.py) calls `begin(sim_time_s)` before the period's frames, and
`exchange(t_us, fc_up)` after them: this period's HIL controls, or None where the FC stepped
the plant itself.
"""
from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import ClassVar

import hil_core
from pymavlink.dialects.v20 import common as mavlink

from bridges.link import LOCKSTEP_SPIN_S, LinkClosedError, LinkError
from sim_server.actuators import OutputMap
from sim_server.plant import Plant

from hil.bench.can_side import CanSide
from hil.bench.config import BenchConfig
from hil.bench.fc_link import FcLink
from hil.bench.tap import RecordingTap
from hil.targets.sitl_json import SitlJsonServer, SitlRateError

_HIL_ACTUATOR_CONTROLS = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
NO_CONTROLS = [0.0] * 16  # no FC: no PWM, the propellers' ESCs stop


class Pacing(ABC):
    lockstep: ClassVar[bool]
    # the bench's clock starts this many periods in: a firmware reads HIL time_usec 0 as "no
    # time yet" (PX4), so the first HIL_SENSOR carries one period
    start_periods: ClassVar[int] = 1

    def __init__(self, fc: FcLink, tap: RecordingTap, config: BenchConfig, period_s: float) -> None:
        self.fc, self.tap, self.config, self.period_s = fc, tap, config, period_s
        self.last_controls: list[float] = list(NO_CONTROLS)

    def attach(self, plant: Plant, outputs: OutputMap, can: CanSide) -> None:
        """The FC's links are open: take what the pacing needs of them (a pacing that steps the
        plant frame by frame, SITL's, gives each frame to the CAN side)."""

    @abstractmethod
    def begin(self, sim_time_s: float) -> None:
        """Before the period's frames are written."""

    @abstractmethod
    def exchange(self, t_us: int, fc_up: bool) -> list[float] | None:
        """After the period's frames are written: the HIL controls this period applies, or
        None where the FC stepped the plant itself (SITL's JSON backend)."""

    def reset_replies(self) -> None:
        """A restarted FC: forget the replies awaited from its previous life."""

    def summary(self) -> str:
        """One line on how the run was paced, for `hil serve`'s last words."""
        return "lockstep"

    def close(self) -> None:
        pass


class LockstepPacing(Pacing):
    """One FC cycle per period: wait (wall time, fc_timeout_s) for this period's reply."""

    lockstep = True

    def __init__(self, fc: FcLink, tap: RecordingTap, config: BenchConfig, period_s: float) -> None:
        super().__init__(fc, tap, config, period_s)
        self.waiter = hil_core.Waiter(LOCKSTEP_SPIN_S)  # spins for the reply while that pays
        self.matched = 0     # periods whose reply came with their own time_usec
        self.unmatched = 0   # HIL_ACTUATOR_CONTROLS with another period's time_usec (skipped)

    def begin(self, sim_time_s: float) -> None:
        return None

    def exchange(self, t_us: int, fc_up: bool) -> list[float] | None:
        if not fc_up:
            return list(NO_CONTROLS)
        fc = self.fc
        assert fc.endpoint is not None
        deadline = time.perf_counter() + self.config.fc_timeout_s
        while True:
            now = time.perf_counter()
            try:
                frames = fc.endpoint.receive(min(0.1, max(0.0, deadline - now)), self.waiter.wait)
            except LinkClosedError as exc:
                raise fc.error(t_us, str(exc)) from exc
            if frames:
                found = None
                for f in frames:
                    msg = f.msg
                    if msg.get_msgId() == _HIL_ACTUATOR_CONTROLS:
                        if msg.time_usec == t_us:
                            found = msg.controls
                        else:
                            self.unmatched += 1
                    else:
                        fc.other(f)
                if found is not None:
                    self.matched += 1
                    self.last_controls = list(found)
                    return self.last_controls
            if time.perf_counter() >= deadline:  # also when frames flow but none is this period's reply
                raise fc.error(t_us, f"no reply within {self.config.fc_timeout_s} s (wall); "
                                        f"{self.unmatched} replies so far for another period")
            if not frames:
                reason = fc.target.health()
                if reason:
                    raise fc.error(t_us, reason)


class FreeRunLockstepPacing(LockstepPacing):
    """PX4's lockstep, as Gazebo's plugin paces it: the sim runs free, a period at a time, until
    the FC's first HIL_ACTUATOR_CONTROLS (PX4 sends none until its outputs exist, and needs sim
    time to get there); from then on each period waits for its reply, as `LockstepPacing`."""

    def __init__(self, fc: FcLink, tap: RecordingTap, config: BenchConfig, period_s: float) -> None:
        super().__init__(fc, tap, config, period_s)
        self.replying = False
        self.free_periods = 0   # periods stepped before the FC's first reply

    def exchange(self, t_us: int, fc_up: bool) -> list[float] | None:
        if self.replying or not fc_up:
            return super().exchange(t_us, fc_up)
        fc = self.fc
        assert fc.endpoint is not None
        try:
            frames = fc.endpoint.drain()
        except LinkClosedError as exc:
            raise fc.error(t_us, str(exc)) from exc
        for f in frames:
            if f.msg.get_msgId() == _HIL_ACTUATOR_CONTROLS:
                self.replying = True
                self.last_controls = list(f.msg.controls)
            else:
                fc.other(f)
        self.free_periods += not self.replying
        return self.last_controls


class SitlJsonPacing(Pacing):
    """ArduPilot SITL's own lockstep over its JSON backend: the period's servo frames, each
    applied and stepped as it comes (hil/targets/sitl_json.py), then SITL's MAVLink of the period."""

    lockstep = True
    start_periods = 0  # SITL's JSON clock starts at 0, as its own physics backends do

    def __init__(self, fc: FcLink, tap: RecordingTap, config: BenchConfig, period_s: float) -> None:
        super().__init__(fc, tap, config, period_s)
        self.server: SitlJsonServer | None = None
        self.plant: Plant | None = None

    def attach(self, plant: Plant, outputs: OutputMap, can: CanSide) -> None:
        target = self.fc.target
        sock = getattr(target, "json_socket", None)
        if sock is None:
            raise LinkError(f"{target.describe()}: no JSON physics socket to serve")
        self.plant = plant
        self.server = SitlJsonServer(plant, outputs, sock=sock, recorder=self.tap.recorder,
                                     bench_rate_hz=plant.params.physics.control_rate_hz,
                                     can_controls=can.frame_controls if can.nodes is not None else None)

    def begin(self, sim_time_s: float) -> None:
        return None

    def exchange(self, t_us: int, fc_up: bool) -> None:
        """SITL's servo frames until the period is stepped: each applied and stepped as it comes."""
        srv, plant, pc, timeout_s = self.server, self.plant, time.perf_counter, self.config.fc_timeout_s
        assert srv is not None and plant is not None
        end_s = (t_us + round(self.period_s * 1e6)) * 1e-6 - 1e-9
        deadline = pc() + timeout_s
        while plant.physics.time_s < end_s:
            try:
                served = srv.serve_once(min(0.1, max(0.0, deadline - pc())))
            except SitlRateError as exc:
                raise self.fc.error(t_us, str(exc)) from exc
            if served:
                deadline = pc() + timeout_s
                continue
            reason = self.fc.target.health()
            if reason or pc() >= deadline:
                raise self.fc.error(t_us, reason or f"no servo frame within {timeout_s} s (wall)")
        return None

    def summary(self) -> str:
        st = self.stats()
        return (f"paced by SITL: {st.get('frames', 0)} frames ({st.get('placeholders', 0)} placeholders), "
                f"{st.get('lost', 0)} lost, {st.get('duplicates', 0)} duplicates, {st.get('resets', 0)} SITL restarts")

    def stats(self) -> dict:
        st = self.server.stats if self.server is not None else None
        return {} if st is None else {"frames": st.frames, "placeholders": st.placeholders, "duplicates": st.duplicates,
                                      "lost": st.lost, "resets": st.resets, "bad_packets": st.bad_packets}
