"""The recording tap: what the period hands the recorder, kept while the FC computes and written
in the next window where the bench waits anyway (docs/recording.md).

Every frame in either direction, and every row, is stamped with the sim time of its period.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from bridges.mavlink_hil import MavlinkEndpoint
from sim_server.physics import DoubleBeePhysics, ground_truth_from_vector
from sim_server.plant import Plant
from sim_server.vehicle import VehicleParams

from hil.bench.config import Clock
from hil.gcs.telemetry import TelemetryDecoder
from hil.inspect.live import LiveView, attach
from hil.record.provenance import open_run_recording
from hil.record.recorder import McapRecorder, RecordingError
from hil.record.tlog import TlogWriter

TF_RATE_HZ = 100.0   # /tf, foxglove.FrameTransforms: enough for a 3-D view, a quarter of the control rate
_PROTO_KEYS = {"fc_state", "setpoints", "sticks"}
_FLAT_KEYS = {"sensors", "power", "actuators"}
_JSON_KEYS = {"can_stats", "realtime"}


def _about_y(angle_rad: float) -> tuple[float, float, float, float]:
    """w, x, y, z of a rotation about +y (the hinges of pods and wheels)."""
    return (math.cos(angle_rad / 2), 0.0, math.sin(angle_rad / 2), 0.0)


class RecordingTap:
    """run.mcap and gcs.tlog of one bench: rows kept during the period, flushed in the FC's window."""

    def __init__(self, clock: Clock, physics: DoubleBeePhysics, control_rate_hz: float) -> None:
        self.clock = clock
        self.recorder: McapRecorder | None = None
        self.tlog: TlogWriter | None = None    # OUT/gcs.tlog: the GCS link, for tools that read tlogs
        self._pending: list[tuple[str, int, Any]] = []
        self._decoder = TelemetryDecoder()
        self._tf_div = max(1, round(control_rate_hz / TF_RATE_HZ))
        self._physics = physics
        self._child_frames = physics.child_frames()
        self._next_link_stats_us = 0
        self.live: LiveView | None = None   # the run streamed to a Rerun viewer (--view)

    def open(self, out_dir: Path, params: VehicleParams, run: dict[str, str], view: str | None = None) -> None:
        self.recorder = open_run_recording(out_dir / "run.mcap", params, run)
        self.tlog = TlogWriter(out_dir / "gcs.tlog")
        if view:
            self.live = attach(view, self.recorder, self._physics.geoms(), self._child_frames,
                               run.get("firmware", "doublebee"))

    @property
    def active(self) -> bool:
        return self.recorder is not None

    def keep(self, key: str, t_ns: int, payload: Any) -> None:
        """A row for the next flush (recorder.py TOPICS names the key's channel)."""
        if self.recorder is not None:
            self._pending.append((key, t_ns, payload))

    def wire(self, direction: str, data: bytes) -> None:
        """Endpoint tap: every byte on an FC link (`tx`, `rx`, `gcs_tx`, `gcs_rx`)."""
        if self.recorder is not None:
            key = direction if direction.startswith("gcs_") else "mavlink_" + direction
            self._pending.append((key, self.clock.now_us * 1000, data))
            if self.tlog is not None and key.startswith("gcs_"):  # the GCS link, as a ground station logs it
                self.tlog.write(key[4:], self.clock.now_us, data)

    def heard(self, frames: list) -> None:
        """The FC's ground-station frames, decoded (mode, estimate, set-points)."""
        if self.recorder is not None and frames:
            t_ns = self.clock.now_us * 1000
            self._pending += [(k, t_ns, v) for k, v in self._decoder.from_fc([f.msg for f in frames], t_ns * 1e-9)]

    def said(self, msgs: list | None = None, raw: bytes | None = None) -> None:
        """What the ground-station side sent this period, decoded (the sticks)."""
        if self.recorder is None:
            return
        t_ns = self.clock.now_us * 1000
        rows = self._decoder.from_gcs(msgs, t_ns * 1e-9) if msgs else self._decoder.from_gcs_bytes(raw or b"", t_ns * 1e-9)
        self._pending += [(k, t_ns, v) for k, v in rows]

    def period(self, t_us: int, sent: list[float], plant: Plant, endpoints: dict[str, MavlinkEndpoint | None]) -> None:
        """While the FC computes its cycle: what is pending (frames sent and received, last
        period's actuators), the sensors as sent, and the ground truth they saw."""
        rec = self.recorder
        if rec is None:
            return
        t_ns = t_us * 1000
        self._pending.append(("sensors", t_ns, sent))
        self.flush()
        gt_flat = plant.ground_truth_vector()
        rec.proto_flat("ground_truth", t_ns, gt_flat)
        if self.clock.cycle % self._tf_div == 0:
            rec.frame_transforms(t_ns, self._transforms(ground_truth_from_vector(gt_flat)))
        if t_us >= self._next_link_stats_us:
            self._next_link_stats_us = t_us + 1_000_000
            rec.json("link_stats", t_ns, {"time_s": t_ns * 1e-9, **link_stats(endpoints)})

    def flush(self) -> None:
        rec = self.recorder
        pending, self._pending = self._pending, []
        if rec is None:
            return
        for key, t_ns, payload in pending:
            if key in _PROTO_KEYS:
                rec.proto(key, t_ns, payload)
            elif key in _FLAT_KEYS:
                rec.proto_flat(key, t_ns, payload)
            elif key == "log":
                rec.log(t_ns, *payload)
            elif key in _JSON_KEYS:
                rec.json(key, t_ns, {"time_s": t_ns * 1e-9, **payload})
            else:
                rec.raw(key, t_ns, payload)
        rec.maybe_flush(self.clock.now_us * 1000)

    def event(self, kind: str, /, **fields: Any) -> None:
        """A plan or bench event: on /hil/events as JSON, and as a line on /hil/log."""
        rec = self.recorder
        if rec is None or rec.closed:
            return
        t_ns = self.clock.now_us * 1000
        if kind == "statustext":  # the FC's STATUSTEXT is on /hil/log already, with its severity (hil/gcs/telemetry.py)
            rec.json("events", t_ns, {"time_s": t_ns * 1e-9, "event": kind, **fields})
            return
        rec.event(t_ns, kind, fields, source={"measurement": "plan", "mavsdk_log": "mavsdk"}.get(kind, "bench"),
                  level="WARNING" if kind in ("fc_lost", "fault") else "INFO")

    def fault(self, target: str, **fields: Any) -> None:
        """Every injected fault: on /hil/faults, and as a `fault` event (the log, the report, hil view)."""
        if self.recorder is not None and not self.recorder.closed:
            t_us = self.clock.now_us
            self.recorder.json("faults", t_us * 1000, {"time_s": t_us * 1e-6, "target": target, **fields})
        self.event("fault", target=target, **fields)

    def close(self) -> None:
        """Flush what is kept and finish the recording (a write error was reported where it met)."""
        if self.recorder is None:
            return
        try:
            self.flush()
        except RecordingError:
            pass  # already reported by the step that met it
        finally:
            try:
                self._close_live()
            finally:
                self.recorder.close()

    def _close_live(self) -> None:
        """The live view's last rows sent, and what it sent and dropped, in the recording."""
        if self.live is not None and self.recorder is not None:
            self.recorder.tee = None
            self.event("live_view", **self.live.close())

    def close_tlog(self) -> None:
        if self.tlog is not None:
            self.tlog.close()

    def _transforms(self, gt: Any) -> list[tuple[str, str, tuple, tuple]]:
        """world -> base_link (the chassis), base_link -> each pod and wheel (their hinge angles)."""
        out = [("world", "base_link", tuple(gt.position_m), tuple(gt.quat_wxyz))]
        for name, angle in zip(("tilt_left", "tilt_right"), gt.tilt_rad):
            out.append(("base_link", name, self._child_frames[name], _about_y(angle)))
        for name, angle in zip(("wheel_left", "wheel_right"), gt.wheel_angle_rad):
            out.append(("base_link", name, self._child_frames[name], _about_y(angle)))
        return out


def link_stats(endpoints: dict[str, MavlinkEndpoint | None]) -> dict:
    """/hil/link_stats: each open link's frame and byte counts, bad frames, signing rejections."""
    out = {}
    for name, ep in endpoints.items():
        if ep is not None:
            st = ep.stats
            out[name] = {"frames_tx": st.frames_tx, "frames_rx": st.frames_rx, "bytes_tx": st.bytes_tx,
                         "bytes_rx": st.bytes_rx, "bad_frames": st.bad_frames,
                         "unsigned_rejected": st.unsigned_rejected, "badsig_rejected": st.badsig_rejected}
    return out
