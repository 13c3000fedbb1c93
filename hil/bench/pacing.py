"""How a control period meets the flight controller: lockstep or real time, two classes.

- `LockstepPacing`: sim time advances only when the FC has answered. The bench writes the
  period's frames at once and waits for HIL_ACTUATOR_CONTROLS(time_usec) of this period.
- `RealtimePacing`: sim time follows the wall clock, as real hardware runs. A native thread
  (`hil_core.DeadlineWriter`, native/src/pacer.rs) owns the HIL link: it writes each period's
  frames at the period's absolute deadline, without the GIL, and reads whatever the FC sends
  as it arrives, timestamping each HIL_ACTUATOR_CONTROLS. The bench prepares a period ahead
  (sensors, frames, recording), so a pause of the Python process shorter than that slack
  leaves no trace on the wire, and then waits, in one native call, until this period's reply
  has come or `reply_window_s` after the write has passed; without it, it goes on with the
  latest command, as firmware that does not wait would. Round trips are the native thread's
  stamps (write to arrival), not the moment Python got round to reading.
  A period found more than a period late before it starts (the machine paused the bench)
  is not caught up with a burst of old frames: the schedule moves on to the next deadline
  and sim time goes on from where it was, so a pause costs real-time factor, never a burst
  to the FC. Each deadline passed that way counts as missed, as the native floor counts.

- `SitlJsonPacing`: ArduPilot SITL paces the physics itself over its JSON backend
  (hil/sitl_json.py). It sends a servo frame and waits for the physics' reply before its next
  one, at SIM_RATE_HZ (1200 Hz, three frames a 400 Hz period). The bench's period is the frames
  that fill it: each is taken, applied and stepped as it comes, one physics step each.

All are used by `Bench.step` the same way: `begin(sim_time_s)` before the period's frames,
`period(t_us, fc_up, written_s)` after them: the exchange with the FC, the actuators and the
physics. The HIL pacings share one `period`: `controls(t_us, fc_up)`, then the bench's CAN
exchange, actuators and physics step.
"""
from __future__ import annotations

import math
import os
import time
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, ClassVar

import hil_core
from pymavlink.dialects.v20 import common as mavlink

from bridges import sched
from bridges.link import LOCKSTEP_SPIN_S, Link, LinkClosedError, LinkError, Wait

from hil.targets.sitl_json import SitlJsonServer, SitlRateError

if TYPE_CHECKING:
    from hil.bench.bench import Bench

_HIL_ACTUATOR_CONTROLS = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
NO_CONTROLS = [0.0] * 16  # no FC: no PWM, the propellers' ESCs stop


class Pacing(ABC):
    lockstep: ClassVar[bool]
    # the bench's clock starts this many periods in: a firmware reads HIL time_usec 0 as "no
    # time yet" (PX4), so the first HIL_SENSOR carries one period
    start_periods: ClassVar[int] = 1

    def __init__(self, bench: "Bench") -> None:
        self.bench = bench
        self.last_controls: list[float] = list(NO_CONTROLS)

    def attach(self) -> None:
        """The HIL link is open: take what the pacing needs of it."""

    @abstractmethod
    def begin(self, sim_time_s: float) -> None:
        """Before the period's frames are written."""

    @abstractmethod
    def controls(self, t_us: int, fc_up: bool) -> list[float]:
        """After the period's frames are written: the HIL controls this period applies."""

    def period(self, t_us: int, fc_up: bool, written_s: float) -> None:
        """After the period's frames are written (perf_counter `written_s`): this period's
        controls from the FC, the CAN commands, the actuators, the physics."""
        b, tm, pc = self.bench, self.bench.timing, time.perf_counter
        hil_controls = self.controls(t_us, fc_up)
        controls = b._exchange(t_us, fc_up, hil_controls)
        t0 = pc()
        b._apply(t_us, controls, hil_controls)
        t1 = pc()
        b._physics_step(t_us)
        tm.reply_s += t0 - written_s
        tm.apply_s += t1 - t0
        tm.physics_s += pc() - t1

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

    def __init__(self, bench: "Bench") -> None:
        super().__init__(bench)
        self.waiter = hil_core.Waiter(LOCKSTEP_SPIN_S)  # spins for the reply while that pays
        self.matched = 0     # periods whose reply came with their own time_usec
        self.unmatched = 0   # HIL_ACTUATOR_CONTROLS with another period's time_usec (skipped)

    def begin(self, sim_time_s: float) -> None:
        return None

    def controls(self, t_us: int, fc_up: bool) -> list[float]:
        if not fc_up:
            return list(NO_CONTROLS)
        b = self.bench
        assert b.endpoint is not None
        deadline = time.perf_counter() + b.config.fc_timeout_s
        while True:
            now = time.perf_counter()
            try:
                frames = b.endpoint.receive(min(0.1, max(0.0, deadline - now)), self.waiter.wait)
            except LinkClosedError as exc:
                raise b._fc_error(t_us, str(exc)) from exc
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
                        b._hil_other(f)
                if found is not None:
                    self.matched += 1
                    self.last_controls = list(found)
                    return self.last_controls
            if time.perf_counter() >= deadline:  # also when frames flow but none is this period's reply
                raise b._fc_error(t_us, f"no reply within {b.config.fc_timeout_s} s (wall); "
                                        f"{self.unmatched} replies so far for another period")
            if not frames:
                reason = b.target.health()
                if reason:
                    raise b._fc_error(t_us, reason)


class FreeRunLockstepPacing(LockstepPacing):
    """PX4's lockstep, as Gazebo's plugin paces it: the sim runs free, a period at a time, until
    the FC's first HIL_ACTUATOR_CONTROLS (PX4 sends none until its outputs exist, and needs sim
    time to get there); from then on each period waits for its reply, as `LockstepPacing`."""

    def __init__(self, bench: "Bench") -> None:
        super().__init__(bench)
        self.replying = False
        self.free_periods = 0   # periods stepped before the FC's first reply

    def controls(self, t_us: int, fc_up: bool) -> list[float]:
        if self.replying or not fc_up:
            return super().controls(t_us, fc_up)
        b = self.bench
        assert b.endpoint is not None
        try:
            frames = b.endpoint.drain()
        except LinkClosedError as exc:
            raise b._fc_error(t_us, str(exc)) from exc
        for f in frames:
            if f.msg.get_msgId() == _HIL_ACTUATOR_CONTROLS:
                self.replying = True
                self.last_controls = list(f.msg.controls)
            else:
                b._hil_other(f)
        self.free_periods += not self.replying
        return self.last_controls


class DeadlineLink(Link):
    """A link whose writes go out from the native deadline thread at the current period's
    deadline (or at once, before the clock starts), and whose reads are what that thread has
    read: the fd is the thread's alone."""

    def __init__(self, inner: Link, writer: "hil_core.DeadlineWriter") -> None:
        self.inner = inner
        self.url = inner.url
        self.writer = writer
        self.deadline_ns = 0
        self.last_seq: int | None = None  # the last write of this period, if any

    def fileno(self) -> int:
        return self.inner.fileno()

    def read(self, timeout_s: float | None, wait: Wait = hil_core.wait_readable) -> bytes:
        """What the writer's thread has read (it does the waiting, natively)."""
        try:
            return self.writer.read(1e9 if timeout_s is None else timeout_s)
        except OSError as exc:
            raise LinkClosedError(str(exc)) from exc

    def _read_ready(self) -> bytes:
        return self.read(0.0)

    def write(self, data: bytes) -> None:
        self.last_seq = self.writer.submit(data, self.deadline_ns)

    def close(self) -> None:
        # the thread first: it polls the fd, whose number a later open could give another file
        self.writer.close()
        self.inner.close()


class RealtimePacing(Pacing):
    """The wall clock; frames written at absolute deadlines, and replies timestamped as they
    arrive, by a native thread."""

    lockstep = False
    PERIOD_THREAD_PRIORITY = 40
    WRITE_TIMEOUT_S = 2.0  # the deadline thread must have written by then, or the link is stuck

    def __init__(self, bench: "Bench") -> None:
        super().__init__(bench)
        self.period_s = bench.physics.control_period_s
        window = bench.config.reply_window_s
        self.reply_window_s = bench.target.reply_window_s if window is None else window
        self.writer: hil_core.DeadlineWriter | None = None
        self.link: DeadlineLink | None = None
        self._anchor: tuple[int, float] | None = None   # (wall ns, sim s) of the first period
        self._deadline_ns = 0
        self.errors_s: list[float] = []   # write time minus deadline, per period
        self.missed_deadlines = 0         # written a whole period or more late, or passed by (below)
        self.passed_deadlines = 0         # deadlines the schedule moved past after a pause
        self.rtt_s: list[float] = []      # HIL_SENSOR written -> its reply read (native stamps)
        self.stale_commands = 0           # periods that went on with an older period's command
        self.replies = 0                  # HIL_ACTUATOR_CONTROLS taken
        self.free_periods = 0             # periods before the FC's first reply, while `booting`
        self._sent_ns: dict[int, int] = {}  # time_usec -> when its frames were written
        # stall detection: since when the FC has left frames unanswered. It starts at the first
        # write after the last reply, so a pause of the bench itself (nothing written) is no stall
        self._unanswered_since: float | None = None
        self._next_stats_us = 1_000_000
        self._marks = (0, 0, 0, 0)        # errors, round trips, missed, stale at the last stats
        self._sched: sched.Scheduling | None = None

    @property
    def policy(self) -> str:
        if self.writer is None or self._sched is None:
            return "not started"
        return f"deadline writer {self.writer.policy}, period thread {self._sched.note}"

    @property
    def booting(self) -> bool:
        """The FC's unanswered periods are its boot (FreeStartRealtimePacing), not stale commands."""
        return False

    def attach(self) -> None:
        b = self.bench
        assert b.endpoint is not None
        inner = b.endpoint.link
        try:
            fd = inner.fileno()
        except (OSError, ValueError) as exc:
            raise LinkError(f"link {inner.url}: real time needs a file descriptor to write at deadlines ({exc})") from exc
        reply = (_HIL_ACTUATOR_CONTROLS, mavlink.MAVLink_hil_actuator_controls_message.crc_extra)
        os.set_blocking(fd, False)  # the thread reads until EAGAIN: a blocking socket (tcpin) would hold it
        self.writer = hil_core.DeadlineWriter(fd, self.period_s, reply, name=inner.url)
        self.link = DeadlineLink(inner, self.writer)
        b.endpoint.link = self.link
        # the period's Python (sensors, physics, encoding) must be ready by the deadline, so it
        # runs ahead of ordinary processes too, below the writer (50) and the FC's loop (45)
        self._sched = sched.raise_to_fifo(self.PERIOD_THREAD_PRIORITY)

    def begin(self, sim_time_s: float) -> None:
        assert self.link is not None
        if self._anchor is None:
            self._anchor = (hil_core.monotonic_ns(), sim_time_s)
        wall0, sim0 = self._anchor
        deadline = wall0 + round((sim_time_s - sim0) * 1e9)
        late_ns = hil_core.monotonic_ns() - deadline
        period_ns = round(self.period_s * 1e9)
        if late_ns > period_ns:  # paused: move on to the next deadline, phase kept
            passed = late_ns // period_ns + 1
            self.passed_deadlines += passed
            self._anchor = (wall0 + passed * period_ns, sim0)
            deadline += passed * period_ns
            if self._unanswered_since is not None:
                # a pause of the machine stops the FC too: the stall limit counts the time the
                # bench ran, not the deadlines the pause passed by
                self._unanswered_since += passed * self.period_s
        self._deadline_ns = deadline
        self.link.deadline_ns = self._deadline_ns
        self.link.last_seq = None

    def controls(self, t_us: int, fc_up: bool) -> list[float]:
        b = self.bench
        link, writer = self.link, self.writer
        assert link is not None and writer is not None
        seq = link.last_seq if link.last_seq is not None else writer.submit(b"", self._deadline_ns)  # pace alone
        try:  # one wait: the write at the deadline, then this period's reply or the window's end
            _, written_ns, _ = writer.wait_reply(seq, self.WRITE_TIMEOUT_S, t_us if fc_up else None,
                                                 self.reply_window_s)
        except (OSError, TimeoutError) as exc:
            raise b._fc_error(t_us, str(exc)) from exc
        self.errors_s += writer.take_errors()
        self.missed_deadlines = writer.counts[2] + self.passed_deadlines
        link.deadline_ns = 0  # writes outside a period (a restart's hello) go at once
        if not fc_up:
            return list(NO_CONTROLS)
        self._sent_ns[t_us] = written_ns
        if self._unanswered_since is None:
            self._unanswered_since = written_ns * 1e-9
        return self._latest(t_us)

    def _latest(self, t_us: int) -> list[float]:
        """The latest reply in hand: this period's if it came within the window, as a
        firmware's fast loop answers within its period; late, the previous command stands."""
        b = self.bench
        assert b.endpoint is not None and self.writer is not None
        try:
            answered = self._take(b.endpoint.drain(), t_us)  # what the native thread read: no syscall
        except LinkClosedError as exc:
            raise b._fc_error(t_us, str(exc)) from exc
        for time_usec, arrived_ns in self.writer.take_replies():
            sent = self._sent_ns.pop(time_usec, None)
            if sent is not None:
                self.rtt_s.append((arrived_ns - sent) * 1e-9)
        if self.booting:
            self.free_periods += 1
        elif not answered:
            self.stale_commands += 1
        if t_us >= self._next_stats_us:
            self._next_stats_us = t_us + 1_000_000
            b._pending.append(("realtime", t_us * 1000, self.stats()))
        if len(self._sent_ns) > 1000:  # replies that never came: keep the map bounded
            for k in sorted(self._sent_ns)[:-1000]:
                del self._sent_ns[k]
        now = time.monotonic()
        since = self._unanswered_since
        if since is not None and not self.booting and now - since > b.config.stall_timeout_s:
            raise b._fc_error(t_us, f"stalled: no reply for {now - since:.3f} s of frames written "
                                    f"(limit {b.config.stall_timeout_s} s, real time)")
        reason = b.target.health()
        if reason:
            raise b._fc_error(t_us, reason)
        return self.last_controls

    def _take(self, frames: list, t_us: int) -> bool:
        """The FC's frames: its commands (the latest stands), the rest to the ground station
        when it shares this link. Whether this period's reply was among them."""
        b = self.bench
        answered = False
        for f in frames:
            msg = f.msg
            if msg.get_msgId() == _HIL_ACTUATOR_CONTROLS:
                self.last_controls = list(msg.controls)
                self._unanswered_since = None
                self.replies += 1
                answered = answered or msg.time_usec == t_us
            else:
                b._hil_other(f)
        return answered

    def stats(self) -> dict:
        """Jitter since the last call: period error (write minus deadline), sensor-to-actuator
        latency (HIL_SENSOR written to its reply read), missed deadlines, stale commands."""
        e0, r0, m0, s0 = self._marks
        errs = sorted(self.errors_s[e0:])
        rtts = sorted(self.rtt_s[r0:])
        self._marks = (e0 + len(errs), r0 + len(rtts), self.missed_deadlines, self.stale_commands)
        q = lambda xs, p: xs[round(p * (len(xs) - 1))] * 1e3 if xs else math.nan
        return {"periods": len(errs), "period_err_p50_ms": q(errs, 0.5), "period_err_p99_ms": q(errs, 0.99),
                "period_err_max_ms": errs[-1] * 1e3 if errs else math.nan, "latency_p50_ms": q(rtts, 0.5),
                "latency_p99_ms": q(rtts, 0.99), "latency_max_ms": rtts[-1] * 1e3 if rtts else math.nan,
                "missed_deadlines": self.missed_deadlines - m0, "stale_commands": self.stale_commands - s0}

    def summary(self) -> str:
        errs = sorted(abs(e) for e in self.errors_s)
        p99 = errs[int(0.99 * (len(errs) - 1))] * 1e3 if errs else math.nan
        return f"period error p99 {p99:.3f} ms; missed deadlines {self.missed_deadlines}"

    def reset_replies(self) -> None:
        self._unanswered_since = None  # stall detection starts again with the next write
        self._sent_ns.clear()
        if self.writer is not None:
            self.writer.take_replies()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        if self._sched is not None:
            sched.restore(self._sched)
            self._sched = None


class FreeStartRealtimePacing(RealtimePacing):
    """Real time for firmware that answers only once its outputs exist (PX4): until its first
    HIL_ACTUATOR_CONTROLS, unanswered periods are its boot, neither a stall nor stale commands,
    for up to BOOT_TIMEOUT_S of wall time."""

    BOOT_TIMEOUT_S = 30.0

    @property
    def booting(self) -> bool:
        return self.replies == 0

    def _latest(self, t_us: int) -> list[float]:
        out = super()._latest(t_us)
        since = self._unanswered_since
        if self.booting and since is not None and time.monotonic() - since > self.BOOT_TIMEOUT_S:
            raise self.bench._fc_error(t_us, f"no HIL_ACTUATOR_CONTROLS within {self.BOOT_TIMEOUT_S:g} s (wall) "
                                             f"of the first HIL_SENSOR: it never finished booting")
        return out


class SitlJsonPacing(Pacing):
    """ArduPilot SITL's own lockstep over its JSON backend: the period's servo frames, each
    applied and stepped as it comes (hil/sitl_json.py), then SITL's MAVLink of the period."""

    lockstep = True
    start_periods = 0  # SITL's JSON clock starts at 0, as its own physics backends do

    def __init__(self, bench: "Bench") -> None:
        super().__init__(bench)
        self.server: SitlJsonServer | None = None

    def attach(self) -> None:
        b = self.bench
        sock = getattr(b.target, "json_socket", None)
        if sock is None:
            raise LinkError(f"{b.target.describe()}: no JSON physics socket to serve")
        self.server = SitlJsonServer(b.plant, b.outputs,
                                     sock=sock, recorder=b.recorder, bench_rate_hz=b.params.physics.control_rate_hz)

    def begin(self, sim_time_s: float) -> None:
        return None

    def controls(self, t_us: int, fc_up: bool) -> list[float]:
        raise NotImplementedError("SITL's commands are PWM frames, applied as they come (period())")

    def period(self, t_us: int, fc_up: bool, written_s: float) -> None:
        b, srv, pc = self.bench, self.server, time.perf_counter
        assert srv is not None
        end_s = (t_us + b._period_us) * 1e-6 - 1e-9
        deadline = pc() + b.config.fc_timeout_s
        while b.physics.time_s < end_s:
            try:
                served = srv.serve_once(min(0.1, max(0.0, deadline - pc())))
            except SitlRateError as exc:
                raise b._fc_error(t_us, str(exc)) from exc
            if served:
                deadline = pc() + b.config.fc_timeout_s
                continue
            reason = b.target.health()
            if reason or pc() >= deadline:
                raise b._fc_error(t_us, reason or f"no servo frame within {b.config.fc_timeout_s} s (wall)")
        b.timing.reply_s += pc() - written_s
        b._hear_gcs(fc_up)

    def summary(self) -> str:
        st = self.stats()
        return (f"paced by SITL: {st.get('frames', 0)} frames ({st.get('placeholders', 0)} placeholders), "
                f"{st.get('lost', 0)} lost, {st.get('duplicates', 0)} duplicates, {st.get('resets', 0)} SITL restarts")

    def stats(self) -> dict:
        st = self.server.stats if self.server is not None else None
        return {} if st is None else {"frames": st.frames, "placeholders": st.placeholders, "duplicates": st.duplicates,
                                      "lost": st.lost, "resets": st.resets, "bad_packets": st.bad_packets}


_PACINGS: dict[str, type[Pacing]] = {"lockstep": LockstepPacing, "lockstep-free-start": FreeRunLockstepPacing,
                                     "realtime": RealtimePacing, "realtime-free-start": FreeStartRealtimePacing,
                                     "sitl-json": SitlJsonPacing}


def make_pacing(bench: "Bench", name: str) -> Pacing:
    """The pacing a target asks for (FcTarget.pacing)."""
    return _PACINGS[name](bench)
