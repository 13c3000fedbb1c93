"""A Ray cluster of several nodes on this one machine, for tests and `hil bench --campaign`: each
node with its own `--temp-dir` and its own loopback address (127.0.0.1, .2, ...), the cluster's
token made first (RAY_AUTH_TOKEN_PATH for every process), a node's run scratch optionally a
tmpfs in a mount namespace of its own (another node cannot see it). Handed out only once `ray
status` shows every node: a client that joins earlier is refused."""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from hil.targets.base import stop_process

START_TIMEOUT_S = 120.0


def ray_command(*args: str) -> list[str]:
    return [str(Path(sys.executable).with_name("ray")), *args]


def can_unshare_mounts() -> bool:
    """Whether a process may get a mount namespace of its own here (root, or user namespaces)."""
    return shutil.which("unshare") is not None and subprocess.run(["unshare", "-m", "true"],
                                                                  capture_output=True).returncode == 0


@dataclass
class Node:
    cpus: int
    resources: str = ""          # Ray custom resources, JSON ('{"second": 2}')
    private_scratch: Path | None = None  # a tmpfs here, seen by this node's processes alone ($HIL_SCRATCH)


@dataclass
class LocalCluster:
    folder: Path                 # logs and the token
    nodes: list[Node]            # the first is the head
    env: dict[str, str] = field(default_factory=dict)
    address: str = ""
    temps: list[Path] = field(default_factory=list)
    _procs: list[subprocess.Popen] = field(default_factory=list)

    def __enter__(self) -> "LocalCluster":
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _start(self) -> None:
        home = self.folder / "home"
        home.mkdir(parents=True, exist_ok=True)
        env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")} | {"HOME": str(home)}
        subprocess.run(ray_command("get-auth-token", "--generate"), env=env, check=True, capture_output=True, timeout=60)
        self.env = env | {"RAY_AUTH_TOKEN_PATH": str(home / ".ray" / "auth_token")}
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.address = f"127.0.0.1:{port}"
        for i, node in enumerate(self.nodes):
            temp = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))  # Unix socket paths: <= 107 bytes
            self.temps.append(temp)
            args = ["--head", "--port", str(port), "--include-dashboard", "false"] if i == 0 else ["--address", self.address]
            cmd = ray_command("start", *args, "--num-cpus", str(node.cpus), "--temp-dir", str(temp),
                              "--node-ip-address", f"127.0.0.{i + 1}", "--disable-usage-stats", "--block",
                              *(["--resources", node.resources] if node.resources else []))
            env = self.env
            if node.private_scratch is not None:
                node.private_scratch.mkdir(parents=True, exist_ok=True)
                cmd = ["unshare", "-m", "sh", "-c", 'mount -t tmpfs tmpfs "$HIL_SCRATCH" && exec "$@"', "node", *cmd]
                env = env | {"HIL_SCRATCH": str(node.private_scratch)}
            log = open(self.folder / f"ray_node{i}.log", "wb")
            self._procs.append(subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT))
            log.close()
            self._await(i + 1)

    def _await(self, nodes: int) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        raylet = self.temps[nodes - 1] / "session_latest" / "sockets" / "raylet"
        # `ray status` costs most of a second of CPU, and lists a node seconds after its raylet
        # listens: asked only from then on, every 1.5 s
        while not (raylet.exists() and self._status().count(" node_") >= nodes):
            dead = [i for i, p in enumerate(self._procs) if p.poll() is not None]
            if dead or time.monotonic() > deadline:
                log = (self.folder / f"ray_node{(dead or [nodes - 1])[0]}.log").read_text(errors="replace")[-1500:]
                raise RuntimeError(f"Ray node {(dead or [nodes - 1])[0]} did not come up: {log}")
            time.sleep(1.5 if raylet.exists() else 0.2)

    def _status(self) -> str:
        """What `ray status` says of the cluster ('' while it cannot say)."""
        try:
            done = subprocess.run(ray_command("status", "--address", self.address), env=self.env,
                                  capture_output=True, text=True, timeout=30)
        except subprocess.TimeoutExpired:
            return ""
        return done.stdout if done.returncode == 0 else ""

    def kill_node(self, i: int) -> list[int]:
        """SIGKILL node i's raylet, as a machine that dies; the pids killed."""
        found = subprocess.run(["pgrep", "-f", f"raylet.*{self.temps[i]}"], capture_output=True, text=True)
        pids = [int(p) for p in found.stdout.split()]
        for pid in pids:
            os.kill(pid, 9)
        return pids

    def close(self) -> None:
        for p in reversed(self._procs):
            stop_process(p, None, 60.0)
        for t in self.temps:  # this cluster's processes, no other's
            subprocess.run(["pkill", "-9", "-f", str(t)], capture_output=True)
            shutil.rmtree(t, ignore_errors=True)
        self._procs.clear()
