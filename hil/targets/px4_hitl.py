"""PX4 in HITL on a serial port, as a Cube Orange runs it with SYS_HITL=1, in real time:
`--fc px4-hitl[:DIR][,baud=B][,sensor_hz=H][,airframe=NAME][,PX4_PARAM=VALUE...]`.

The bench starts PX4 built without lockstep (`DIR/bin/px4`, else $PX4_HITL_DIR, else
../shared/px4-hitl) with its HITL start-up (`etc/init.d-posix/rcS.hitl`: sensors and commander
in HIL mode, pwm_out_sim in HIL mode, one mavlink on a serial device). The device is the slave
of a pty the bench owns; the bench's end is the master. From there it is the serial target of a
Cube on USB (hil/targets/serial.py, `firmware=px4`): one link for HIL and the ground station,
PX4's commands streamed at its own 200 Hz (hil/bench/streaming.py). The only difference from a
Cube is who starts the firmware.

The airframe is DoubleBee's bicopter (fixtures/px4/doublebee_bicopter.params) over PX4's
multicopter defaults, as for SITL. This build's pwm_out_sim takes its output functions from
PWM_MAIN_FUNCn; a Cube in HITL takes them from HIL_ACT_FUNCn (docs/hitl.md). HIL_SENSOR goes at
`sensor_hz` (250 Hz by default, as PX4 HITL runs over USB): the bench's period follows it.
"""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

from bridges.link import PtyLink

from hil.targets.base import (FcLinks, FcTargetError, TargetOptions, claim_instance, find_firmware, firmware_params,
                              process_health, stop_process)
from hil.targets.px4 import AIRFRAME, DEFAULT_AIRFRAME, FIXTURES, ROOT, load_params, px4_shell, scratch_folder
from hil.targets.serial import SerialFc

SHARED_DIR = ROOT.parent / "shared" / "px4-hitl"
DEFAULT_SENSOR_HZ = 250.0
MIN_BAUD = 100_000  # mavlink's HIL needs more than 5000 B/s (baud/20): 57600 never turns HIL on


def find_px4_hitl(given: str = "") -> tuple[Path | None, list[str]]:
    """The PX4 HITL folder (bin/px4, etc/init.d-posix/rcS.hitl) and where it was looked for."""
    return find_firmware(given, "PX4_HITL_DIR", SHARED_DIR,
                         lambda p: (p / "bin" / "px4").is_file() and (p / "etc" / "init.d-posix" / "rcS.hitl").is_file())


class Px4HitlFc(SerialFc):
    """PX4 HITL, started by the bench on a pty it owns: the serial target, real time only."""

    firmware = "px4"
    stall_timeout_s = 0.5  # a silent link for this long is a stall: a hundred of PX4's 200 Hz commands

    def __init__(self, args: str, workdir: Path, options: TargetOptions = TargetOptions()) -> None:
        self.options = options
        folder, self.airframe, overrides, self.baud, self.control_rate_hz = self._parse(args)
        self.dir, self.looked = find_px4_hitl(folder)
        self.output_map = FIXTURES / f"{self.airframe}_outputs.toml"
        self.params = load_params(FIXTURES / f"{self.airframe}.params")
        self.params.update({k: str(int(v)) if v.is_integer() else repr(v) for k, v in overrides.items()})
        self.workdir = (workdir / "px4-hitl").resolve()
        self.log_path = self.workdir / "px4.log"
        self.proc: subprocess.Popen | None = None
        self.link: PtyLink | None = None
        self.url = "pty (not open)"
        self._lock = None
        self.instance = 0

    @staticmethod
    def _parse(args: str) -> tuple[str, str, dict[str, float], int, float]:
        folder, airframe, params, baud, hz = "", DEFAULT_AIRFRAME, {}, SerialFc.DEFAULT_BAUD, DEFAULT_SENSOR_HZ
        usage = "px4-hitl[:DIR][,baud=B][,sensor_hz=H][,airframe=NAME][,PX4_PARAM=VALUE...]"
        for i, item in enumerate(a for a in args.split(",") if a):
            key, eq, value = item.partition("=")
            try:
                if not eq and i == 0:
                    folder = item
                elif key == "baud":
                    baud = int(value)
                elif key == "sensor_hz":
                    hz = float(value)
                elif key == "airframe" and value:
                    airframe = value
                elif eq and key.isupper():
                    params[key] = value
                else:
                    raise FcTargetError(f"--fc px4-hitl:{args}: unknown option {item!r} ({usage})")
            except ValueError:
                raise FcTargetError(f"--fc px4-hitl:{args}: {item}: not a number") from None
        if baud < MIN_BAUD:
            raise FcTargetError(f"--fc px4-hitl:{args}: baud {baud}: below {MIN_BAUD}, PX4's mavlink gives HIL no "
                                f"data rate (baud/20 B/s must pass 5000; at 57600 HIL never turns on)")
        if not 50.0 <= hz <= 1000.0:
            raise FcTargetError(f"--fc px4-hitl:{args}: sensor_hz {hz:g}: expected 50..1000 Hz")
        if not (FIXTURES / f"{airframe}_outputs.toml").is_file():
            raise FcTargetError(f"--fc px4-hitl: airframe {airframe!r}: no {FIXTURES / (airframe + '_outputs.toml')}")
        return folder, airframe, firmware_params("px4-hitl", params), baud, hz

    def unavailable(self) -> str | None:
        if self.dir is None:
            return "PX4 HITL not found (bin/px4 and etc/init.d-posix/rcS.hitl); looked at: " + "; ".join(self.looked)
        return None

    def open(self) -> FcLinks:
        why = self.unavailable()
        if why:
            raise FcTargetError(why)
        assert self.dir is not None
        # the instance picks PX4's module socket and MAV_SYS_ID (instance + 1); shared with px4-sitl's
        self.instance, self._lock = claim_instance("px4", 10)
        self.link = PtyLink()  # the bench's end: the master; PX4 opens the slave as a Cube's USB port
        self.url = self.link.url
        self._start(self.link.slave_path)
        return FcLinks(self.link)

    def _start(self, device: str) -> None:
        assert self.dir is not None
        modules = [f.name[4:] for f in (self.dir / "bin").iterdir() if f.name.startswith("px4-") and f.name != "px4-alias.sh"]
        bindir = scratch_folder(self.workdir, self.dir, modules)
        env = dict(os.environ, PX4_SYS_AUTOSTART=AIRFRAME, PX4_HITL_DEVICE=device, PX4_HITL_BAUD=str(self.baud))
        env.update({f"PX4_PARAM_{k}": v for k, v in self.params.items()})
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen([str(bindir / "px4"), "-i", str(self.instance), "-d", "-s",
                                      "etc/init.d-posix/rcS.hitl", str(self.dir / "etc")],
                                     cwd=self.workdir, env=env, stdin=subprocess.DEVNULL, stdout=self._log,
                                     stderr=subprocess.STDOUT)

    def link_up(self) -> None:
        assert self.link is not None
        self.link.release_slave()  # PX4 holds the port now: if it dies, the bench reads EIO, not silence

    def shell(self, module: str, *args: str, timeout_s: float = 10.0) -> str:
        """A PX4 shell command against this instance (`commander check`, `listener vehicle_status`)."""
        return px4_shell(self.describe(), self.proc, self.workdir, self.instance, module, *args, timeout_s=timeout_s)

    def health(self) -> str | None:
        return process_health("PX4 HITL", self.proc, self.log_path)

    def close(self) -> dict:
        stop_process(self.proc, getattr(self, "_log", None), 2.0)
        super().close()
        if self._lock is not None:
            self._lock.close()
            self._lock = None
        return {}

    def describe(self) -> str:
        return f"PX4 HITL {self.dir or '(not found)'} ({self.airframe}) on serial {self.url} at {self.baud} baud"
