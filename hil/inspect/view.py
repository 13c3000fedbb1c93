"""`hil view RUN.mcap [-o RUN.rrd]`: a run in Rerun, with a saved blueprint.

Everything goes in as columns (`send_columns`), one call per entity: Rerun takes ~9k single
`log` calls a second, far too few for a 400 Hz run. The robot is drawn from the MJCF of the
vehicle file stored in the recording (its geoms, per body) and posed per period from the
ground truth: the chassis in the world, the pods and wheels on their hinges. Timeline
`sim_time` is the recording's sim time. Entities (docs/recording.md):
- /world/robot/...         3-D robot (the view's grid is the floor, z = 0)
- /attitude/{theta,roll,yaw}_deg/{truth,fc,setpoint}, /attitude/axle_tilt_deg/truth (roll that stays
  defined near pitch +-90 deg, where Euler roll and yaw jump)
- /actuators/{thrust_n,tilt_deg}/{left,right}, /wheels/{torque_nm,speed_rad_s}/{left,right}
- /position/altitude_m, /pilot/sticks/{roll,pitch,throttle,yaw}
- /power/{total_w,propellers_w,wheels_w}, /battery/{voltage_v,soc_pct}
- /fc/mode (scalar) and /log/modes (one line per mode change), /log/all (every log line),
  /log/measurements (the plan's measurements with their limits), /log/faults (injected faults),
  /log/stand (the take-off stand holding, letting go, catching)
"""
from __future__ import annotations

import hashlib
import math
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from sim_server.physics import DoubleBeePhysics
from sim_server.vehicle import load_vehicle

from hil.record.runfile import RunData, axle_tilt_deg, mode_names, read_run, roll_yaw_deg

APP_ID = "doublebee_hil"
TIMELINE = "sim_time"


def _quat_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    return np.column_stack([q_wxyz[:, 1], q_wxyz[:, 2], q_wxyz[:, 3], q_wxyz[:, 0]])


def _about_y_xyzw(angle: np.ndarray) -> np.ndarray:
    z = np.zeros_like(angle)
    return np.column_stack([z, np.sin(angle / 2), z, np.cos(angle / 2)])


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


def _log_geometry(rr: Any, rec: Any, geoms: list[dict]) -> None:
    for g in geoms:
        path = "world/robot" if g["body"] == "chassis" else f"world/robot/{g['body']}"
        path += f"/{g['name']}"
        q = g["quat_wxyz"]
        quat = [q[1], q[2], q[3], q[0]]
        color = [round(255 * c) for c in g["rgba"]]
        if g["type"] == "box":
            arch = rr.Boxes3D(half_sizes=[g["size"]], centers=[g["pos"]], quaternions=[quat], colors=[color],
                              fill_mode="solid")
        elif g["type"] == "cylinder":
            arch = rr.Cylinders3D(lengths=[2 * g["size"][1]], radii=[g["size"][0]], centers=[g["pos"]],
                                  quaternions=[quat], colors=[color], fill_mode="solid")
        elif g["type"] == "sphere":
            arch = rr.Ellipsoids3D(half_sizes=[[g["size"][0]] * 3], centers=[g["pos"]], colors=[color],
                                   fill_mode="solid")
        elif g["type"] == "capsule":
            arch = rr.Capsules3D(lengths=[2 * g["size"][1]], radii=[g["size"][0]], translations=[g["pos"]],
                                 quaternions=[quat], colors=[color])
        else:
            continue
        rec.log(path, arch, static=True)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)


def _scalars(rr: Any, rec: Any, path: str, t: np.ndarray, v: np.ndarray) -> int:
    if len(t) == 0:
        return 0
    rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                     columns=rr.Scalars.columns(scalars=np.asarray(v, dtype=float)))
    return len(t)


def _event_lines(events: list[dict], kind: str, level: str) -> list[tuple[float, str, str]]:
    """Events of one kind as log lines: `kind key=value ...`."""
    return [(e["time_s"], level, kind + " " + " ".join(f"{k}={v}" for k, v in e.items() if k not in ("time_s", "event")))
            for e in events if e.get("event") == kind]


def _text(rr: Any, rec: Any, path: str, rows: list[tuple[float, str, str]]) -> int:
    if not rows:
        return 0
    rows = sorted(rows, key=lambda r: r[0])
    rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=[r[0] for r in rows])],
                     columns=rr.TextLog.columns(text=[r[2] for r in rows], level=[r[1] for r in rows]))
    return len(rows)


def blueprint() -> Any:
    import rerun.blueprint as rrb  # heavy optional: rerun-sdk, loaded by a view only
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                # the eye follows the robot: a flight plan ends metres from where it began
                rrb.Spatial3DView(origin="/world", name="Robot (floor grid: 1 m)",
                                  eye_controls=rrb.EyeControls3D(tracking_entity="/world/robot"),
                                  line_grid=rrb.LineGrid3D(visible=True, spacing=1.0)),
                rrb.TextLogView(origin="/log/all", name="Log"),
                rrb.TextLogView(origin="/log/measurements", name="Measurements"),
                rrb.TextLogView(origin="/log/faults", name="Injected faults"),
                rrb.TextLogView(origin="/log/stand", name="Take-off stand"),
                row_shares=[3, 2, 1, 1, 1]),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/attitude", name="Attitude: truth, FC estimate, set-point (deg)"),
                rrb.TimeSeriesView(origin="/actuators", name="Thrust (N) and tilt (deg)"),
                rrb.TimeSeriesView(origin="/wheels", name="Wheel torque (N m) and speed (rad/s)"),
                rrb.TimeSeriesView(origin="/position", name="Altitude (m)"),
                rrb.TimeSeriesView(origin="/power", name="Electrical power (W)"),
                rrb.TimeSeriesView(origin="/battery", name="Battery: voltage (V), state of charge (%)"),
                rrb.TimeSeriesView(origin="/fc/mode", name="Mode (HEARTBEAT.custom_mode; names on /log/modes)"),
                rrb.TimeSeriesView(origin="/pilot", name="Sticks")),
            column_shares=[2, 3]),
        collapse_panels=True)


def convert(mcap_path: Path | str, out: Path | str | None = None, spawn: bool = False) -> dict:
    """Write (or spawn a viewer with) the run; return what went in: rows per entity, timing."""
    import rerun as rr  # heavy optional: rerun-sdk, loaded by a view only
    t0 = time.perf_counter()
    run = read_run(mcap_path)
    rid = hashlib.sha256(str(Path(mcap_path).resolve()).encode()).hexdigest()[:32]
    rec = rr.RecordingStream(APP_ID, recording_id=rid)
    if out is not None:
        rec.save(str(out))
    elif spawn:
        rec.spawn()
    bp = blueprint()
    rec.send_blueprint(bp)
    rows: dict[str, int] = {}
    gt = run.columns.get("ground_truth", {})
    t = gt.get("time_s", np.empty(0))
    if len(t):
        geoms, frames = robot_geometry(run)
        _log_geometry(rr, rec, geoms)
        rec.send_columns("world/robot", indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                         columns=rr.Transform3D.columns(translation=gt["position_m"],
                                                        quaternion=_quat_xyzw(gt["quat_wxyz"])))
        rows["/world/robot"] = len(t)
        for i, side in enumerate(("left", "right")):
            for body, angle in ((f"tilt_{side}", gt["tilt_rad"][:, i]), (f"wheel_{side}", gt["wheel_angle_rad"][:, i])):
                origin = np.tile(frames[body], (len(t), 1))
                rec.send_columns(f"world/robot/{body}", indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                                 columns=rr.Transform3D.columns(translation=origin, quaternion=_about_y_xyzw(angle)))
                rows[f"/world/robot/{body}"] = len(t)
        roll, yaw = roll_yaw_deg(gt["quat_wxyz"])
        # Euler roll and yaw jump near pitch +-90 deg (lying down): the axle's tilt stays defined there
        series = {"attitude/theta_deg/truth": np.degrees(gt["pitch_rad"]), "attitude/roll_deg/truth": roll,
                  "attitude/yaw_deg/truth": yaw, "attitude/axle_tilt_deg/truth": axle_tilt_deg(gt["quat_wxyz"]),
                  "position/altitude_m": gt["position_m"][:, 2]}
        for i, side in enumerate(("left", "right")):
            series[f"actuators/thrust_n/{side}"] = gt["thrust_n"][:, i]
            series[f"actuators/tilt_deg/{side}"] = np.degrees(gt["tilt_rad"][:, i])
            series[f"wheels/torque_nm/{side}"] = gt["wheel_torque_nm"][:, i]
            series[f"wheels/speed_rad_s/{side}"] = gt["wheel_speed_rad_s"][:, i]
        for path, v in series.items():
            rows["/" + path] = _scalars(rr, rec, path, t, v)
    fc = run.columns.get("fc_state", {})
    if len(fc.get("time_s", ())):
        tf = fc["time_s"]
        rows["/attitude/theta_deg/fc"] = _scalars(rr, rec, "attitude/theta_deg/fc", tf, np.degrees(fc["theta_rad"]))
        rows["/attitude/roll_deg/fc"] = _scalars(rr, rec, "attitude/roll_deg/fc", tf, np.degrees(fc["roll_rad"]))
        # the FC reports aviation yaw (about down); the truth above is about up
        rows["/attitude/yaw_deg/fc"] = _scalars(rr, rec, "attitude/yaw_deg/fc", tf, -np.degrees(fc["yaw_rad"]))
        rows["/fc/mode"] = _scalars(rr, rec, "fc/mode", tf, fc["mode"])
        changes, last, names = [], None, mode_names(run)
        for ti, m in zip(tf, fc["mode"]):
            if not math.isnan(m) and m != last:
                changes.append((float(ti), "INFO", f"mode {names.get(int(m), str(int(m)))}"))
                last = m
        rows["/log/modes"] = _text(rr, rec, "log/modes", changes)
    sp = run.columns.get("setpoints", {})
    if len(sp.get("time_s", ())):
        ts = sp["time_s"]
        rows["/attitude/theta_deg/setpoint"] = _scalars(rr, rec, "attitude/theta_deg/setpoint", ts, np.degrees(sp["theta_rad"]))
        rows["/attitude/roll_deg/setpoint"] = _scalars(rr, rec, "attitude/roll_deg/setpoint", ts, np.degrees(sp["roll_rad"]))
    pw = run.columns.get("power", {})
    if len(pw.get("time_s", ())):
        tp = pw["time_s"]
        for path, v in (("power/total_w", pw["total_w"]), ("power/propellers_w", pw["propeller_w"].sum(axis=1)),
                        ("power/wheels_w", pw["wheel_w"].sum(axis=1)), ("battery/voltage_v", pw["voltage_v"]),
                        ("battery/soc_pct", 100 * pw["soc"])):
            rows["/" + path] = _scalars(rr, rec, path, tp, v)
    st = run.columns.get("sticks", {})
    if len(st.get("time_s", ())):
        for k in ("roll", "pitch", "throttle", "yaw"):
            rows[f"/pilot/sticks/{k}"] = _scalars(rr, rec, f"pilot/sticks/{k}", st["time_s"], st[k])
    rows["/log/all"] = _text(rr, rec, "log/all", [(t_, lvl, f"[{name}] {text}") for t_, lvl, name, text in run.log])
    meas = [(e["time_s"], "INFO" if e.get("passed") else "ERROR",
             f"{e['name']} = {e['value']:.4g} {e['unit']}  limits [{_lim(e.get('low'))}, {_lim(e.get('high'))}]  "
             f"{'PASS' if e.get('passed') else 'FAIL'}")
            for e in run.events if e.get("event") == "measurement"]
    rows["/log/measurements"] = _text(rr, rec, "log/measurements", meas)
    rows["/log/faults"] = _text(rr, rec, "log/faults", _event_lines(run.events, "fault", "WARN"))
    rows["/log/stand"] = _text(rr, rec, "log/stand", _event_lines(run.events, "stand", "INFO"))
    rec.flush()
    if out is not None:
        rec.disconnect()
        bp.save(APP_ID, str(Path(out).with_suffix(".rbl")))
    return {"rows": {k: v for k, v in rows.items() if v}, "seconds": time.perf_counter() - t0,
            "truncated": run.truncated, "counts": run.counts}


def _lim(v: float | None) -> str:
    return "-inf" if v is None else f"{v:.4g}"
