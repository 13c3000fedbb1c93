"""The live view: a real `hil run --view-url` and `hil serve --view-url` streamed to a Rerun
server in another process (rerun-sdk's own binary, saving what it hears to an .rrd), read back;
a viewer killed mid-run; the web viewer of `--view-serve`."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from hil.inspect.live import MAX_QUEUED_ROWS, GrpcViewer, LiveView, check_viewer, rerun_binary, viewer_of
from hil.record.runfile import read_run

ROOT = Path(__file__).resolve().parent.parent


def _rerun_binary() -> str:
    return str(rerun_binary())  # the real binary: bin/rerun is a Python wrapper whose child outlives a kill


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _answers(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
        return True
    except OSError:
        return False


class RerunServer:
    def __init__(self, tmp_path: Path) -> None:
        self.port = _free_port()
        self.rrd = tmp_path / "live.rrd"
        self.url = f"rerun+http://127.0.0.1:{self.port}/proxy"
        env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "xdg"))
        subprocess.run([_rerun_binary(), "analytics", "disable"], env=env, capture_output=True, timeout=60)
        self.proc = subprocess.Popen([_rerun_binary(), "--bind", "127.0.0.1", "--port", str(self.port),
                                      "--save", str(self.rrd)], env=env, stdout=subprocess.DEVNULL,
                                     stderr=open(tmp_path / "rerun.log", "wb"))
        deadline = time.monotonic() + 60
        while not _answers(self.port):  # handed out once it answers
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.proc.kill()
                raise RuntimeError(f"rerun --port {self.port} did not answer in 60 s (exit {self.proc.poll()}): "
                                   f"{(tmp_path / 'rerun.log').read_text(errors='replace')[-2000:]}")
            time.sleep(0.05)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def rerun_server(tmp_path):
    server = RerunServer(tmp_path)
    yield server
    server.stop()
    if server.proc.poll() is None:
        server.proc.kill()


def _entities(rrd: Path) -> tuple[dict[str, int], set[str], dict[str, set[str]]]:
    from rerun.chunk import RrdReader
    rows: dict[str, int] = {}
    static: set[str] = set()
    components: dict[str, set[str]] = {}
    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path.startswith("/__"):
            continue  # the recording's own properties
        if chunk.is_static:
            static.add(chunk.entity_path)
        else:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        components.setdefault(chunk.entity_path, set()).update(f.name for f in chunk.to_record_batch().schema)
    return rows, static, components


def _live_event(mcap: Path) -> dict:
    return next(e for e in read_run(mcap).events if e.get("event") == "live_view")


def test_a_plan_streamed_live_has_hil_views_entities_the_pose_and_the_mode_timeline(rerun_server, tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "test_plans/ground_recovery", "--out", str(out),
                        "--view-url", rerun_server.url, "--no-traces"], capture_output=True, text=True, timeout=600,
                       cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    rerun_server.stop()
    mcap = out / "ground_recovery" / "run.mcap"
    event = _live_event(mcap)
    assert event["dropped_rows"] == 0 and not event["ended"] and event["sent_rows"] > 10_000, event

    from hil.inspect.view import convert
    convert(mcap, tmp_path / "view.rrd")
    live_rows, live_static, live_components = _entities(rerun_server.rrd)
    view_rows, view_static, _ = _entities(tmp_path / "view.rrd")
    assert set(live_rows) == set(view_rows)          # one definition: the same entities as hil view
    assert live_static == view_static and "/world/robot/chassis" in live_static
    run = read_run(mcap)
    n_truth = run.counts["/sim/ground_truth"]
    # the pose sampled at 50 Hz of sim time (400 Hz recorded); the chassis and each hinge alike
    for entity in ("/world/robot", "/world/robot/tilt_left", "/world/robot/wheel_right"):
        assert abs(live_rows[entity] - n_truth / 8) <= 2, (entity, live_rows[entity], n_truth)
        assert {"Transform3D:translation", "Transform3D:quaternion"} <= live_components[entity]
    # scalars and the mode timeline at their full rate, as hil view has them
    for entity in ("/attitude/theta_deg/truth", "/attitude/theta_deg/fc", "/fc/mode", "/power/total_w", "/log/modes"):
        assert live_rows[entity] == view_rows[entity], entity
    assert live_rows["/log/modes"] >= 2  # IDLE, then GROUND at least
    # the run's own last line (the live view's counts) is written after the view closed
    assert live_rows["/log/all"] == view_rows["/log/all"] - 1


def test_a_viewer_killed_mid_run_ends_the_live_view_in_one_line_not_the_run(rerun_server, tmp_path):
    out = tmp_path / "serve"
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "serve", "--fc", "loopback", "--seconds", "6",
                          "--out", str(out), "--view-url", rerun_server.url],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        deadline = time.monotonic() + 120
        while not (rerun_server.rrd.exists() and rerun_server.rrd.stat().st_size > 200_000):
            assert p.poll() is None, p.communicate()
            assert time.monotonic() < deadline, "no live data reached the viewer in 120 s"
            time.sleep(0.05)
        rerun_server.proc.kill()  # the viewer goes away mid-run
        stdout, stderr = p.communicate(timeout=180)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, stdout[-2000:] + stderr[-2000:]
    ended = [line for line in stderr.splitlines() if "live view: ended" in line]
    assert len(ended) == 1 and "went away" in ended[0], stderr[-2000:]
    assert "ERROR" not in stderr, stderr[-2000:]  # the SDK's own gRPC errors are not shown
    run = read_run(out / "run.mcap")
    assert run.truncated is None
    assert abs(run.counts["/sim/ground_truth"] - 6.0 * 400) <= 2  # the recording is whole
    event = _live_event(out / "run.mcap")
    assert "went away" in event["ended"] and event["sent_rows"] > 0


def test_view_serve_hosts_the_web_viewer_and_grpc_on_loopback(tmp_path):
    port = _free_port()
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "xdg"))
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "serve", "--fc", "loopback", "--seconds", "5",
                          "--out", str(tmp_path / "serve"), "--view-serve", f"127.0.0.1:{port}"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: [lines.append(line) for line in p.stderr], daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 120
        while not any("live view:" in line for line in lines):
            assert p.poll() is None and time.monotonic() < deadline, "".join(lines)[-2000:]
            time.sleep(0.05)
        line = next(line for line in lines if "live view:" in line)
        assert f"http://127.0.0.1:{port + 1}/" in line, line
        page = urllib.request.urlopen(f"http://127.0.0.1:{port + 1}/", timeout=10).read().decode()
        assert "Rerun" in page and _answers(port)
        p.wait(timeout=180)
        reader.join(30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, "".join(lines)[-2000:]
    assert not _answers(port)  # the server ends with the run
    event = _live_event(tmp_path / "serve" / "run.mcap")
    assert event["sent_rows"] > 0 and not event["ended"], event


def test_the_period_never_waits_a_full_queue_drops_and_counts(monkeypatch):
    import hil.inspect.live as live
    monkeypatch.setattr(live, "MAX_QUEUED_ROWS", 5)
    view = LiveView(viewer_of("grpc:rerun+http://127.0.0.1:9/proxy"), [], {}, "doublebee", "x", say=lambda s: None)
    for k in range(8):
        view.take("power", k, [0.0])
    view.take("mavlink_tx", 9, b"")   # wire bytes are not the view's
    assert len(view._q) == 5 and view.dropped == 3
    assert MAX_QUEUED_ROWS > 5


def test_a_wrong_view_is_one_line_naming_it():
    with pytest.raises(ValueError, match="nothing answers on 127.0.0.1:9"):
        check_viewer("grpc:rerun+http://127.0.0.1:9/proxy")
    with pytest.raises(ValueError, match="expected rerun\\+http://HOST:PORT/proxy"):
        GrpcViewer("http://127.0.0.1:9876")
    with pytest.raises(ValueError, match="no kind 'vnc'"):
        viewer_of("vnc:1")
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--view-serve", "--workers", "2", "--out", "/tmp/x"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "--view-serve serves one run at a time" in r.stderr
    r = subprocess.run([sys.executable, "-m", "hil.cli", "bench", "--view-url", "rerun+http://127.0.0.1:9/proxy"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "add --realtime" in r.stderr
    headless = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = subprocess.run([sys.executable, "-m", "hil.cli", "serve", "--seconds", "1", "--view", "--out", "/tmp/x"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT, env=headless)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--view: no display here" in r.stderr, r.stderr
