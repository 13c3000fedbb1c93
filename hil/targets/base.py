"""Flight-controller targets: what the bench talks to, described apart from how it is used.

A target knows how to bring its FC up, which link reaches it, and whether it is still alive.
Plans never see a device path; they get a bench, and the bench gets a target from `--fc`.
Targets are registered by name, like python-can interfaces.
"""
from __future__ import annotations

import fcntl
import importlib
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Callable

import can

from bridges.can.hub import CanHub, HubBus, parse_scale
from bridges.link import Link, PtyLink, TcpInLink, UdpInLink, open_link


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
    reply_window_s: float = 0.0005  # real time: how long a period waits for its reply (its round trip, measured)

    def unavailable(self) -> str | None:
        """Why this target cannot run on this machine (a plan is skipped with it), or None."""
        return None

    @property
    def pacing(self) -> str:
        """How the bench paces this FC (hil/pacing.py): lockstep or real time on the HIL link."""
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


_TARGETS: dict[str, Callable[[str, Path, TargetOptions], FcTarget]] = {}


def register_target(name: str) -> Callable:
    def deco(factory: Callable[[str, Path, TargetOptions], FcTarget]) -> Callable[[str, Path, TargetOptions], FcTarget]:
        _TARGETS[name] = factory
        return factory
    return deco


# targets in modules of their own, imported when first asked for
_LAZY_TARGETS = {"ardupilot-sitl": "hil.targets.ardupilot", "px4-sitl": "hil.targets.px4"}


def check_target_spec(spec: str) -> Callable[[str, Path, TargetOptions], FcTarget]:
    """The factory for `loopback` or `NAME:ARGS`, or FcTargetError naming the known targets.
    A bare device path (`/dev/ttyACM0,921600`) means `serial:`, as in MAVProxy."""
    if spec.startswith("/"):
        return _TARGETS["serial"]
    name = spec.partition(":")[0]
    if name not in _TARGETS and name in _LAZY_TARGETS:
        importlib.import_module(_LAZY_TARGETS[name])  # registers itself
    factory = _TARGETS.get(name)
    if factory is None:
        known = sorted(set(_TARGETS) | set(_LAZY_TARGETS))
        raise FcTargetError(f"--fc {spec!r}: unknown flight controller target; known: {', '.join(known)}")
    return factory


def make_target(spec: str, workdir: Path, options: TargetOptions = TargetOptions()) -> FcTarget:
    args = spec if spec.startswith("/") else spec.partition(":")[2]
    return check_target_spec(spec)(args, workdir, options)


class OneLinkFc(FcTarget):
    """A flight controller the bench reaches over one link it opens, and does not start."""

    link: Link | None = None

    def health(self) -> str | None:
        return None  # the bench cannot see it but through its link

    def close(self) -> dict:
        if self.link is not None:
            self.link.close()
        return {}


@register_target("serial")
class SerialFc(OneLinkFc):
    """A real flight controller on a serial port (a Cube Orange's USB): `serial:/dev/ttyACM0,921600`.

    Real hardware cannot lockstep, so the bench runs in real time. Ground-station traffic
    shares the port, as on a Cube's USB; CAN is not bridged from here."""

    lockstep = False

    def __init__(self, args: str, workdir: Path, options: TargetOptions = TargetOptions()) -> None:
        self.url = args
        self.link: Link | None = None

    def open(self) -> FcLinks:
        self.link = open_link(self.url if "," in self.url else self.url + ",921600")
        return FcLinks(self.link)

    def describe(self) -> str:
        return f"flight controller on serial {self.url}"


@register_target("loopback")
class LoopbackFc(FcTarget):
    """The emulated FC (`python -m ci`) in its own process: HIL on a real pty pair, GCS on UDP,
    servos and wheel drivers on a CAN hub in the bench's process, whose local end is the bench's
    emulated actuator nodes (bridges/can/hub.py)."""

    lockstep = True
    own_gcs_links = True

    def __init__(self, args: str, workdir: Path, options: TargetOptions = TargetOptions()) -> None:
        self.options = options
        # `loopback:NAME=VALUE,...`: FC parameter overrides, and hub_scale=DTID:FACTOR for the hub
        # `realtime`: the FC runs on the wall clock with no lockstep flag, as real hardware does
        items = [a for a in args.split(",") if a]
        self.hub_scale = next((a.split("=", 1)[1] for a in items if a.startswith("hub_scale=")), None)
        self.lockstep = "realtime" not in items and not options.realtime
        self.args = [a for a in items if not a.startswith("hub_scale=") and a != "realtime"]
        self.workdir = workdir
        self.proc: subprocess.Popen | None = None
        self.link: PtyLink | None = None
        self.gcs: UdpInLink | None = None
        self.hub: CanHub | None = None
        self.stats_path = workdir / "fc_stats.json"
        self.log_path = workdir / "fc.log"

    def _start_hub(self) -> dict:
        """The loopback CAN bus: a socketcand hub on 127.0.0.1 in this process (docs/can.md).
        Returns how the FC (or any tool) joins it."""
        try:
            scale = parse_scale(self.hub_scale) if self.hub_scale else None
            self.hub = CanHub("127.0.0.1", 0, scale=scale, local=True)
        except (ValueError, OSError) as exc:
            raise FcTargetError(f"loopback CAN hub: hub_scale={self.hub_scale}: {exc}" if self.hub_scale
                                else f"loopback CAN hub: {exc}") from exc
        return {"interface": "hil_hub", "channel": "can0", "host": self.hub.host, "port": self.hub.port}

    def open(self) -> FcLinks:
        self.workdir.mkdir(parents=True, exist_ok=True)
        can_kw = self._start_hub()
        self.link = PtyLink()
        if self.options.gcs_urls:  # ground stations of their own (hil serve): the bench is not one
            gcs_args = [a for u in self.options.gcs_urls for a in ("--gcs", u)]
        else:
            # the GCS port: bound here first (a free port on loopback), the FC sends to it
            gcs = open_link("udpin:127.0.0.1:0")
            assert isinstance(gcs, UdpInLink)
            self.gcs = gcs
            gcs_args = ["--gcs", f"udpout:127.0.0.1:{gcs.port}"]
        can_spec = ",".join(f"{k}={v}" for k, v in can_kw.items())
        cmd = [sys.executable, "-m", "ci", "--link", self.link.peer_url, *gcs_args,
               "--can", can_spec, "--stats", str(self.stats_path)]
        if self.options.signing_key is not None:
            cmd += ["--signing-key", str(self.options.signing_key)]
        for a in self.args:
            cmd += ["--param", a]
        if not self.lockstep:
            cmd.append("--realtime")
        self._cmd = cmd
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT)
        assert self.hub is not None
        return FcLinks(self.link, self.gcs, can=HubBus(self.hub), can_join=can_kw)

    def kill(self) -> None:
        if self.proc is None:
            raise FcTargetError("emulated FC process not started")
        self.proc.kill()
        self.proc.wait()
        self._log.write(f"--- bench: FC process {self.proc.pid} killed (fault injection)\n".encode())
        self._log.flush()

    def restart(self, clock_us: int) -> None:
        """The same command on the same pty path, UDP port and CAN hub: a reboot. The pty's
        master stays open on the bench's side, so the new process opens the same slave."""
        if self.proc is None or self.proc.poll() is None:
            raise FcTargetError("emulated FC: restart() after kill() only")
        self.proc = subprocess.Popen([*self._cmd, "--clock-us", str(clock_us)], stdin=subprocess.DEVNULL,
                                     stdout=self._log, stderr=subprocess.STDOUT)

    def link_up(self) -> None:
        assert self.link is not None
        self.link.release_slave()  # from now on the FC dying shows as EIO on our side

    def health(self) -> str | None:
        return process_health("emulated FC process", self.proc, self.log_path)

    def close(self) -> dict:
        if self.link is not None:
            self.link.close()  # the FC sees EIO/EOF, writes its stats and exits
        if self.gcs is not None:
            self.gcs.close()
        if self.proc is not None:
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            self._log.close()
        if self.hub is not None:
            self.hub.stop()
        try:
            return json.loads(self.stats_path.read_text())
        except (OSError, ValueError):
            return {}

    def describe(self) -> str:
        return f"loopback emulated FC on {self.link.url if self.link else 'pty (not open)'}"


@register_target("tcpin")
class TcpHilFc(OneLinkFc):
    """Firmware that connects to the bench's HIL link as a TCP client: `tcpin:HOST:PORT`, with
    `,realtime` for the wall clock. PX4 SITL's simulator_mavlink does (TCP 4560), as can firmware
    on a companion link. The bench listens before the firmware starts and waits for its first
    HEARTBEAT. In lockstep the sim runs free until the firmware's first HIL_ACTUATOR_CONTROLS,
    then each period waits for its reply (hil/pacing.py FreeRunLockstepPacing). Ground-station
    traffic shares the link unless a subclass gives the firmware a GCS link of its own."""

    def __init__(self, args: str, workdir: Path, options: TargetOptions = TargetOptions()) -> None:
        items = [a for a in args.split(",") if a]
        if not items or ":" not in items[0]:
            raise FcTargetError(f"--fc tcpin:{args}: expected tcpin:HOST:PORT[,realtime]")
        self.address = items[0]
        unknown = [a for a in items[1:] if a != "realtime"]
        if unknown:
            raise FcTargetError(f"--fc tcpin:{args}: unknown option {unknown[0]!r} (known: realtime)")
        self.lockstep = "realtime" not in items and not options.realtime
        self.link: Link | None = None

    @property
    def pacing(self) -> str:
        return "lockstep-free-start" if self.lockstep else "realtime-free-start"

    ACCEPT_TIMEOUT_S = 30.0  # wall time for the firmware to connect

    def open(self) -> FcLinks:
        self.listen()
        self.await_client()
        assert self.link is not None
        return FcLinks(self.link)

    def listen(self) -> None:
        try:
            self.link = open_link(f"tcpin:{self.address}")
        except OSError as exc:
            raise FcTargetError(f"--fc tcpin:{self.address}: {exc}") from exc

    def await_client(self) -> None:
        """The firmware's connection, before the clock starts: a real-time pacing's native thread
        takes the connected socket, not the listener."""
        link = self.link
        assert isinstance(link, TcpInLink)
        deadline = time.monotonic() + self.ACCEPT_TIMEOUT_S
        while not link.accept(0.1):
            why = self.health()
            if why or time.monotonic() > deadline:
                raise FcTargetError(f"{self.describe()}: no firmware connected within "
                                    f"{self.ACCEPT_TIMEOUT_S:g} s" + (f": {why}" if why else ""))

    def describe(self) -> str:
        return f"firmware connecting to tcp {self.address}"


@register_target("sitl-json")
class SitlJsonFc(FcTarget):
    """ArduPilot SITL over its JSON backend (`sitl-json:HOST[:PORT]`, hil/sitl_json.py).

    SITL, started by someone else, is the FC and paces the physics itself, one step per servo
    frame: it is served by `hil serve --fc sitl-json`. For plans, the bench starts SITL itself
    (`--fc ardupilot-sitl`, hil/ardupilot.py)."""

    lockstep = False

    def __init__(self, args: str, workdir: Path, options: TargetOptions = TargetOptions()) -> None:
        self.args = args

    def open(self) -> FcLinks:
        raise FcTargetError(
            f"--fc sitl-json:{self.args}: a SITL someone else started is served by `hil serve --fc sitl-json`; "
            f"for plans the bench starts ArduPilot SITL itself: --fc ardupilot-sitl (docs/sitl.md)")

    def health(self) -> str | None:
        return None

    def close(self) -> dict:
        return {}

    def describe(self) -> str:
        return f"ArduPilot SITL over JSON ({self.args or '127.0.0.1'})"

