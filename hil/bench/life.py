"""The FC's life on its links: its first HEARTBEAT before the first period, and after an
injected kill, its restart and boot (FcRestart, hil/bench/faults.py)."""
from __future__ import annotations

import time

from bridges.link import LinkClosedError

from hil.bench.can_side import CanSide
from hil.bench.config import BenchConfig
from hil.bench.errors import FcLinkError
from hil.bench.fc_link import FcLink
from hil.bench.gcs_side import GcsSide
from hil.bench.pacing import Pacing
from hil.bench.tap import RecordingTap

# frames arrive but none passes signing: an FC says HEARTBEAT once a second, so this is two chances
REJECTED_GRACE_S = 2.0
from hil.targets.base import FcTargetError


def _heartbeat(frames: list) -> bool:
    return any(f.msg.get_type() == "HEARTBEAT" for f in frames)


class FcLife:
    """Whether the FC is up, and what the bench does while it is not.

    While a killed FC's process is gone the bench steps on alone: no HIL frames, propellers
    unpowered, servos holding, wheel drivers stopping after their command watchdog;
    ground-station frames go nowhere. In lockstep the bench waits (wall time) for the new FC's
    HEARTBEAT; in real time the sim runs on while the new process starts."""

    def __init__(self, fc: FcLink, gcs: GcsSide, can: CanSide, pacing: Pacing, tap: RecordingTap,
                 config: BenchConfig) -> None:
        self.fc, self.gcs, self.can, self.pacing, self.tap, self.config = fc, gcs, can, pacing, tap, config
        self.target = fc.target
        self.down_until_s: float | None = None    # killed; restarted at this sim time
        self.booting_since: float | None = None   # real time: restarted at this wall time, not heard yet
        self._boot_heard = [False, False]         # its HEARTBEAT heard on the HIL link, the GCS link

    @property
    def up(self) -> bool:
        """False from an injected FC kill until the restarted FC has been heard."""
        return self.down_until_s is None and self.booting_since is None

    def kill(self, now_s: float, down_s: float) -> None:
        self.target.kill()
        self.down_until_s = now_s + down_s

    def tick(self, now_s: float, now_us: int) -> bool:
        """At each period start: restart a killed FC when due, hear it boot; whether it is up."""
        if self.down_until_s is not None and now_s >= self.down_until_s - 1e-9:
            self._restart(now_us)
        if self.booting_since is not None:
            self._poll_boot()
        self.fc.set_fault_clock(now_s)
        return self.up

    def await_heartbeat(self, after_restart: bool = False) -> None:
        """The FC's first HEARTBEAT on the HIL link and on the GCS link: both heard before the
        first period, so how the two arrive in wall time leaves no trace in the recording."""
        endpoint = self.fc.endpoint
        assert endpoint is not None
        deadline = time.monotonic() + self.config.connect_timeout_s
        heard_hil = heard_gcs = False
        rejected_since: float | None = None
        # the FC joins the bench's CAN hub before it says hello: the hub answers only when served
        wait_s = 0.1 if self.can.hub is None else 0.005
        while time.monotonic() < deadline:
            self.can.pump()
            try:
                frames = endpoint.receive(wait_s)
                gcs_frames = self.gcs.boot_frames(frames)
            except LinkClosedError as exc:
                if after_restart and self.target.health() is None:
                    time.sleep(0.01)  # the new process has not opened its end of the pty yet
                    continue
                raise FcLinkError(f"{self.target.describe()}: link closed before the first HEARTBEAT ({exc})") from exc
            for f in frames:  # a request for a simulator stream may come with the hello (PX4's)
                self.fc.other(f)
            if self.gcs.endpoint is not None:  # a shared link's GCS frames were heard just now
                self.gcs.hear(gcs_frames)
            heard_hil = heard_hil or _heartbeat(frames)
            # a GCS link that comes up in sim time (PX4's) is heard in the periods, not before them
            heard_gcs = heard_gcs or self.target.gcs_late or _heartbeat(gcs_frames)
            if heard_hil and heard_gcs:
                return
            reason = self.target.health()
            if reason:
                raise FcLinkError(f"{self.target.describe()}: {reason} before its first HEARTBEAT")
            if self._rejected() and rejected_since is None:
                rejected_since = time.monotonic()
            if rejected_since is not None and time.monotonic() - rejected_since > REJECTED_GRACE_S:
                break  # the FC talks, but nothing it says passes signing: no use waiting out the timeout
        silent = [n for n, heard in (("HIL", heard_hil), ("GCS", heard_gcs)) if not heard]
        rejected = self._rejected()
        why = f" ({rejected} frames rejected by signing: another key, or old timestamps?)" if rejected else ""
        within = (f"{REJECTED_GRACE_S:g} s after its first frame rejected by signing" if rejected_since is not None
                  else f"{self.config.connect_timeout_s} s")
        raise FcLinkError(f"{self.target.describe()}: no HEARTBEAT on the {' and '.join(silent)} "
                          f"link{'s' if len(silent) > 1 else ''} within {within}{why}")

    def _rejected(self) -> int:
        """Frames the HIL and GCS endpoints rejected by signing (unsigned, or a bad signature)."""
        return sum(st.unsigned_rejected + st.badsig_rejected
                   for st in (ep.stats for ep in (self.fc.endpoint, self.gcs.endpoint) if ep is not None))

    def _restart(self, now_us: int) -> None:
        """With signing the new FC signs from its clock at boot, past every timestamp its
        previous life used, so its first frames are accepted."""
        try:
            self.target.restart(now_us)
        except (OSError, FcTargetError) as exc:
            raise FcLinkError(f"{self.target.describe()}: could not restart the FC: {exc}") from exc
        if self.pacing.lockstep:
            self.await_heartbeat(after_restart=True)
            self.down_until_s = None
            self.tap.event("fc_restarted", dropped_gcs_frames=self.gcs.dropped_while_fc_down)
        else:
            self.down_until_s = None
            self.booting_since = time.monotonic()
            self._boot_heard = [False, self.gcs.endpoint is None]

    def _poll_boot(self) -> None:
        """Real time, while the restarted FC boots: its first HEARTBEAT on each link, without waiting."""
        assert self.fc.endpoint is not None and self.booting_since is not None
        try:
            frames = self.fc.endpoint.drain()
        except LinkClosedError:
            frames = []  # it has not opened its end of the pty yet
        gcs_frames = self.gcs.drain()
        self.gcs.hear(gcs_frames if self.gcs.endpoint is not None else frames)
        for i, got in enumerate((frames, gcs_frames)):
            self._boot_heard[i] = self._boot_heard[i] or _heartbeat(got)
        boot_s = time.monotonic() - self.booting_since
        if all(self._boot_heard):
            self.booting_since = None
            self.pacing.reset_replies()
            self.tap.event("fc_restarted", dropped_gcs_frames=self.gcs.dropped_while_fc_down,
                           boot_wall_s=round(boot_s, 3))
            return
        reason = self.target.health()
        if reason or boot_s > self.config.connect_timeout_s:
            raise FcLinkError(f"{self.target.describe()}: restarted FC not heard within {boot_s:.1f} s (wall)"
                              + (f": {reason}" if reason else ""))
