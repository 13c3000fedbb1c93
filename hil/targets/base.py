"""Flight-controller targets: what the bench talks to, described apart from how it is used.

A target knows how to bring its FC up, which link reaches it, and whether it is still alive.
Plans never see a device path; they get a bench, and the bench gets a target from `--fc`.
Targets are registered by name in hil/targets/registry.py, like python-can interfaces.
"""
from __future__ import annotations

import fcntl
import os
import re
import subprocess
import tempfile
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Callable

import can

from bridges.link import Link


class FcTargetError(RuntimeError):
    """The flight controller could not be brought up or reached."""


FIRMWARE_PARAM = re.compile(r"[A-Z][A-Z0-9_]{0,15}")  # a MAVLink parameter id: 16 characters at most


def firmware_params(target: str, items: dict[str, str]) -> dict[str, float]:
    """The NAME=VALUE options of a firmware target (`ardupilot-sitl:...,ATC_RAT_PIT_P=0.1`): its
    parameters, set before it boots. The names are the firmware's own, which the bench cannot
    list offline: only their form is checked here."""
    out: dict[str, float] = {}
    for name, value in items.items():
        if not FIRMWARE_PARAM.fullmatch(name):
            raise FcTargetError(f"--fc {target}: {name}={value}: not a parameter name (upper case, at most 16)")
        try:
            out[name] = float(value)
        except ValueError:
            raise FcTargetError(f"--fc {target}: {name}={value}: not a number") from None
    return out


@dataclass
class FcLinks:
    """The bench's ends of the links to one FC."""
    hil: Link | None           # the HIL link; None for firmware that takes its physics another way (SITL JSON)
    gcs: Link | None = None     # the ground-station port, where the bench plays the pilot
    can: can.BusABC | None = None  # the actuator CAN bus, for the bench's nodes, if there is one
    can_join: dict | None = None   # python-can keywords with which another process joins that bus


@dataclass(frozen=True)
class TargetOptions:
    """What the bench asks of every target, beyond its own `--fc` arguments."""
    signing_key: Path | None = None      # MAVLink 2 signing key file, for FCs the bench starts
    gcs_urls: tuple[str, ...] = ()       # loopback: the FC's GCS links go here, not to the bench (hil serve)
    realtime: bool = False               # loopback: run on the wall clock, no lockstep, as hardware does


class FcTarget(ABC):
    """One flight controller and the links to it."""

    lockstep: bool = True
    own_gcs_links: bool = False   # can send its GCS traffic to given addresses itself (TargetOptions.gcs_urls)
    firmware: str = "doublebee"   # whose modes and parameters it speaks: plans mark another (pytest.mark.firmware)
    gcs_late: bool = False        # its GCS link comes up in sim time, after the first periods (PX4's UDP MAVLink)
    output_map: Path | None = None  # its own output order ([outputs] file); else the vehicle file's
    can_node_map: Path | None = None  # the bench's nodes on its CAN bus (devices/node_map.py); else the vehicle file's [can]
    reply_window_s: float = 0.0005  # real time: how long a period waits for its reply (its round trip, measured)
    control_rate_hz: float | None = None  # its HIL sensor rate, where not the vehicle file's control rate
    stall_timeout_s: float = 0.0    # real time: the least silence taken for a stall (else the bench's)

    def unavailable(self) -> str | None:
        """Why this target cannot run on this machine (a plan is skipped with it), or None."""
        return None

    @property
    def pacing(self) -> str:
        """How the bench paces this FC (hil/bench/pacing.py): lockstep or real time on the HIL link."""
        return "lockstep" if self.lockstep else "realtime"

    def heard_on_hil(self) -> bool:
        """Whether the bench waits for the FC's first HEARTBEAT on the HIL link before the
        first period (firmware that paces the physics itself boots in sim time instead)."""
        return True

    @abstractmethod
    def open(self) -> FcLinks:
        """Bring the FC up (if the bench owns it) and return the bench's ends of its links."""

    def link_up(self) -> None:
        """Called once the FC has been heard on the link."""

    @abstractmethod
    def health(self) -> str | None:
        """None while the FC looks alive, else why not (for error messages)."""

    @abstractmethod
    def close(self) -> dict:
        """Shut down; return whatever statistics the FC left."""

    def kill(self) -> None:
        """Fault injection: the FC dies at once (SIGKILL for a process the bench started)."""
        raise NotImplementedError(f"{self.describe()}: the bench cannot kill this flight controller "
                                  f"(power-cycle real hardware yourself)")

    def restart(self, clock_us: int) -> None:
        """Start the FC again after kill(), on the same links; clock_us is HIL time now (its
        clock at boot, which lockstep signing timestamps start from)."""
        raise NotImplementedError(f"{self.describe()}: the bench cannot restart this flight controller")

    @abstractmethod
    def describe(self) -> str: ...


def process_health(what: str, proc: subprocess.Popen | None, log_path: Path) -> str | None:
    """None while a firmware process the bench started runs; else what became of it, with the
    last lines of its log."""
    if proc is None:
        return f"{what} not started"
    code = proc.poll()
    if code is None:
        return None
    tail = log_path.read_text(errors="replace").strip().splitlines()[-3:] if log_path.exists() else []
    return f"{what} (pid {proc.pid}) exited with code {code}" + (f"; its log ends: {' | '.join(tail)}" if tail else "")


def find_firmware(given: str, env_var: str, shared: Path, found: Callable[[Path], bool]) -> tuple[Path | None, list[str]]:
    """A firmware build from `--fc` (given), else $env_var, else ../shared, the first that
    `found` accepts (absolute), and where it was looked for, for a message that names them."""
    looked = []
    for source, path in (("--fc", given), ("$" + env_var, os.environ.get(env_var, "")), ("shared", str(shared))):
        if not path:
            looked.append(f"{source} (not set)")
            continue
        looked.append(f"{source} {path}")
        if found(Path(path)):
            return Path(path).resolve(), looked
    return None, looked


def claim_instance(name: str, count: int, usable: Callable[[int], bool] = lambda i: True) -> tuple[int, IO]:
    """The first instance 0..count-1 of a firmware that no other bench on this machine holds (a
    lock file each in the temp folder, held while the returned file is open) and that `usable`
    accepts (its ports free), so runs can be side by side."""
    for i in range(count):
        lock = open(Path(tempfile.gettempdir()) / f"doublebee-{name}-{i}.lock", "w")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            lock.close()
            continue
        if usable(i):
            return i, lock
        lock.close()
    raise FcTargetError(f"{name}: no free instance (0-{count - 1})")


def stop_process(proc: subprocess.Popen | None, log: IO | None, grace_s: float) -> None:
    """SIGTERM, then SIGKILL after grace_s; close its log."""
    if proc is None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    if log is not None:
        log.close()
