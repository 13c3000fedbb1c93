"""Link faults, injected between a link and its endpoint (never in the FC): the bench wraps the
FC link it owns in a `FaultyLink`, so the real and the emulated FC meet the same faults.

Faults act on what the bench receives (`rx`) or sends (`tx`), seeded, so a faulty lockstep
run still replays: drop every byte for a while (a blackout, between two sim times), drop a read
or write with a probability, corrupt each byte with a probability (a random non-zero XOR),
duplicate a write, reorder two writes. Latency and jitter delay what is received by wall time,
so they belong to real-time runs (in lockstep no sim time passes while the bench waits).
`now_s` is the sim time, set by the bench each period.
"""
from __future__ import annotations

import random
import time
from dataclasses import dataclass, field

import hil_core

from .link import Link, Wait


@dataclass
class LinkFaults:
    blackout_until_s: float = -1.0   # nothing crosses between blackout_from_s and this sim time
    blackout_from_s: float = float("-inf")
    drop: float = 0.0                # probability a read or write is lost whole
    corrupt: float = 0.0             # probability each byte is corrupted
    duplicate: float = 0.0           # probability a write goes out twice
    reorder: float = 0.0             # probability a write is held back and goes out after the next one
    latency_s: float = 0.0           # rx: every read delivered this much later (wall time: real-time runs)
    jitter_s: float = 0.0            # rx: plus a uniform 0..jitter_s more, in order
    directions: tuple[str, ...] = ("rx", "tx")


@dataclass
class FaultStats:
    bytes_corrupted: int = 0
    chunks_dropped: int = 0
    chunks_duplicated: int = 0
    chunks_reordered: int = 0
    chunks_delayed: int = 0
    bytes_blacked_out: int = 0
    corrupted_offsets: list[int] = field(default_factory=list)  # rx stream offsets, for tests (first 100k)


def corrupt_bytes(data: bytes, p: float, rng: random.Random, stats: FaultStats | None = None,
                  offset: int = 0) -> bytes:
    """Each byte replaced with probability p by itself XOR a random non-zero byte."""
    if p <= 0.0 or not data:
        return data
    out = bytearray(data)
    for i in range(len(out)):
        if rng.random() < p:
            out[i] ^= rng.randrange(1, 256)
            if stats is not None:
                stats.bytes_corrupted += 1
                if len(stats.corrupted_offsets) < 100_000:
                    stats.corrupted_offsets.append(offset + i)
    return bytes(out)


class FaultyLink(Link):
    """Another link, with faults on the way in and out."""

    def __init__(self, inner: Link, faults: LinkFaults | None = None, seed: int = 0) -> None:
        self.inner = inner
        self.url = inner.url
        self.faults = faults or LinkFaults()
        self.stats = FaultStats()
        self.now_s = 0.0
        self._rng = random.Random(seed)
        self._rx_offset = 0
        self._held_tx: bytes | None = None
        self._delayed: list[tuple[float, bytes]] = []   # (due wall time, data), in order

    def fileno(self) -> int:
        return self.inner.fileno()

    def read(self, timeout_s: float | None, wait: Wait = hil_core.wait_readable) -> bytes:
        """As Link.read, with delayed data released when due (latency and jitter)."""
        if not self._delayed and not (self.faults.latency_s or self.faults.jitter_s):
            return self._filter(self.inner.read(timeout_s, wait))
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            now = time.monotonic()
            if self._delayed and self._delayed[0][0] <= now:
                out = b"".join(d for t, d in self._delayed if t <= now)
                self._delayed = [(t, d) for t, d in self._delayed if t > now]
                return out
            left_s = None if deadline is None else max(0.0, deadline - now)
            if self._delayed:
                left_s = self._delayed[0][0] - now if left_s is None else min(left_s, self._delayed[0][0] - now)
            data = self._filter(self.inner.read(left_s, wait))  # delayed data is queued, not returned
            if data:
                return data
            if deadline is not None and time.monotonic() >= deadline and not (
                    self._delayed and self._delayed[0][0] <= time.monotonic()):
                return b""

    def blacked_out(self) -> bool:
        """Nothing crosses now (a blackout: a cut cable, between two sim times)."""
        return self.faults.blackout_from_s <= self.now_s < self.faults.blackout_until_s

    def _read_ready(self) -> bytes:
        return self._filter(self.inner._read_ready())

    def _filter(self, data: bytes) -> bytes:
        """What the faults let through of data read from the inner link (its own waiting:
        a real-time link's bytes come from its native reader, not from select on its fd)."""
        f = self.faults
        if "rx" not in f.directions or not data:
            return data
        if self.blacked_out():
            self.stats.bytes_blacked_out += len(data)
            return b""
        if f.drop and self._rng.random() < f.drop:
            self.stats.chunks_dropped += 1
            return b""
        out = corrupt_bytes(data, f.corrupt, self._rng, self.stats, self._rx_offset)
        self._rx_offset += len(data)
        if f.latency_s or f.jitter_s:
            due = time.monotonic() + f.latency_s + self._rng.uniform(0.0, f.jitter_s)
            if self._delayed:
                due = max(due, self._delayed[-1][0])  # jitter delays, it does not reorder
            self._delayed.append((due, out))
            self.stats.chunks_delayed += 1
            return b""
        return out

    def write(self, data: bytes) -> None:
        f = self.faults
        if "tx" in f.directions:
            if self.blacked_out():
                self.stats.bytes_blacked_out += len(data)
                return
            if f.drop and self._rng.random() < f.drop:
                self.stats.chunks_dropped += 1
                return
            data = corrupt_bytes(data, f.corrupt, self._rng)
            if f.duplicate and self._rng.random() < f.duplicate:
                self.stats.chunks_duplicated += 1
                self.inner.write(data)
            if self._held_tx is not None:  # the held-back write goes out after this one
                held, self._held_tx = self._held_tx, None
                self.inner.write(data)
                self.inner.write(held)
                return
            if f.reorder and self._rng.random() < f.reorder:
                self.stats.chunks_reordered += 1
                self._held_tx = data
                return
        self.inner.write(data)

    def close(self) -> None:
        self.inner.close()
