"""Real PX4 firmware as the flight controller: PX4 SITL on the bench's HIL wire.

`--fc px4-sitl[:DIR]` starts PX4 built for SITL (`DIR/bin/px4`, else $PX4_SITL_DIR, else
../shared/px4) in a scratch folder of the run. PX4's simulator_mavlink connects to the bench as
a TCP client on 4560 + instance, so the bench listens first (hil/targets/serial.py
TcpHilFc) and paces it with Gazebo's rule: free until PX4's first HIL_ACTUATOR_CONTROLS, then
one reply a period (hil/bench/pacing.py FreeRunLockstepPacing). The airframe is PX4's multicopter
defaults (PX4_SYS_AUTOSTART 10016) with a parameter file of fixtures/px4/ over them, given as
PX4_PARAM_* in its environment (`,airframe=NAME`: NAME.params and NAME_outputs.toml, the output
map; DoubleBee's bicopter by default, none_iris for PX4's quad as shipped). IMU_INTEG_RATE is
the bench's control rate, so PX4 answers every HIL_SENSOR, not once per 250 Hz integration step.
PX4's ground-station MAVLink (UDP 18570 + instance) is the bench's GCS link. It comes up in sim
time (PX4's clock is HIL_SENSOR's), and PX4 sends to the ground station it last heard from, so
the bench neither waits for it nor fails while it is closed: the plan's ground station (its
MANUAL_CONTROL keep-alive) is heard once PX4's port is open, and PX4 answers it from then on.

The module links PX4's start scripts call (`px4-param`, `px4-ekf2`, ...) are made in the scratch
folder's bin/, next to a link to the binary: a copied tree may have lost them.
"""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path
from typing import Iterable

from bridges.link import Link, open_link

from hil.targets.serial import TcpHilFc
from hil.targets.base import (FcLinks, FcTargetError, TargetOptions, claim_instance, find_firmware,
                                 firmware_params,
                                 process_health, stop_process)

ROOT = Path(__file__).resolve().parents[2]
SHARED_DIR = ROOT.parent / "shared" / "px4"
SIM_BASE_PORT = 4560        # simulator_mavlink's TCP port, + instance
GCS_BASE_PORT = 18570       # PX4's ground-station MAVLink, UDP, + instance
AIRFRAME = "10016"          # none_iris: PX4's SITL quad; its motors on controls[0..3]
FIXTURES = ROOT / "fixtures" / "px4"  # NAME_outputs.toml (which output drives what) and NAME.params
DEFAULT_AIRFRAME = "doublebee_bicopter"  # DoubleBee's aerial mode; none_iris is PX4's quad, unchanged
MODULES = ("battery_simulator commander control_allocator dataman ekf2 flight_mode_manager land_detector listener "
           "load_mon logger manual_control mavlink mc_att_control mc_hover_thrust_estimator mc_pos_control "
           "mc_rate_control navigator param perf pwm_out_sim rc_update replay send_event sensors shutdown "
           "simulator_mavlink system_power_simulator uorb ver work_queue").split()


def _parse(args: str) -> tuple[str, str, dict[str, float]]:
    """`[DIR][,airframe=NAME][,PARAM=VALUE...]` -> (DIR or "", NAME: DoubleBee's bicopter by
    default, PX4 parameters over the airframe's)."""
    folder, airframe, params = "", DEFAULT_AIRFRAME, {}
    for i, item in enumerate(a for a in args.split(",") if a):
        key, eq, value = item.partition("=")
        if not eq and i == 0:
            folder = item
        elif key == "airframe" and value:
            airframe = value
        elif eq and key.isupper():
            params[key] = value
        else:
            raise FcTargetError(f"--fc px4-sitl:{args}: unknown option {item!r} "
                                f"(px4-sitl[:DIR][,airframe=NAME][,PX4_PARAM=VALUE...])")
    if not (FIXTURES / f"{airframe}_outputs.toml").is_file():
        known = sorted(p.name[:-len("_outputs.toml")] for p in FIXTURES.glob("*_outputs.toml"))
        raise FcTargetError(f"--fc px4-sitl: airframe {airframe!r}: no {FIXTURES / (airframe + '_outputs.toml')} "
                            f"(known: {', '.join(known)})")
    return folder, airframe, firmware_params("px4-sitl", params)


def load_params(path: Path) -> dict[str, str]:
    """A PX4 parameter file: `NAME VALUE` a line, `#` comments; the values as PX4 takes them."""
    out: dict[str, str] = {}
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise FcTargetError(f"{path}: not found") from None
    for n, line in enumerate(lines, 1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        if len(words) != 2 or not words[0].replace("_", "").isalnum() or not words[0].isupper():
            raise FcTargetError(f"{path}:{n}: expected `NAME VALUE`, got {line.strip()!r}")
        try:
            float(words[1])
        except ValueError:
            raise FcTargetError(f"{path}:{n}: {words[0]}: value {words[1]!r} is not a number") from None
        out[words[0]] = words[1]
    return out


def scratch_folder(workdir: Path, firmware_dir: Path, modules: Iterable[str]) -> Path:
    """A run's PX4 folder, new: bin/ with a link to the binary, the module commands PX4's start
    scripts call (links to it: a copied tree may have lost them) and px4-alias.sh. Its bin/."""
    if workdir.exists():
        shutil.rmtree(workdir)  # eeprom/, parameters, dataman, log/: a run starts from the airframe alone
    bindir = workdir / "bin"
    bindir.mkdir(parents=True)
    (bindir / "px4").symlink_to(firmware_dir / "bin" / "px4")
    for m in modules:
        (bindir / f"px4-{m}").symlink_to("px4")
    shutil.copy(firmware_dir / "bin" / "px4-alias.sh", bindir / "px4-alias.sh")
    return bindir


def px4_shell(what: str, proc: subprocess.Popen | None, workdir: Path, instance: int, module: str, *args: str,
              timeout_s: float = 10.0) -> str:
    """A PX4 shell command (`px4-MODULE --instance N ARGS`) against a running PX4: what it printed."""
    if proc is None or proc.poll() is not None:
        raise FcTargetError(f"{what}: not running, cannot run `{module} {' '.join(args)}`")
    cmd = [str(workdir / "bin" / f"px4-{module}"), "--instance", str(instance), *args]
    done = subprocess.run(cmd, cwd=workdir, capture_output=True, text=True, timeout=timeout_s)
    return done.stdout + done.stderr


def find_px4(given: str = "") -> tuple[Path | None, list[str]]:
    """The PX4 SITL folder (bin/px4, etc/) and where it was looked for: `given`, $PX4_SITL_DIR, ../shared."""
    return find_firmware(given, "PX4_SITL_DIR", SHARED_DIR, lambda p: (p / "bin" / "px4").is_file() and (p / "etc").is_dir())


class Px4SitlFc(TcpHilFc):
    """PX4 SITL, started by the bench, on the HIL wire over TCP."""

    firmware = "px4"
    gcs_late = True
    # real time: its round trip over TCP here is 0.27 ms p50, 0.57 ms p99 (`hil bench --realtime
    # --fc px4-sitl`), past the emulated FC's 0.5 ms; 1 ms is twice that, well inside a 2.5 ms period
    reply_window_s = 0.001

    def __init__(self, args: str, workdir: Path, options: TargetOptions = TargetOptions()) -> None:
        self.options = options
        self.lockstep = not options.realtime
        folder, self.airframe, overrides = _parse(args)
        self.dir, self.looked = find_px4(folder)
        self.output_map = FIXTURES / f"{self.airframe}_outputs.toml"
        self.params = load_params(FIXTURES / f"{self.airframe}.params")
        self.params.update({k: str(int(v)) if v.is_integer() else repr(v) for k, v in overrides.items()})
        self.workdir = (workdir / "px4").resolve()  # PX4 runs there: a relative --out must not move its paths
        self.log_path = self.workdir / "px4.log"
        self.proc: subprocess.Popen | None = None
        self.link: Link | None = None
        self.gcs: Link | None = None
        self._lock = None
        self.instance = 0
        self.control_rate_hz = 400  # the bench's period and PX4's IMU_INTEG_RATE: a reply a HIL_SENSOR

    def unavailable(self) -> str | None:
        if self.dir is None:
            return "PX4 SITL not found (bin/px4 and etc/); looked at: " + "; ".join(self.looked)
        return None

    def open(self) -> FcLinks:
        why = self.unavailable()
        if why:
            raise FcTargetError(why)
        assert self.dir is not None
        self.instance, self._lock = claim_instance("px4", 10)
        self.address = f"127.0.0.1:{SIM_BASE_PORT + self.instance}"
        self.listen()  # before PX4 starts: it waits for the simulator
        bindir = scratch_folder(self.workdir, self.dir, MODULES)
        # the airframe's parameters over 10016's multicopter defaults; PX4 applies PX4_PARAM_* last
        env = dict(os.environ, PX4_SYS_AUTOSTART=AIRFRAME, PX4_SIM_MODEL="none_iris")
        env.update({f"PX4_PARAM_{k}": v for k, v in self.params.items()})
        env["PX4_PARAM_IMU_INTEG_RATE"] = str(self.control_rate_hz)  # the bench's rate, whatever the file says
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen([str(bindir / "px4"), "-i", str(self.instance), "-d", str(self.dir / "etc")],
                                     cwd=self.workdir, env=env, stdin=subprocess.DEVNULL, stdout=self._log,
                                     stderr=subprocess.STDOUT)
        self.await_client()
        self.gcs = open_link(f"udpout:127.0.0.1:{GCS_BASE_PORT + self.instance}")
        return FcLinks(self.link, self.gcs)

    def shell(self, module: str, *args: str, timeout_s: float = 10.0) -> str:
        """A PX4 shell command against this running instance (`listener vehicle_attitude`,
        `commander check`): what it printed."""
        return px4_shell(self.describe(), self.proc, self.workdir, self.instance, module, *args, timeout_s=timeout_s)

    def health(self) -> str | None:
        return process_health("PX4 SITL", self.proc, self.log_path)

    def close(self) -> dict:
        super().close()
        if self.gcs is not None:
            self.gcs.close()
        stop_process(self.proc, getattr(self, "_log", None), 2.0)
        if self._lock is not None:
            self._lock.close()
            self._lock = None
        return {}

    def describe(self) -> str:
        return (f"PX4 SITL {self.dir or '(not found)'} ({self.airframe}) on tcp "
                f"{getattr(self, 'address', '(not open)')}")
