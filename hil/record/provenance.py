"""What a recording says about where it came from: metadata records of run.mcap.

Kept apart from the recorder so the recorder stays a writer; none of this is wall-clock time,
so two runs of the same revision write the same metadata (the determinism test compares it).
"""
from __future__ import annotations

import platform
import subprocess
import tomllib
from importlib import metadata
from pathlib import Path
from typing import Any

from hil.record.recorder import McapRecorder

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("doublebee-hil", "mujoco", "numpy", "pymavlink", "mcap", "protobuf", "python-can", "dronecan",
            "mavsdk", "rerun-sdk", "foxglove-schemas-protobuf")


def open_run_recording(path: Path, params: Any, run: dict[str, str]) -> McapRecorder:
    """run.mcap with the run's metadata (`run`, plus the revision and the physics rates), the
    vehicle file's provenance and the package versions, and the vehicle file attached."""
    return McapRecorder(path, {**run, "git_revision": git_revision(), "timestep_s": repr(params.physics.timestep_s),
                               "control_rate_hz": repr(params.physics.control_rate_hz)},
                        extra_metadata={"vehicle": vehicle_metadata(params.source), "versions": package_versions()},
                        attachments={"vehicle.toml": ("application/toml", Path(params.source).read_bytes())})


def git_revision(root: Path = ROOT) -> str:
    """HEAD's hash, with `-dirty` if the work tree has changes; `unknown` outside a checkout."""
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return rev + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def vehicle_metadata(path: Path) -> dict[str, str]:
    """The vehicle file, flattened to `section.key = value` strings (MCAP metadata is str -> str)."""
    flat: dict[str, str] = {"file": str(path)}

    def walk(prefix: str, node: object) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(f"{prefix}.{k}" if prefix else k, v)
        else:
            flat[prefix] = repr(node)

    walk("", tomllib.loads(Path(path).read_text()))
    return flat
