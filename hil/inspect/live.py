"""The live view: a run streamed to a Rerun viewer while it flies (`--view`, `--view-url`,
`--view-serve`), through the same Scene as `hil view`.

The recorder hands each row it writes to `LiveView.take` too (McapRecorder.tee): a bounded
queue append on the period's thread, nothing more. A thread of its own wakes 30 times a
second, sends the robot's pose (sampled at 50 Hz of sim time), and every quarter second the
time series and log lines at their full rate. A row the queue cannot hold (a slow viewer, a
machine too busy) is dropped and counted. A viewer that goes away ends the live view with one
line; the run and its recording go on.
"""
from __future__ import annotations

import collections
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable
from urllib.parse import urlsplit

import rerun_cli

from hil.inspect.scene import APP_ID, Scene, recording_id
from hil.record.runfile import RunData, can_columns, flat_columns, modes_of

POSE_WALL_HZ = 30.0          # wakes of the live thread: the 3-D view's frame rate
POSE_SIM_HZ = 50.0           # the pose sampled in sim time (lockstep runs faster than the wall)
SERIES_EVERY_S = 0.25        # the time series and log lines, at full rate, in batches this far apart
PROBE_EVERY_S = 1.0          # is the viewer still there
MAX_QUEUED_ROWS = 200_000    # ~10 s of a run's rows; beyond, rows are dropped and counted
# how long the period's thread may wait for the GIL while the live thread holds it (CPython's
# default is 5 ms, two periods at 400 Hz): the period's replies then came late twice as often
SWITCH_INTERVAL_S = 0.0002
_FLAT = ("ground_truth", "fc_state", "setpoints", "power", "sticks")
_WANTED = frozenset(_FLAT + ("log", "events", "can_stats"))


class ViewerGone(ConnectionError):
    """The viewer's port no longer answers."""


class ViewError(ValueError):
    """The live view cannot start: what and where, in one line."""


def _answers(host: str, port: int, timeout_s: float = 0.5) -> bool:
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
        return True
    except OSError:
        return False


def rerun_binary() -> Path:
    """rerun-sdk's viewer and server binary itself: bin/rerun is a Python wrapper, and its child
    outlives a signal to it."""
    return Path(rerun_cli.__file__).with_name("rerun")


class Viewer:
    """Where a live view goes. One backend a kind, by name (VIEWERS), as python-can's interfaces."""

    kind = ""

    def __init__(self, arg: str) -> None:
        self.arg = arg

    def connect(self, rr: Any, rec: Any) -> str:
        """Point the recording stream at the viewer; return where it goes, for the one line."""
        raise NotImplementedError

    def check(self) -> None:
        """Before a run: raise ViewError, in one line, if this viewer cannot be reached."""

    def alive(self) -> bool:
        return True

    def close(self) -> None:
        pass


class GrpcViewer(Viewer):
    """`--view-url rerun+http://HOST:PORT/proxy`: a viewer (or `rerun --serve-grpc`) already running."""

    kind = "grpc"

    def __init__(self, arg: str) -> None:
        super().__init__(arg)
        u = urlsplit(arg)
        if not u.scheme.startswith("rerun") or u.hostname is None:
            raise ViewError(f"--view-url {arg!r}: expected rerun+http://HOST:PORT/proxy (what a Rerun viewer prints)")
        self.host, self.port = u.hostname, u.port or 9876

    def check(self) -> None:
        if not _answers(self.host, self.port, 2.0):
            raise ViewError(f"--view-url {self.arg}: nothing answers on {self.host}:{self.port} "
                            f"(start a viewer there: rerun --port {self.port})")

    def connect(self, rr: Any, rec: Any) -> str:
        self.check()
        rec.connect_grpc(self.arg)
        return self.arg

    def alive(self) -> bool:
        return _answers(self.host, self.port)


class SpawnViewer(Viewer):
    """`--view`: the Rerun viewer that rerun-sdk ships, on this machine (one already on the port is reused)."""

    kind = "spawn"

    def __init__(self, arg: str) -> None:
        super().__init__(arg)
        self.port = int(arg or 9876)

    def check(self) -> None:
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise ViewError("--view: no display here (DISPLAY and WAYLAND_DISPLAY unset); watch from a browser "
                            "with --view-serve, or from a viewer on another machine with --view-url")

    def connect(self, rr: Any, rec: Any) -> str:
        rr.spawn(port=self.port, executable_path=str(rerun_binary()), recording=rec)  # the venv bin need not be on PATH
        return f"the Rerun viewer on 127.0.0.1:{self.port}"

    def alive(self) -> bool:
        return _answers("127.0.0.1", self.port)


class ServeViewer(Viewer):
    """`--view-serve [HOST:]PORT`: a Rerun gRPC server and web viewer for browsers elsewhere. It is
    rerun-sdk's own `rerun --serve-web` in a process of its own (the SDK's server binds every
    interface; this one binds HOST, 127.0.0.1 unless named). The web viewer is on PORT + 1."""

    kind = "serve"

    def __init__(self, arg: str) -> None:
        super().__init__(arg)
        host, _, port = arg.rpartition(":") if ":" in arg else ("", "", arg)
        self.host, self.port = host or "127.0.0.1", int(port or 9876)
        self.proc: subprocess.Popen | None = None

    def connect(self, rr: Any, rec: Any) -> str:
        exe = rerun_binary()
        self.proc = subprocess.Popen([str(exe), "--serve-web", "--bind", self.host, "--port", str(self.port),
                                      "--web-viewer-port", str(self.port + 1)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 20.0
        # handed out only once both ports answer, and from our server (one already on the port would answer too)
        while not (_answers(self.host, self.port, 0.2) and _answers(self.host, self.port + 1, 0.2)
                   and self.proc.poll() is None):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise ViewerGone(f"--view-serve {self.host}:{self.port}: {exe} --serve-web did not serve ports "
                                 f"{self.port} and {self.port + 1} within 20 s (exit {self.proc.poll()}; "
                                 f"is a port taken?)")
            time.sleep(0.05)
        rec.connect_grpc(f"rerun+http://{self.host}:{self.port}/proxy")
        return (f"http://{self.host}:{self.port + 1}/?url=rerun%2Bhttp%3A%2F%2F{self.host}%3A{self.port}%2Fproxy "
                f"(a browser), rerun+http://{self.host}:{self.port}/proxy (rerun --connect)")

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def close(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()


VIEWERS: dict[str, type[Viewer]] = {v.kind: v for v in (GrpcViewer, SpawnViewer, ServeViewer)}


def check_viewer(spec: str) -> None:
    """Before a run: the spec parses and its viewer can be reached (ViewError, one line, if not)."""
    viewer_of(spec).check()


def viewer_of(spec: str) -> Viewer:
    """`KIND[:ARG]`: spawn[:PORT], grpc:URL, serve[:[HOST:]PORT] (what --view, --view-url, --view-serve make)."""
    kind, _, arg = spec.partition(":")
    cls = VIEWERS.get(kind)
    if cls is None:
        raise ViewError(f"live view {spec!r}: no kind {kind!r}; one of {', '.join(VIEWERS)}")
    return cls(arg)


class LiveView:
    """One run's live view: the rows the recorder writes, sent to a viewer from a thread of its own."""

    def __init__(self, viewer: Viewer, geoms: list[dict], frames: dict, firmware: str, recording_id: str,
                 say: Callable[[str], None] | None = None) -> None:
        self.viewer = viewer
        self._geoms, self._frames, self._firmware, self._rid = geoms, frames, firmware, recording_id
        self.say = say or (lambda line: print(line, file=sys.stderr, flush=True))
        self._q: collections.deque = collections.deque()
        self.closed = False
        self.dropped = 0
        self.where = ""
        self.ended: str | None = None          # why the live view ended before the run did
        self._rows: dict[str, list] = {k: [] for k in _WANTED}
        self._next_pose_ns = 0
        self._pose_from = 0                    # ground-truth rows already looked at for the pose
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._scene: Scene | None = None

    def start(self) -> "LiveView":
        # the SDK's own gRPC errors when a viewer goes away (two lines a time); ours says it in one
        os.environ.setdefault("RUST_LOG", "warn,re_grpc_client=off,re_sdk::recording_stream=off")
        import rerun as rr  # heavy optional: rerun-sdk, loaded by a view only
        rec = rr.RecordingStream(APP_ID, recording_id=self._rid)
        try:
            self.where = self.viewer.connect(rr, rec)
        except (OSError, RuntimeError) as exc:
            raise ViewError(f"live view ({self.viewer.kind} {self.viewer.arg}): {exc}") from exc
        self._scene = Scene(rr, rec, self._geoms, self._frames, modes_of(self._firmware))
        self._scene.static()
        self.say(f"hil: live view: {self.where}")
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch_interval, SWITCH_INTERVAL_S))
        self._thread = threading.Thread(target=self._run, name="hil-live-view", daemon=True)
        self._thread.start()
        return self

    def take(self, key: str, t_ns: int, value: Any) -> None:
        """The period's thread: keep a row for the live thread, or count it dropped. Never waits."""
        if self.closed or key not in _WANTED:
            return
        if len(self._q) < MAX_QUEUED_ROWS:
            self._q.append((key, t_ns, value))
        else:
            self.dropped += 1

    @property
    def sent_rows(self) -> int:
        return sum(self._scene.rows.values()) if self._scene else 0

    def close(self) -> dict:
        """The last rows sent, the stream flushed (a few seconds at most); what went, what was dropped."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10.0)
            sys.setswitchinterval(self._switch_interval)
        self.closed = True
        if self._scene is not None and self.ended is None:
            try:
                self._scene.rec.flush(timeout_sec=3.0)
            except Exception as exc:  # the viewer's trouble never ends the run
                self.ended = f"flush: {exc}"
        self.viewer.close()
        out = {"where": self.where, "sent_rows": self.sent_rows, "dropped_rows": self.dropped + len(self._q),
               "ended": self.ended or ""}
        self._q.clear()
        self.say(f"hil: live view: {out['sent_rows']} rows sent, {out['dropped_rows']} dropped"
                 + (f"; it ended early: {self.ended}" if self.ended else ""))
        return out

    def _run(self) -> None:
        next_series = next_probe = time.monotonic()
        try:
            while True:
                stopping = self._stop.wait(1.0 / POSE_WALL_HZ)
                self._drain()
                now = time.monotonic()
                self._send_pose()
                if stopping or now >= next_series:
                    next_series = now + SERIES_EVERY_S
                    self._send_rest()
                if stopping:
                    return
                if now >= next_probe:
                    next_probe = now + PROBE_EVERY_S
                    if not self.viewer.alive():
                        raise ViewerGone(f"the viewer at {self.where} went away")
        except Exception as exc:  # the viewer's trouble never ends the run or its recording
            self.ended = str(exc) or type(exc).__name__
            self.closed = True
            self.say(f"hil: live view: ended ({self.ended}); the run and its recording go on")
            if self._scene is not None:
                self._scene.rec.disconnect()

    def _drain(self) -> None:
        q, rows = self._q, self._rows
        for _ in range(len(q)):
            key, t_ns, value = q.popleft()
            rows[key].append((t_ns, value))

    def _send_pose(self) -> None:
        """The ground truth's rows since the last pose, one every 1/POSE_SIM_HZ of sim time."""
        picked, step = [], round(1e9 / POSE_SIM_HZ)
        for t_ns, v in self._rows["ground_truth"][self._pose_from:]:
            if t_ns >= self._next_pose_ns:
                picked.append(v)
                self._next_pose_ns = t_ns + step
        self._pose_from = len(self._rows["ground_truth"])
        if picked:
            assert self._scene is not None
            self._scene.pose(flat_columns("ground_truth", picked))

    def _send_rest(self) -> None:
        rows, self._rows = self._rows, {k: [] for k in _WANTED}
        self._pose_from = 0
        batch = RunData(Path(""))
        for key in _FLAT:
            if rows[key]:
                batch.columns[key] = flat_columns(key, [v for _, v in rows[key]])
        if rows["can_stats"]:
            batch.columns["can_stats"] = can_columns([v for _, v in rows["can_stats"]])
        batch.log = [(t_ns * 1e-9, level, name, text) for t_ns, (level, text, name) in rows["log"]]
        batch.events = [v for _, v in rows["events"]]
        assert self._scene is not None
        self._scene.series(batch)
        self._scene.text(batch)


def attach(spec: str, recorder: Any, geoms: list[dict], frames: dict, firmware: str,
           say: Callable[[str], None] | None = None) -> LiveView:
    """Start a live view of this recording (spec: viewer_of) and hand it every row the recorder takes."""
    view = LiveView(viewer_of(spec), geoms, frames, firmware, recording_id(recorder.path), say).start()
    recorder.tee = view
    return view
