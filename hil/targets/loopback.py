"""The emulated flight controller (ci/) in its own process: `--fc loopback`."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from bridges.can.hub import CanHub, HubBus, parse_scale
from bridges.link import PtyLink, UdpInLink, open_link

from hil.targets.base import FcLinks, FcTarget, FcTargetError, TargetOptions, process_health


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


