"""A run as Rerun entities: the one definition that `hil view` (a whole run.mcap) and the live
view (batches while the run flies) both send through, and the blueprint that lays them out.

A batch is a RunData: columns per channel, log lines and events. Everything goes in as columns
(`send_columns`), one call per entity: Rerun takes ~9k single `log` calls a second, far too few
for a 400 Hz run. The robot is drawn from the vehicle's MJCF geoms, per body, and posed from
the ground truth: the chassis in the world, the pods and wheels on their hinges. Timeline
`sim_time` is sim time. The entities:
- /world/robot/...         3-D robot (the view's grid is the floor, z = 0)
- /attitude/{theta,roll,yaw}_deg/{truth,fc,setpoint}, /attitude/axle_tilt_deg/truth (roll that stays
  defined near pitch +-90 deg, where Euler roll and yaw jump)
- /actuators/{thrust_n,tilt_deg}/{left,right}, /wheels/{torque_nm,speed_rad_s}/{left,right}
- /position/altitude_m, /pilot/sticks/{roll,pitch,throttle,yaw}
- /power/{total_w,propellers_w,wheels_w}, /battery/{voltage_v,soc_pct}
- /can/{bus_load_pct,frames_rx_per_s,frames_tx_per_s} (the bench's CAN bus, a second at a time)
- /fc/mode (scalar) and /log/modes (one line per mode change), /log/all (every log line),
  /log/measurements (the plan's measurements with their limits), /log/faults (injected faults),
  /log/stand (the take-off stand holding, letting go, catching)
"""
from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import Any

import numpy as np

from hil.record.runfile import RunData, axle_tilt_deg, roll_yaw_deg

APP_ID = "doublebee_hil"
TIMELINE = "sim_time"
CAN_SERIES = ("bus_load_pct", "frames_rx_per_s", "frames_tx_per_s")


def recording_id(mcap_path: Path | str) -> str:
    """The Rerun recording of a run: its live view and a later `hil view` of its MCAP are one."""
    return hashlib.sha256(str(Path(mcap_path).resolve()).encode()).hexdigest()[:32]


def _quat_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    return np.column_stack([q_wxyz[:, 1], q_wxyz[:, 2], q_wxyz[:, 3], q_wxyz[:, 0]])


def _about_y_xyzw(angle: np.ndarray) -> np.ndarray:
    z = np.zeros_like(angle)
    return np.column_stack([z, np.sin(angle / 2), z, np.cos(angle / 2)])


def _lim(v: float | None) -> str:
    return "-inf" if v is None else f"{v:.4g}"


def _event_lines(events: list[dict], kind: str, level: str) -> list[tuple[float, str, str]]:
    """Events of one kind as log lines: `kind key=value ...`."""
    return [(e["time_s"], level, kind + " " + " ".join(f"{k}={v}" for k, v in e.items() if k not in ("time_s", "event")))
            for e in events if e.get("event") == kind]


class Scene:
    """Sends batches of a run to one Rerun recording stream; counts the rows per entity."""

    def __init__(self, rr: Any, rec: Any, geoms: list[dict], frames: dict[str, tuple[float, float, float]],
                 mode_names: dict[int, str]) -> None:
        self.rr, self.rec = rr, rec
        self.geoms, self.frames, self.mode_names = geoms, frames, mode_names
        self.rows: dict[str, int] = {}
        self._last_mode: float | None = None   # /log/modes is one line per change, across batches

    def static(self) -> None:
        """The blueprint, the robot's geoms (static, on their bodies) and the world's axes."""
        rr, rec = self.rr, self.rec
        rec.send_blueprint(blueprint())
        for g in self.geoms:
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

    def send(self, run: RunData) -> None:
        """A whole batch: the pose, the time series and the log lines."""
        self.pose(run.columns.get("ground_truth", {}))
        self.series(run)
        self.text(run)

    def pose(self, gt: dict[str, np.ndarray]) -> None:
        """The chassis in the world, each pod and wheel on its hinge."""
        t = gt.get("time_s", np.empty(0))
        if not len(t):
            return
        rr = self.rr
        self._columns("world/robot", t, rr.Transform3D.columns(translation=gt["position_m"],
                                                                 quaternion=_quat_xyzw(gt["quat_wxyz"])))
        for i, side in enumerate(("left", "right")):
            for body, angle in ((f"tilt_{side}", gt["tilt_rad"][:, i]), (f"wheel_{side}", gt["wheel_angle_rad"][:, i])):
                origin = np.tile(self.frames[body], (len(t), 1))
                self._columns(f"world/robot/{body}", t,
                              rr.Transform3D.columns(translation=origin, quaternion=_about_y_xyzw(angle)))

    def series(self, run: RunData) -> None:
        """Every scalar: truth, the FC's estimate and set-points, power, sticks, the CAN bus."""
        for path, (t, v) in self._series_of(run).items():
            if len(t):
                self._columns(path, t, self.rr.Scalars.columns(scalars=np.asarray(v, dtype=float)))

    def _series_of(self, run: RunData) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        gt = run.columns.get("ground_truth", {})
        if len(gt.get("time_s", ())):
            t = gt["time_s"]
            roll, yaw = roll_yaw_deg(gt["quat_wxyz"])
            # Euler roll and yaw jump near pitch +-90 deg (lying down): the axle's tilt stays defined there
            for path, v in (("attitude/theta_deg/truth", np.degrees(gt["pitch_rad"])), ("attitude/roll_deg/truth", roll),
                            ("attitude/yaw_deg/truth", yaw), ("attitude/axle_tilt_deg/truth", axle_tilt_deg(gt["quat_wxyz"])),
                            ("position/altitude_m", gt["position_m"][:, 2])):
                out[path] = (t, v)
            for i, side in enumerate(("left", "right")):
                out[f"actuators/thrust_n/{side}"] = (t, gt["thrust_n"][:, i])
                out[f"actuators/tilt_deg/{side}"] = (t, np.degrees(gt["tilt_rad"][:, i]))
                out[f"wheels/torque_nm/{side}"] = (t, gt["wheel_torque_nm"][:, i])
                out[f"wheels/speed_rad_s/{side}"] = (t, gt["wheel_speed_rad_s"][:, i])
        fc = run.columns.get("fc_state", {})
        if len(fc.get("time_s", ())):
            tf = fc["time_s"]
            out["attitude/theta_deg/fc"] = (tf, np.degrees(fc["theta_rad"]))
            out["attitude/roll_deg/fc"] = (tf, np.degrees(fc["roll_rad"]))
            # the FC reports aviation yaw (about down); the truth above is about up
            out["attitude/yaw_deg/fc"] = (tf, -np.degrees(fc["yaw_rad"]))
            out["fc/mode"] = (tf, fc["mode"])
        sp = run.columns.get("setpoints", {})
        if len(sp.get("time_s", ())):
            out["attitude/theta_deg/setpoint"] = (sp["time_s"], np.degrees(sp["theta_rad"]))
            out["attitude/roll_deg/setpoint"] = (sp["time_s"], np.degrees(sp["roll_rad"]))
        pw = run.columns.get("power", {})
        if len(pw.get("time_s", ())):
            tp = pw["time_s"]
            for path, v in (("power/total_w", pw["total_w"]), ("power/propellers_w", pw["propeller_w"].sum(axis=1)),
                            ("power/wheels_w", pw["wheel_w"].sum(axis=1)), ("battery/voltage_v", pw["voltage_v"]),
                            ("battery/soc_pct", 100 * pw["soc"])):
                out[path] = (tp, v)
        st = run.columns.get("sticks", {})
        if len(st.get("time_s", ())):
            for k in ("roll", "pitch", "throttle", "yaw"):
                out[f"pilot/sticks/{k}"] = (st["time_s"], st[k])
        can = run.columns.get("can_stats", {})
        if len(can.get("time_s", ())):
            for k in CAN_SERIES:
                out[f"can/{k}"] = (can["time_s"], can[k])
        return out

    def text(self, run: RunData) -> None:
        """The log lines: every line, mode changes, measurements, faults, the stand."""
        fc = run.columns.get("fc_state", {})
        changes = []
        for ti, m in zip(fc.get("time_s", ()), fc.get("mode", ())):
            if not math.isnan(m) and m != self._last_mode:
                changes.append((float(ti), "INFO", f"mode {self.mode_names.get(int(m), str(int(m)))}"))
                self._last_mode = m
        self._text("log/modes", changes)
        self._text("log/all", [(t_, lvl, f"[{name}] {text}") for t_, lvl, name, text in run.log])
        meas = [(e["time_s"], "INFO" if e.get("passed") else "ERROR",
                 f"{e['name']} = {e['value']:.4g} {e['unit']}  limits [{_lim(e.get('low'))}, {_lim(e.get('high'))}]  "
                 f"{'PASS' if e.get('passed') else 'FAIL'}")
                for e in run.events if e.get("event") == "measurement"]
        self._text("log/measurements", meas)
        self._text("log/faults", _event_lines(run.events, "fault", "WARN"))
        self._text("log/stand", _event_lines(run.events, "stand", "INFO"))

    def _columns(self, path: str, t: np.ndarray, columns: Any) -> None:
        self.rec.send_columns(path, indexes=[self.rr.TimeColumn(TIMELINE, duration=t)], columns=columns)
        self.rows["/" + path] = self.rows.get("/" + path, 0) + len(t)

    def _text(self, path: str, rows: list[tuple[float, str, str]]) -> None:
        if rows:
            rows = sorted(rows, key=lambda r: r[0])
            self._columns(path, np.array([r[0] for r in rows]),
                          self.rr.TextLog.columns(text=[r[2] for r in rows], level=[r[1] for r in rows]))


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
                rrb.TimeSeriesView(origin="/can", name="CAN bus: load (%), frames/s"),
                rrb.TimeSeriesView(origin="/pilot", name="Sticks")),
            column_shares=[2, 3]),
        collapse_panels=True)
