"""The targets by name, as python-can's interface table: `--fc NAME[:ARGS]` picks one.
Adding a firmware target is a module in this folder and a line here."""
from __future__ import annotations

from pathlib import Path

from hil.targets.ardupilot import ArduPilotSitlFc
from hil.targets.base import FcTarget, FcTargetError, TargetOptions
from hil.targets.loopback import LoopbackFc
from hil.targets.px4 import Px4SitlFc
from hil.targets.px4_hitl import Px4HitlFc
from hil.targets.serial import SerialFc, TcpHilFc
from hil.targets.sitl_json import SitlJsonFc

TARGETS: dict[str, type[FcTarget]] = {
    "loopback": LoopbackFc,           # the emulated FC (ci/), lockstep on a pty, CAN on the bench's hub
    "serial": SerialFc,               # a real FC on a serial port, real time
    "tcpin": TcpHilFc,                # firmware that connects to the bench's HIL port over TCP
    "sitl-json": SitlJsonFc,          # an ArduPilot SITL someone else started (hil serve)
    "ardupilot-sitl": ArduPilotSitlFc,  # ArduCopter SITL, started by the bench, over its JSON backend
    "px4-sitl": Px4SitlFc,            # PX4 SITL, started by the bench, on the HIL wire over TCP
    "px4-hitl": Px4HitlFc,            # PX4 HITL, started by the bench on a pty: a Cube's serial path, real time
}


def _split(spec: str) -> tuple[str, str]:
    """`NAME:ARGS` or `NAME,OPTION=V,...` (options straight after the name) -> (NAME, ARGS)."""
    cut = min((i for i in (spec.find(":"), spec.find(",")) if i >= 0), default=len(spec))
    return spec[:cut], spec[cut + 1:]


def check_target_spec(spec: str) -> type[FcTarget]:
    """The target class for `loopback`, `NAME:ARGS` or `NAME,OPTIONS`, or FcTargetError naming the
    known targets. A bare device path (`/dev/ttyACM0,921600`) means `serial:`, as in MAVProxy."""
    if spec.startswith("/"):
        return TARGETS["serial"]
    name = _split(spec)[0]
    target = TARGETS.get(name)
    if target is None:
        raise FcTargetError(f"--fc {spec!r}: unknown flight controller target; known: {', '.join(sorted(TARGETS))}")
    return target


def make_target(spec: str, workdir: Path, options: TargetOptions = TargetOptions()) -> FcTarget:
    args = spec if spec.startswith("/") else _split(spec)[1]
    return check_target_spec(spec)(args, workdir, options)


def fc_spec(fc: str, options: dict[str, object]) -> str:
    """The target spec with options added: `TARGET:NAME=VALUE,...`, as every target takes them
    (a campaign variant's parameters, a plan's `fc_options`)."""
    if not options:
        return fc
    sep = "," if fc.startswith("/") or "," in fc or ":" in fc else ":"
    return fc + sep + ",".join(f"{k}={v if isinstance(v, str) else repr(v)}"
                                                          for k, v in options.items())
