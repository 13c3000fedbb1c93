"""Real ArduPilot firmware as the flight controller: ArduCopter SITL on the bench's physics.

`--fc ardupilot-sitl[:BINARY][,instance=N][,speedup=S]` starts the SITL binary (from BINARY,
else $ARDUPILOT_SITL, else ../shared/ardupilot/arducopter) in a scratch folder of the run, with
ArduPilot's copter SITL defaults and the project's `fixtures/ardupilot/doublebee_bicopter.parm`.
The bench is its JSON physics server (hil/targets/sitl_json.py, paced by hil/bench/pacing.py SitlJsonPacing):
SITL paces the simulation, three servo frames a 400 Hz period. SITL's own MAVLink (SERIAL0, TCP
5760 + 10 x instance) is the bench's ground-station link, so plans drive it with the usual
clients and ArduCopter's flight modes (hil.plans.plan `CopterMode`). The JSON port is a free one of the bench's
(`--sim-port-out`), and the instance is the first whose TCP ports are free, so runs can be side
by side.
"""
from __future__ import annotations

import functools
import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import can

from bridges.can.sitl_multicast import SitlMulticastBus
from bridges.link import Link, LinkError, TcpLink

from hil.targets.base import (FcLinks, FcTarget, FcTargetError, TargetOptions, claim_instance, find_firmware,
                                 firmware_params,
                                 process_health, stop_process)
from hil.targets import netns
from hil.targets.sitl_json import DEFAULT_SERVO_MAP

ROOT = Path(__file__).resolve().parents[2]
SHARED_BINARY = ROOT.parent / "shared" / "ardupilot" / "arducopter"
PARAMS = ROOT / "fixtures" / "ardupilot" / "doublebee_bicopter.parm"
DRONECAN_PARAMS = ROOT / "fixtures" / "ardupilot" / "doublebee_dronecan.parm"  # can=dronecan, after PARAMS
DRONECAN_NODES = ROOT / "fixtures" / "ardupilot" / "dronecan.toml"
SITL_CAN_BUS = 0       # SITL's CAN 1 is multicast group 239.65.82.0
MULTICAST_IF_ENV = "SITL_MULTICAST_IF_ADDR"  # newer builds: the interface SITL's CAN multicast leaves by
SITL_DEFAULTS = "copter-sitl-defaults.parm"   # ArduPilot's own, shipped beside the binary
SERIAL0_BASE_PORT = 5760                       # SITL's SERIAL0 (MAVLink) on TCP, + 10 x instance
CONNECT_TIMEOUT_S = 20.0


def find_binary(given: str = "") -> tuple[Path | None, list[str]]:
    """The SITL binary and where it was looked for: `given`, $ARDUPILOT_SITL, ../shared."""
    return find_firmware(given, "ARDUPILOT_SITL", SHARED_BINARY, lambda p: p.is_file() and os.access(p, os.X_OK))


@functools.cache
def _takes_multicast_if(binary: Path) -> bool:
    """Whether this SITL build reads SITL_MULTICAST_IF_ADDR (newer ArduPilot than 2598e9d4)."""
    return MULTICAST_IF_ENV.encode() in binary.read_bytes()


def _tcp_port_free(port: int) -> bool:
    """Whether SITL could bind this port as it does (any address, SO_REUSEADDR: a port a
    finished run left in TIME_WAIT is free to it, one that another SITL listens on is not)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


class ArduPilotSitlFc(FcTarget):
    """ArduCopter SITL, started by the bench, on its JSON physics."""

    lockstep = True
    firmware = "ardupilot"

    def __init__(self, args: str, workdir: Path, options: TargetOptions = TargetOptions()) -> None:
        items = [a for a in args.split(",") if a]
        opts = dict(a.split("=", 1) for a in items if "=" in a)
        given = next((a for a in items if "=" not in a), "")
        unknown = {k for k in set(opts) - {"instance", "speedup", "can", "can_nodes"} if not k.isupper()}
        if unknown:
            raise FcTargetError(f"--fc ardupilot-sitl:{args}: unknown option {sorted(unknown)[0]!r} (known: instance=N, "
                                f"speedup=S, can=dronecan, can_nodes=MAP, and ArduPilot parameters NAME=VALUE)")
        if opts.get("can", "dronecan") != "dronecan":
            raise FcTargetError(f"--fc ardupilot-sitl:{args}: can={opts['can']}: the only CAN protocol is dronecan")
        if "can_nodes" in opts and "can" not in opts:
            raise FcTargetError(f"--fc ardupilot-sitl:{args}: can_nodes= needs can=dronecan")
        # on DroneCAN, its servos, ESCs and sensors are the bench's nodes on its own CAN bus, as its node map says
        self.can_node_map = Path(opts.get("can_nodes", DRONECAN_NODES)) if "can" in opts else None
        self.params = firmware_params("ardupilot-sitl", {k: v for k, v in opts.items() if k.isupper()})
        try:
            self.instance = int(opts["instance"]) if "instance" in opts else None
            # as fast as the bench answers, or wall-clock paced when asked for real time (hil serve) and on
            # DroneCAN: SITL's CAN thread keeps time by the wall clock, so faster than real time its
            # servo commands thin out in sim time (under load too few for the tilt loop: docs/can.md)
            realtime = options.realtime or "can" in opts
            self.speedup = float(opts.get("speedup", 1 if realtime else 100))
        except ValueError as exc:
            raise FcTargetError(f"--fc ardupilot-sitl:{args}: {exc}") from None
        self.binary, self.looked = find_binary(given)
        self.workdir = (workdir / "ardupilot").resolve()  # SITL runs there: a relative --out must not move its paths
        self.output_map = DEFAULT_SERVO_MAP
        self.json_socket: socket.socket | None = None
        self.proc: subprocess.Popen | None = None
        self.gcs: Link | None = None
        self.log_path = self.workdir / "arducopter.log"
        self._lock = None  # the instance's lock file, while this bench has it
        self.net: netns.PrivateNetwork | None = None  # its private network namespace, where one can be made
        self.can_bus: SitlMulticastBus | None = None

    @property
    def pacing(self) -> str:
        return "sitl-json"

    def heard_on_hil(self) -> bool:
        return False  # SITL boots in sim time: its HEARTBEAT comes once the physics runs

    def unavailable(self) -> str | None:
        if self.binary is None:
            return "ArduPilot SITL binary not found; looked at: " + "; ".join(self.looked)
        why = netns.unavailable()
        if self.can_node_map is not None and why and not _takes_multicast_if(self.binary):
            return (f"ArduPilot SITL on DroneCAN: {why}, and {self.binary} is a build without {MULTICAST_IF_ENV}: "
                    f"its CAN multicast would leave by the default route")
        return None

    def _overrides(self) -> list[Path]:
        """The `NAME=VALUE` parameters as a parameter file of this run's, loaded after ours."""
        if not self.params:
            return []
        path = self.workdir / "overrides.parm"
        path.write_text("".join(f"{k} {v!r}\n" for k, v in self.params.items()))
        return [path]

    def _pick_instance(self) -> int:
        """SITL stops listening once connected, so a port in use by another run can look free:
        the instance lock says which are taken, the port check adds SITLs of others."""
        if self.instance is not None:
            return self.instance
        i, self._lock = claim_instance("ardupilot-sitl", 32, lambda i: all(
            _tcp_port_free(SERIAL0_BASE_PORT + 10 * i + k) for k in (0, 2, 3)))
        return i

    def open(self) -> FcLinks:
        why = self.unavailable()
        if why:
            raise FcTargetError(why)
        defaults = self.binary.parent / SITL_DEFAULTS
        if not defaults.exists():
            raise FcTargetError(f"ArduPilot SITL: {defaults} missing (ArduPilot's copter SITL defaults, "
                                f"Tools/autotest/default_params/copter.parm)")
        if self.workdir.exists():
            shutil.rmtree(self.workdir)  # eeprom.bin, logs/: a run starts from the parameter files alone
        self.workdir.mkdir(parents=True)
        if netns.unavailable() is None:
            # a namespace of its own: its ports and CAN group are its own, instance 0 always
            self.net = netns.PrivateNetwork("ArduPilot SITL")
            try:
                self.net.start()
            except netns.NetnsError as exc:
                raise FcTargetError(str(exc)) from None
        self.json_socket = self._socket(socket.SOCK_DGRAM)
        self.json_socket.bind(("127.0.0.1", 0))
        instance = 0 if self.net is not None else self._pick_instance()
        port = SERIAL0_BASE_PORT + 10 * instance
        cmd = [str(self.binary), "--model", "JSON:127.0.0.1", "--speedup", f"{self.speedup:g}",
               "--defaults", ",".join(map(str, [defaults, PARAMS, *self._can_params(), *self._overrides()])),
               "-I", str(instance), "-w",
               "--sim-port-out", str(self.json_socket.getsockname()[1])]
        if self.net is not None:
            cmd = self.net.command(cmd)
        self._log = open(self.log_path, "wb")
        # harmless where unknown; a newer build keeps its CAN multicast on loopback outside a namespace
        env = {**os.environ, MULTICAST_IF_ENV: "127.0.0.1"}
        self.proc = subprocess.Popen(cmd, cwd=self.workdir, stdin=subprocess.DEVNULL, stdout=self._log,
                                     stderr=subprocess.STDOUT, env=env)
        self.gcs = self._connect_serial0(port)
        return FcLinks(None, self.gcs, can=self._open_can())

    def _can_params(self) -> list[Path]:
        return [DRONECAN_PARAMS] if self.can_node_map is not None else []

    def _open_can(self) -> can.BusABC | None:
        """Its CAN bus 1, as the bench's nodes see it: inside its namespace, or on this machine's loopback."""
        if self.can_node_map is None:
            return None
        factory = (lambda: self.net.socket()) if self.net is not None else None
        try:
            self.can_bus = SitlMulticastBus(SITL_CAN_BUS, socket_factory=factory)
        except can.CanInitializationError as exc:
            raise FcTargetError(f"ArduPilot SITL on DroneCAN: {exc}") from None
        return self.can_bus

    def _socket(self, kind: int) -> socket.socket:
        """A socket in SITL's network: its namespace's, or this machine's."""
        return self.net.socket(socket.AF_INET, kind) if self.net is not None else socket.socket(socket.AF_INET, kind)

    def _connect_serial0(self, port: int) -> Link:
        """SITL waits for a connection on SERIAL0 before it starts; connect as soon as it listens."""
        deadline = time.monotonic() + CONNECT_TIMEOUT_S
        while True:
            try:
                return TcpLink.over(self._socket(socket.SOCK_STREAM), "127.0.0.1", port)
            except LinkError as exc:
                reason = self.health()
                if reason or time.monotonic() > deadline:
                    raise FcTargetError(f"ArduPilot SITL: its MAVLink on tcp:127.0.0.1:{port}"
                                        f"{' (in its network namespace)' if self.net else ''}: {reason or exc}") from None
                time.sleep(0.05)

    def health(self) -> str | None:
        return process_health("ArduPilot SITL", self.proc, self.log_path)

    def close(self) -> dict:
        if self.gcs is not None:
            self.gcs.close()
        if self.can_bus is not None:
            self.can_bus.shutdown()
            self.can_bus = None
        # SITL waiting in its JSON loop for physics that has stopped may not get to its SIGTERM
        # handler: it has nothing to save that is not saved, so it is killed soon
        stop_process(self.proc, getattr(self, "_log", None), 0.5)
        if self.json_socket is not None:
            self.json_socket.close()
        if self._lock is not None:
            self._lock.close()
            self._lock = None
        if self.net is not None:
            self.net.close()
        return {}

    def describe(self) -> str:
        where = " in a network namespace of its own" if self.net is not None else ""
        on_can = ", servos, ESCs and sensors on DroneCAN" if self.can_node_map is not None else ""
        return f"ArduPilot SITL {self.binary or '(binary not found)'} over JSON{on_can}{where}"
