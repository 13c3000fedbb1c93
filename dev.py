#!/usr/bin/env python3
"""Set up .venv/ and run the bench's main job or its tests. Needs only python3 and pip.

    python3 dev.py run    # the default loopback suite (every plan), then the ArduPilot and PX4 SITL and PX4 HITL plans; under runs/
    python3 dev.py test   # the unit and integration tests (tests/); pytest arguments pass through
    python3 dev.py bench  # hil bench: real-time factors and the per-period breakdown
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
STAMP = VENV / ".installed"
NATIVE = ROOT / "native"            # the Rust core (hil_core), built with maturin from crates.io
NATIVE_STAMP = VENV / ".native-hash"
WHEELS = VENV / "native-wheel"      # the native core's wheel, built here, then installed
# a test peer, installed without its map/video dependencies (hundreds of MB the console never imports)
MAVPROXY = ["MAVProxy==1.8.75", "defusedxml>=0.7.1", "pynmeagps"]


def sh(*cmd: str | Path) -> None:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    subprocess.run([str(c) for c in cmd], cwd=ROOT, check=True)


def setup() -> None:
    if not (BIN / "python").exists():
        try:
            sh(sys.executable, "-m", "venv", VENV)
        except subprocess.CalledProcessError:
            # Debian's python3 without python3-venv: virtualenv from pip does the same job
            sh(sys.executable, "-m", "pip", "install", "--user", "virtualenv")
            sh(sys.executable, "-m", "virtualenv", VENV)
    pyproject = ROOT / "pyproject.toml"
    deps = not STAMP.exists() or STAMP.stat().st_mtime < pyproject.stat().st_mtime
    if deps:
        sh(BIN / "python", "-m", "pip", "install", "--upgrade", "pip")
    native = native_hash()
    build = None
    if not NATIVE_STAMP.exists() or NATIVE_STAMP.read_text() != native:
        # pip builds the wheel with maturin (from PyPI) and cargo (crates from crates.io,
        # Cargo.lock), beside the dependencies' install: cargo wants the cores, pip the network
        shutil.rmtree(WHEELS, ignore_errors=True)
        print("+ (beside the install)", BIN / "python", "-m", "pip", "wheel", "--no-deps", "-w", WHEELS, NATIVE, flush=True)
        build = subprocess.Popen([str(BIN / "python"), "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(WHEELS),
                                  str(NATIVE)], cwd=ROOT)
    try:
        if deps:
            # compiled here, not skipped (--no-compile): where PYTHONDONTWRITEBYTECODE is set (this
            # machine's CI), every process then compiled what it imported, 4.5 s against 2.2 s a start
            sh(BIN / "python", "-m", "pip", "install", "-e", ROOT)
            sh(BIN / "python", "-m", "pip", "install", "--no-deps", *MAVPROXY)
            STAMP.touch()
    finally:
        if build is not None and build.wait() != 0:
            raise subprocess.CalledProcessError(build.returncode, "pip wheel native")
    if build is not None:
        sh(BIN / "python", "-m", "pip", "install", "--force-reinstall", "--no-deps", *WHEELS.glob("hil_core-*.whl"))
        NATIVE_STAMP.write_text(native)


def native_hash() -> str:
    """The native sources' digest: the core is rebuilt when any of them changes."""
    h = hashlib.sha256()
    for f in sorted([*NATIVE.glob("src/**/*.rs"), *(NATIVE / n for n in ("Cargo.toml", "Cargo.lock", "pyproject.toml"))]):
        if f.exists():
            h.update(f.relative_to(NATIVE).as_posix().encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("run", "test", "bench", "setup"):
        print(__doc__.strip())
        return 2
    setup()
    cmd, rest = argv[0], argv[1:]
    try:
        if cmd == "run":
            sh(BIN / "hil", "run", "--fc", "loopback", "--out", "runs/loopback", "--workers", "auto", *rest)
            if not rest:  # and real ArduPilot and PX4 on the same physics (skipped, saying where it looked, without them)
                sh(BIN / "hil", "run", "test_plans/ardupilot_gcs*", "test_plans/ardupilot_stick*",
                   "test_plans/ardupilot_takeoff*", "--fc", "ardupilot-sitl", "--out", "runs/ardupilot", "--workers", "auto")
                # on DroneCAN in real time (docs/can.md): mostly waiting, so the three at once
                sh(BIN / "hil", "run", "test_plans/ardupilot_dronecan_*", "--fc", "ardupilot-sitl",
                   "--out", "runs/ardupilot-dronecan", "--workers", "3")
                sh(BIN / "hil", "run", "test_plans/px4_*", "--fc", "px4-sitl", "--out", "runs/px4", "--workers", "auto")
                # PX4 HITL on a serial port, in real time: the four at once (41 s, against 67 s two at a
                # time); PX4's threads and the bench's period run SCHED_FIFO, so they keep their deadlines
                sh(BIN / "hil", "run", "test_plans/px4_hitl_*", "--fc", "px4-hitl", "--out", "runs/px4-hitl",
                   "--workers", "4")
        elif cmd == "test":
            # the plans are the main job (`run`): here the tests, unless told what to run
            # pytest-xdist: a worker a core and one more, since the real-time tests wait on the wall
            # clock, not on a core (on 2 cores: 141 s, against 154-163 s with a worker a core)
            workers = str((os.cpu_count() or 1) + 1)
            # worksteal: an idle worker takes tests queued on a busy one (the campaign tests run a minute each)
            sh(BIN / "python", "-m", "pytest", *(rest or ["-n", workers, "--dist", "worksteal", "tests"]))
        elif cmd == "bench":
            sh(BIN / "hil", "bench", *rest)
    except subprocess.CalledProcessError as exc:
        return exc.returncode or 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
