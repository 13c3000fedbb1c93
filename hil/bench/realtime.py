"""Real time: sim time follows the wall clock, as real hardware runs.

A native thread (`hil_core.DeadlineWriter`, native/src/pacer.rs) owns the HIL link: it writes
each period's frames at the period's absolute deadline, without the GIL, and reads whatever the
FC sends as it arrives, timestamping each HIL_ACTUATOR_CONTROLS. The bench prepares a period
ahead (sensors, frames, recording), so a pause of the Python process shorter than that slack
leaves no trace on the wire. It then waits, in one native call, until this period's reply has
come or `reply_window_s` after the write has passed; without it, it goes on with the latest
command, as firmware that does not wait would. Round trips are the native thread's stamps.

A period found more than a period late before it starts (the machine paused the bench) is not
caught up with a burst of old frames: the schedule moves on to the next deadline and sim time
goes on from where it was. A pause costs real-time factor, never a burst to the FC; each
deadline passed that way counts as missed, as the native floor counts.
"""
from __future__ import annotations

import gc
import math
import os
import time

import hil_core
from pymavlink.dialects.v20 import common as mavlink

from bridges import sched
from bridges.link import Link, LinkClosedError, LinkError, Wait
from sim_server.actuators import OutputMap
from sim_server.plant import Plant

from hil.bench.can_side import CanSide
from hil.bench.config import BenchConfig
from hil.bench.fc_link import FcLink
from hil.bench.pacing import NO_CONTROLS, Pacing
from hil.bench.tap import RecordingTap

_HIL_ACTUATOR_CONTROLS = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS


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

    def __init__(self, fc: FcLink, tap: RecordingTap, config: BenchConfig, period_s: float) -> None:
        super().__init__(fc, tap, config, period_s)
        window = config.reply_window_s
        self.reply_window_s = fc.target.reply_window_s if window is None else window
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
        self.last_written_ns = 0
        # stall detection: since when the FC has left frames unanswered. It starts at the first
        # write after the last reply, so a pause of the bench itself (nothing written) is no stall
        self._unanswered_since: float | None = None
        self._next_stats_us = 1_000_000
        self._marks = (0, 0, 0, 0)        # errors, round trips, missed, stale at the last stats
        self._sched: sched.Scheduling | None = None
        self._frozen = False

    @property
    def policy(self) -> str:
        if self.writer is None or self._sched is None:
            return "not started"
        return f"deadline writer {self.writer.policy}, period thread {self._sched.note}"

    @property
    def booting(self) -> bool:
        """The FC's unanswered periods are its boot (FreeStartRealtimePacing), not stale commands."""
        return False

    def attach(self, plant: Plant, outputs: OutputMap, can: CanSide) -> None:
        endpoint = self.fc.endpoint
        assert endpoint is not None
        inner = endpoint.link
        try:
            fd = inner.fileno()
        except (OSError, ValueError) as exc:
            raise LinkError(f"link {inner.url}: real time needs a file descriptor to write at deadlines ({exc})") from exc
        reply = (_HIL_ACTUATOR_CONTROLS, mavlink.MAVLink_hil_actuator_controls_message.crc_extra)
        os.set_blocking(fd, False)  # the thread reads until EAGAIN: a blocking socket (tcpin) would hold it
        self.writer = hil_core.DeadlineWriter(fd, self.period_s, reply, name=inner.url)
        self.link = DeadlineLink(inner, self.writer)
        endpoint.link = self.link
        # the period's Python (sensors, physics, encoding) must be ready by the deadline, so it
        # runs ahead of ordinary processes too, below the writer (50) and the FC's loop (45)
        self._sched = sched.raise_to_fifo(self.PERIOD_THREAD_PRIORITY)

    def begin(self, sim_time_s: float) -> None:
        assert self.link is not None
        if self._anchor is None:
            # what the run set up is kept out of the collector's full passes: one over a plan's
            # objects took 64 ms mid-flight, 16 deadlines, and PX4 HITL sank 0.3 m meanwhile
            gc.freeze()
            self._frozen = True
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

    def exchange(self, t_us: int, fc_up: bool) -> list[float] | None:
        link, writer = self.link, self.writer
        assert link is not None and writer is not None
        seq = link.last_seq if link.last_seq is not None else writer.submit(b"", self._deadline_ns)  # pace alone
        try:  # one wait: the write at the deadline, then this period's reply or the window's end
            _, written_ns, _ = writer.wait_reply(seq, self.WRITE_TIMEOUT_S, t_us if fc_up else None,
                                                 self.reply_window_s)
        except (OSError, TimeoutError) as exc:
            raise self.fc.error(t_us, str(exc)) from exc
        self.errors_s += writer.take_errors()
        self.missed_deadlines = writer.counts[2] + self.passed_deadlines
        link.deadline_ns = 0  # writes outside a period (a restart's hello) go at once
        if not fc_up:
            return list(NO_CONTROLS)
        self._sent_ns[t_us] = written_ns
        self.last_written_ns = written_ns  # hil_core.monotonic_ns of the latest HIL frame written
        if self._unanswered_since is None:
            self._unanswered_since = written_ns * 1e-9
        return self._latest(t_us)

    def _latest(self, t_us: int) -> list[float]:
        """The latest reply in hand: this period's if it came within the window, as a
        firmware's fast loop answers within its period; late, the previous command stands."""
        fc = self.fc
        assert fc.endpoint is not None and self.writer is not None
        try:
            answered = self._take(fc.endpoint.drain(), t_us)  # what the native thread read: no syscall
        except LinkClosedError as exc:
            raise self.fc.error(t_us, str(exc)) from exc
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
            self.tap.keep("realtime", t_us * 1000, self.stats())
        if len(self._sent_ns) > 1000:  # replies that never came: keep the map bounded
            for k in sorted(self._sent_ns)[:-1000]:
                del self._sent_ns[k]
        now = time.monotonic()
        since = self._unanswered_since
        if since is not None and not self.booting and now - since > self.config.stall_timeout_s:
            raise self.fc.error(t_us, f"stalled: no reply for {now - since:.3f} s of frames written "
                                    f"(limit {self.config.stall_timeout_s} s, real time)")
        reason = fc.target.health()
        if reason:
            raise self.fc.error(t_us, reason)
        return self.last_controls

    def _take(self, frames: list, t_us: int) -> bool:
        """The FC's frames: its commands (the latest stands), the rest to the ground station
        when it shares this link. Whether this period's reply was among them."""
        answered = False
        for f in frames:
            msg = f.msg
            if msg.get_msgId() == _HIL_ACTUATOR_CONTROLS:
                self.last_controls = list(msg.controls)
                self._unanswered_since = None
                self.replies += 1
                answered = answered or msg.time_usec == t_us
            else:
                self.fc.other(f)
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
        if self._frozen:
            gc.unfreeze()
            self._frozen = False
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
            raise self.fc.error(t_us, f"no HIL_ACTUATOR_CONTROLS within {self.BOOT_TIMEOUT_S:g} s (wall) "
                                             f"of the first HIL_SENSOR: it never finished booting")
        return out


