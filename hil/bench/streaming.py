"""Real time against an FC that streams its commands at its own rate (PX4 HITL on a serial
port): no reply per HIL_SENSOR, so each period applies the latest command received, whenever it
came, and records how old it was.

The native thread that owns the link (hil/bench/realtime.py DeadlineLink) reads it all the time
and stamps every HIL_ACTUATOR_CONTROLS on arrival, so a firmware that writes its port blocking
is never held up, and a command's age is measured from its arrival on the wire. HIL_ACTUATOR_
CONTROLS.time_usec is the firmware's own clock here, not an echo of the sensor frame's.
"""
from __future__ import annotations

import math
import time

import hil_core
from pymavlink.dialects.v20 import common as mavlink

from bridges.link import LinkClosedError

from hil.bench.config import BenchConfig
from hil.bench.fc_link import FcLink
from hil.bench.pacing import NO_CONTROLS
from hil.bench.realtime import RealtimePacing
from hil.bench.tap import RecordingTap

_HIL_ACTUATOR_CONTROLS = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS


def _q_ms(xs: list[float], p: float) -> float:
    return xs[round(p * (len(xs) - 1))] * 1e3 if xs else math.nan


class StreamingRealtimePacing(RealtimePacing):
    """The wall clock, frames written at deadlines, and the FC's latest command applied."""

    BOOT_TIMEOUT_S = 30.0   # wall time from the first HIL_SENSOR to the FC's first command
    SIGNAL_LOSS_S = 0.5     # an actuator's own failsafe: no command for this long, and it stops

    def __init__(self, fc: FcLink, tap: RecordingTap, config: BenchConfig, period_s: float) -> None:
        super().__init__(fc, tap, config, period_s)
        self.commands = 0                 # HIL_ACTUATOR_CONTROLS taken
        self.no_new_cmd = 0               # periods with no command newer than the last period's
        self.ages_s: list[float] = []     # per period: apply time minus the latest command's arrival
        self.gaps_s: list[float] = []     # arrival to arrival of consecutive commands
        self.last_mode = 0                # HIL_ACTUATOR_CONTROLS.mode of the latest command
        self._last_arrival_ns = 0
        self._first_write_s: float | None = None
        self._cut_until_s = 0.0   # wall time the last injected blackout was seen on
        self._heard_s = 0.0       # wall time the link last brought any frame
        self.signal_lost = False  # the actuators' failsafe holds them (SIGNAL_LOSS_S without a command)
        self.written_ns = 0       # when this period's frames went out (native stamp)
        # (arrival ns, controls) of every command, when a benchmark asks (None: not kept)
        self.command_log: list[tuple[int, list[float]]] | None = None
        self._stream_marks = (0, 0, 0, 0, 0, 0)  # errors, ages, gaps, no_new_cmd, commands, missed at the last stats
        # a firmware's stream has gaps of its own (PX4's mavlink thread is one of some 30), so
        # the target may ask for a longer silence than the emulated FC's 0.1 s before a stall
        self.stall_timeout_s = max(self.config.stall_timeout_s, self.fc.target.stall_timeout_s)

    @property
    def booting(self) -> bool:
        return self.commands == 0

    def exchange(self, t_us: int, fc_up: bool) -> list[float] | None:
        link, writer = self.link, self.writer
        assert link is not None and writer is not None
        seq = link.last_seq if link.last_seq is not None else writer.submit(b"", self._deadline_ns)
        try:  # the write at the deadline only: no reply is this period's own
            _, written_ns, _ = writer.wait_reply(seq, self.WRITE_TIMEOUT_S, None, 0.0)
        except (OSError, TimeoutError) as exc:
            raise self.fc.error(t_us, str(exc)) from exc
        self.errors_s += writer.take_errors()
        self.missed_deadlines = writer.counts[2] + self.passed_deadlines
        link.deadline_ns = 0
        if not fc_up:
            return list(NO_CONTROLS)
        self.written_ns = written_ns
        if self._first_write_s is None:
            self._first_write_s = written_ns * 1e-9
        self._take_stream(t_us)
        self._check_alive(t_us)
        return self._signal(t_us)

    def _signal(self, t_us: int) -> list[float]:
        """The latest command, or none once it is older than the actuators' signal-loss limit:
        an ESC or a servo that hears nothing for that long stops, whatever the link does."""
        age_s = (hil_core.monotonic_ns() - self._last_arrival_ns) * 1e-9
        lost = bool(self._last_arrival_ns) and age_s > self.SIGNAL_LOSS_S
        if lost != self.signal_lost:
            self.signal_lost = lost
            self.tap.event("commands_lost" if lost else "commands_back", after_s=self.SIGNAL_LOSS_S)
        return list(NO_CONTROLS) if lost else self.last_controls

    def _take_stream(self, t_us: int) -> None:
        """The commands the native thread read since the last period: the latest stands."""
        assert self.fc.endpoint is not None and self.writer is not None
        try:
            frames = self.fc.endpoint.drain()  # what the native thread read: no syscall
        except LinkClosedError as exc:
            raise self.fc.error(t_us, str(exc)) from exc
        if frames:
            self._heard_s = time.monotonic()
        taken: list[list[float]] = []
        for f in frames:
            msg = f.msg
            if msg.get_msgId() == _HIL_ACTUATOR_CONTROLS:
                taken.append(list(msg.controls))
                self.last_mode = msg.mode
            else:
                self.fc.other(f)  # PX4's telemetry shares the port: the ground station's
        if taken:
            self.last_controls = taken[-1]
        self.commands += len(taken)
        # the native stamps of the commands that got through (a link fault drops after the read)
        stamps = self.writer.take_replies()
        arrivals = [at for _, at in stamps[len(stamps) - len(taken):]] if taken else []
        if self.command_log is not None:
            self.command_log += zip(arrivals, taken[len(taken) - len(arrivals):])
        if arrivals:
            if self._last_arrival_ns:
                self.gaps_s.append((arrivals[0] - self._last_arrival_ns) * 1e-9)
            self.gaps_s += [(b - a) * 1e-9 for a, b in zip(arrivals, arrivals[1:])]
            self._last_arrival_ns = arrivals[-1]
        elif self._last_arrival_ns:
            self.no_new_cmd += 1
        if self._last_arrival_ns:
            self.ages_s.append((hil_core.monotonic_ns() - self._last_arrival_ns) * 1e-9)
        if t_us >= self._next_stats_us:
            self._next_stats_us = t_us + 1_000_000
            self.tap.keep("realtime", t_us * 1000, self.stats())

    def _check_alive(self, t_us: int) -> None:
        """A link that falls silent is a stalled FC; a stream that never starts, a boot that never
        ended. Commands that stop while the FC still talks (PX4's flight termination) are no stall:
        the actuators' failsafe takes them (`_signal`)."""
        now = time.monotonic()
        if self._cut():
            self._cut_until_s = now  # the bench cut the link itself: its silence is no stall
        if self._last_arrival_ns:
            silent_s = now - max(self._heard_s, self._cut_until_s)
            if silent_s > self.stall_timeout_s:
                raise self.fc.error(t_us, f"stalled: nothing on the link for {silent_s:.3f} s "
                                          f"(limit {self.stall_timeout_s} s, real time)")
        elif self._first_write_s is not None and now - self._first_write_s > self.BOOT_TIMEOUT_S:
            raise self.fc.error(t_us, f"no HIL_ACTUATOR_CONTROLS within {self.BOOT_TIMEOUT_S:g} s (wall) of "
                                      f"the first HIL_SENSOR: it never finished booting")
        reason = self.fc.target.health()
        if reason:
            raise self.fc.error(t_us, reason)

    def _cut(self) -> bool:
        """An injected blackout of the HIL link is on now (LinkFault: nothing crosses)."""
        faulty = self.fc.faulty.get("hil")
        return faulty is not None and faulty.blacked_out()

    def stats(self) -> dict:
        """Since the last call: period error, command age at apply, the stream's rate and gaps,
        periods with no new command."""
        e0, a0, g0, n0, c0, m0 = self._stream_marks
        errs, ages, gaps = sorted(self.errors_s[e0:]), sorted(self.ages_s[a0:]), sorted(self.gaps_s[g0:])
        self._stream_marks = (len(self.errors_s), len(self.ages_s), len(self.gaps_s), self.no_new_cmd, self.commands,
                              self.missed_deadlines)
        span_s = len(errs) * self.period_s
        return {"periods": len(errs), "period_err_p50_ms": _q_ms(errs, 0.5), "period_err_p99_ms": _q_ms(errs, 0.99),
                "cmd_age_p50_ms": _q_ms(ages, 0.5), "cmd_age_p99_ms": _q_ms(ages, 0.99),
                "actuator_rate_hz": (self.commands - c0) / span_s if span_s else math.nan,
                "actuator_gap_p99_ms": _q_ms(gaps, 0.99), "actuator_gap_max_ms": gaps[-1] * 1e3 if gaps else math.nan,
                "no_new_cmd": self.no_new_cmd - n0, "missed_deadlines": self.missed_deadlines - m0}

    def summary(self) -> str:
        ages = sorted(self.ages_s)
        return (f"streamed commands: {self.commands}, command age p50 {_q_ms(ages, 0.5):.2f} ms, "
                f"p99 {_q_ms(ages, 0.99):.2f} ms; periods with no new command {self.no_new_cmd}; "
                f"missed deadlines {self.missed_deadlines}")

    def reset_replies(self) -> None:
        super().reset_replies()
        self._last_arrival_ns = 0
