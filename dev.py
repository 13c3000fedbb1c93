#!/usr/bin/env python3
"""Set up .venv/ and run the bench's main job or its tests. Needs only python3 (its venv, and its pip,
which installs uv; uv installs the rest).

    python3 dev.py run       # the main job: the default loopback suite (every plan), under runs/loopback
    python3 dev.py test      # the unit and integration tests (tests/); pytest arguments pass through
    python3 dev.py firmware  # the plans on real firmware: ArduPilot SITL (JSON, DroneCAN), PX4 SITL, PX4 HITL
    python3 dev.py bench     # hil bench: real-time factors and the per-period breakdown
    python3 dev.py setup     # the set-up alone, which each command above does first (and skips when done)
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
PYCACHE = VENV / "pycache"          # every process's bytecode, ours and site-packages' (sys.pycache_prefix)
UV = VENV / "uv" / "bin" / "uv"     # uv from PyPI, put there by python3's own pip: the venv has none


def sh(*cmd: str | Path, env: dict[str, str] | None = None) -> None:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    subprocess.run([str(c) for c in cmd], cwd=ROOT, check=True, env=env)


def uv(*args: str | Path) -> list[str]:
    """uv, pip's drop-in from PyPI: it fetches the wheels in parallel (7 s for what pip took 42-65 s)."""
    return [str(UV), *map(str, args)]


def make_venv() -> None:
    """A venv without pip: uv installs into it, and pip's own install into a venv (ensurepip) is
    6 s of a 66 s set-up."""
    try:
        sh(sys.executable, "-m", "venv", "--without-pip", VENV)
    except subprocess.CalledProcessError:
        # Debian's python3 without python3-venv: virtualenv from pip does the same job
        sh(sys.executable, "-m", "pip", "install", "--user", "virtualenv")
        sh(sys.executable, "-m", "virtualenv", "--no-pip", "--no-setuptools", "--no-wheel", VENV)


def install_uv() -> None:
    target = UV.parent.parent
    env = {"PIP_ROOT_USER_ACTION": "ignore", **os.environ}  # no warning for root, where CI runs
    try:
        sh(sys.executable, "-m", "pip", "install", "-q", "--disable-pip-version-check", "--target", target, "uv>=0.5",
           env=env)
    except subprocess.CalledProcessError:
        # a python3 with no pip of its own: the venv's, from the copy Python ships (ensurepip)
        sh(BIN / "python", "-m", "ensurepip", "-q")
        sh(BIN / "python", "-m", "pip", "install", "-q", "--target", target, "uv>=0.5", env=env)


def bytecode_in_venv() -> None:
    """Every process of the venv keeps its bytecode in .venv/pycache, compiled once on first import,
    through a .pth file that site.py runs at each start (so `hil`, the tests and Ray's workers
    alike). The install then compiles nothing (23 s of pip's 65 s here), and a machine that sets
    PYTHONDONTWRITEBYTECODE (this one's CI does) no longer compiles our code again in each of the
    few hundred processes a test run starts."""
    purelib = subprocess.run([str(BIN / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    line = f"import sys; sys.pycache_prefix = {str(PYCACHE)!r}; sys.dont_write_bytecode = False\n"
    pth = Path(purelib) / "_venv_bytecode.pth"
    if not pth.exists() or pth.read_text() != line:
        pth.write_text(line)


def setup() -> None:
    if not (BIN / "python").exists():
        make_venv()
    bytecode_in_venv()
    if not UV.exists():
        install_uv()
    pyproject = ROOT / "pyproject.toml"
    deps = not STAMP.exists() or STAMP.stat().st_mtime < pyproject.stat().st_mtime
    native = native_hash()
    build = None
    if not NATIVE_STAMP.exists() or NATIVE_STAMP.read_text() != native:
        # the wheel, built with maturin (from PyPI) and cargo (crates from crates.io, Cargo.lock),
        # beside the dependencies' install: cargo wants the cores, the install the network
        shutil.rmtree(WHEELS, ignore_errors=True)
        cmd = uv("build", "-q", "--wheel", "--out-dir", WHEELS, NATIVE)
        print("+ (beside the install)", " ".join(cmd), flush=True)
        build = subprocess.Popen(cmd, cwd=ROOT)
    try:
        if deps:
            sh(*uv("pip", "install", "-q", "--python", BIN / "python", "-e", ROOT))
            sh(*uv("pip", "install", "-q", "--python", BIN / "python", "--no-deps", *MAVPROXY))
            STAMP.touch()
    finally:
        if build is not None and build.wait() != 0:
            raise subprocess.CalledProcessError(build.returncode, "uv build native")
    if build is not None:
        sh(*uv("pip", "install", "-q", "--python", BIN / "python", "--reinstall", "--no-deps",
               *WHEELS.glob("hil_core-*.whl")))
        NATIVE_STAMP.write_text(native)


def native_hash() -> str:
    """The native sources' digest: the core is rebuilt when any of them changes."""
    h = hashlib.sha256()
    for f in sorted([*NATIVE.glob("src/**/*.rs"), *(NATIVE / n for n in ("Cargo.toml", "Cargo.lock", "pyproject.toml"))]):
        if f.exists():
            h.update(f.relative_to(NATIVE).as_posix().encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("run", "firmware", "test", "bench", "setup"):
        print(__doc__.strip())
        return 2
    setup()
    cmd, rest = argv[0], argv[1:]
    try:
        if cmd == "run":
            sh(BIN / "hil", "run", "--fc", "loopback", "--out", "runs/loopback", "--workers", "auto", *rest)
        elif cmd == "firmware":  # each skips in one line, saying where it looked, without its firmware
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
