"""`hil view RUN.mcap [-o RUN.rrd]`: a run in Rerun, with a saved blueprint.

The run goes in whole through the Scene (hil/inspect/scene.py), the entities and blueprint the
live view shares. The robot is drawn from the MJCF of the vehicle file stored in the recording.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

from sim_server.physics import DoubleBeePhysics
from sim_server.vehicle import load_vehicle

from hil.inspect.scene import APP_ID, Scene, blueprint, recording_id
from hil.record.runfile import RunData, mode_names, read_run


def robot_geometry(run: RunData) -> tuple[list[dict], dict[str, tuple[float, float, float]]]:
    """Geoms and hinge positions from the vehicle file inside the recording."""
    toml = run.attachments.get("vehicle.toml")
    if toml is None:
        raise ValueError(f"{run.path}: no vehicle.toml attachment; recorded by an older bench?")
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "vehicle.toml"
        p.write_bytes(toml)
        ph = DoubleBeePhysics(load_vehicle(p))
    return ph.geoms(), ph.child_frames()


def convert(mcap_path: Path | str, out: Path | str | None = None, spawn: bool = False) -> dict:
    """Write (or spawn a viewer with) the run; return what went in: rows per entity, timing."""
    import rerun as rr  # heavy optional: rerun-sdk, loaded by a view only
    t0 = time.perf_counter()
    run = read_run(mcap_path)
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id(mcap_path))
    if out is not None:
        rec.save(str(out))
    elif spawn:
        rec.spawn()
    has_truth = len(run.columns.get("ground_truth", {}).get("time_s", ()))
    geoms, frames = robot_geometry(run) if has_truth else ([], {})
    scene = Scene(rr, rec, geoms, frames, mode_names(run))
    scene.static()
    scene.send(run)
    rec.flush()
    if out is not None:
        rec.disconnect()
        blueprint().save(APP_ID, str(Path(out).with_suffix(".rbl")))
    return {"rows": {k: v for k, v in scene.rows.items() if v}, "seconds": time.perf_counter() - t0,
            "truncated": run.truncated, "counts": run.counts}
