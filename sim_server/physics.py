"""The physics layer: MuJoCo model and data of one DoubleBee, with named getters.

Physics knows nothing of flight controllers, links or plans (dm_control's Physics/Task
split). It is stepped, with the actuators, power and sensors, by sim_server/plant.py (natively).
Frames: world NWU (x north, y west, z up), body FLU; see docs/frames.md.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from . import mjcf
from .vehicle import VehicleParams


@dataclass
class ActuatorCommand:
    """Physical set-points the sim applies: thrust in N, tilt in rad, wheel motor voltage in V."""
    thrust_n: tuple[float, float] = (0.0, 0.0)
    tilt_rad: tuple[float, float] = (0.0, 0.0)
    wheel_voltage_v: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class GroundTruth:
    """The true state, for recording and for plans. Never sent to the FC."""
    time_s: float
    position_m: tuple[float, float, float]        # world NWU, chassis CG
    quat_wxyz: tuple[float, float, float, float]  # body FLU -> world NWU
    velocity_m_s: tuple[float, float, float]      # world NWU
    rates_rad_s: tuple[float, float, float]       # body FLU
    pitch_rad: float                              # paper sign, see docs/frames.md
    wheel_angle_rad: tuple[float, float]
    wheel_speed_rad_s: tuple[float, float]
    tilt_rad: tuple[float, float]
    thrust_n: tuple[float, float]
    wheel_torque_nm: tuple[float, float]


def _layout(cls: type) -> list[tuple[str, int]]:
    """[(field, number of floats)] of a dataclass of floats and tuples of floats."""
    hints = typing.get_type_hints(cls)
    return [(f.name, len(typing.get_args(hints[f.name])) if typing.get_origin(hints[f.name]) is tuple else 1)
            for f in dataclasses.fields(cls)]


# Flat layouts of the recorded records, in field order (hil.record.recorder packs and unpacks these)
GROUND_TRUTH_LAYOUT = _layout(GroundTruth)
ACTUATORS_LAYOUT = [("time_s", 1), *_layout(ActuatorCommand), ("controls", 6)]


def ground_truth_from_vector(v: typing.Sequence[float]) -> GroundTruth:
    out, i = {}, 0
    for name, n in GROUND_TRUTH_LAYOUT:
        out[name] = v[i] if n == 1 else tuple(v[i:i + n])
        i += n
    return GroundTruth(**out)


def libmujoco_path() -> Path:
    """The C library the mujoco wheel ships, next to the module (the one Python has loaded)."""
    here = Path(mujoco.__file__).parent
    exact = here / f"libmujoco.so.{mujoco.__version__}"
    if exact.exists():
        return exact
    found = sorted(here.glob("libmujoco.so*"))
    if not found:
        raise FileNotFoundError(f"{here}: no libmujoco.so* next to the mujoco module")
    return found[0]


@dataclass(frozen=True)
class Indices:
    """Where each actuator and joint sits in mjData's arrays, (left, right) each."""
    act_thrust: tuple[int, int]     # actuator ids: ctrl, actuator_force
    act_tilt: tuple[int, int]
    act_wheel: tuple[int, int]
    actadr_thrust: tuple[int, int]  # the thrust motors' lag states in act
    qadr_wheel: tuple[int, int]
    dadr_wheel: tuple[int, int]
    qadr_tilt: tuple[int, int]
    dadr_tilt: tuple[int, int]


def pitch_from_rotation(r: np.ndarray | list) -> float:
    """Pitch of the body z-axis from vertical about the axle, in the paper's sign.

    Uses the world up-vector expressed in the body, so it is defined through +-90 deg
    (lying flat), where Euler angles are singular.
    """
    return math.atan2(-float(r[2][0]), float(r[2][2]))


class DoubleBeePhysics:
    """One MuJoCo DoubleBee: set it up, hold it, read it with the getters. sim_server/plant.py
    steps it."""

    def __init__(self, params: VehicleParams) -> None:
        self.params = params
        self.model = mujoco.MjModel.from_xml_string(mjcf.build_mjcf(params))
        self.data = mujoco.MjData(self.model)
        m = self.model
        act = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
        jnt = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
        pair = lambda f: (f(0), f(1))
        thrust = pair(lambda i: act(mjcf.THRUSTS[i]))
        self.indices = Indices(
            act_thrust=thrust, act_tilt=pair(lambda i: act(mjcf.TILTS[i])), act_wheel=pair(lambda i: act(mjcf.WHEELS[i])),
            actadr_thrust=pair(lambda i: int(m.actuator_actadr[thrust[i]])),
            qadr_wheel=pair(lambda i: int(m.jnt_qposadr[jnt(mjcf.WHEELS[i])])),
            dadr_wheel=pair(lambda i: int(m.jnt_dofadr[jnt(mjcf.WHEELS[i])])),
            qadr_tilt=pair(lambda i: int(m.jnt_qposadr[jnt(mjcf.TILTS[i])])),
            dadr_tilt=pair(lambda i: int(m.jnt_dofadr[jnt(mjcf.TILTS[i])])))
        self.chassis_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, mjcf.CHASSIS)
        self._hand_mocap = m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, mjcf.HAND)]
        self._weld = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, mjcf.HAND)
        self.substeps = params.physics.substeps
        self.control_period_s = self.substeps * m.opt.timestep
        self.mujoco_version = mujoco.mj_version()
        self.reset()

    # --- state set-up (used by tasks and plans) -------------------------------------------
    def reset(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)

    def start_clock(self, time_s: float) -> None:
        """Sim time now, before the first step (the bench starts its clock one period in)."""
        self.data.time = time_s

    def place_on_wheels(self, pitch_rad: float) -> None:
        """Put the robot at rest with both wheels touching the floor, pitched about the axle."""
        wh = self.params.wheels
        q = self.data.qpos
        half = pitch_rad / 2
        q[3:7] = (math.cos(half), 0.0, math.sin(half), 0.0)  # rotation about body y
        # axle at (0, 0, axle_z) in the body; put it at height r over the world origin
        q[0] = -wh.axle_z_m * math.sin(pitch_rad)
        q[1] = 0.0
        q[2] = wh.radius_m - wh.axle_z_m * math.cos(pitch_rad)
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def hold(self, enabled: bool) -> None:
        """Hold the chassis where it is (a hand on the robot), or let it go."""
        if enabled:
            self.data.mocap_pos[self._hand_mocap] = self.data.xpos[self.chassis_id]
            self.data.mocap_quat[self._hand_mocap] = self.data.xquat[self.chassis_id]
        self.data.eq_active[self._weld] = 1 if enabled else 0

    def move_hand(self, position_m: tuple[float, float, float], quat_wxyz: tuple[float, float, float, float]) -> None:
        """The hand that holds the chassis goes to this pose (world NWU; the chassis follows
        through the weld, so the IMU feels the motion). Only while held."""
        self.data.mocap_pos[self._hand_mocap] = position_m
        self.data.mocap_quat[self._hand_mocap] = quat_wxyz

    @property
    def hand_pose(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Where the hand is: position (world NWU, m) and orientation (w, x, y, z)."""
        return (tuple(self.data.mocap_pos[self._hand_mocap]), tuple(self.data.mocap_quat[self._hand_mocap]))

    @property
    def held(self) -> bool:
        return bool(self.data.eq_active[self._weld])

    # --- named getters --------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return float(self.data.time)

    def rotation(self) -> np.ndarray:
        """Body FLU -> world NWU rotation matrix."""
        return self.data.xmat[self.chassis_id].reshape(3, 3)

    def pitch_rad(self) -> float:
        return pitch_from_rotation(self.rotation())

    def wheel_angle_rad(self) -> tuple[float, float]:
        q, qw = self.data.qpos, self.indices.qadr_wheel
        return float(q[qw[0]]), float(q[qw[1]])

    def child_frames(self) -> dict[str, tuple[float, float, float]]:
        """Where the tilting pods and the wheels sit on the chassis (body FLU, m): the origins
        of their hinges, which turn about body +y (docs/frames.md)."""
        m = self.model
        out = {}
        for name in (*mjcf.TILTS, *mjcf.WHEELS):
            i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
            out[name] = tuple(float(x) for x in m.body_pos[i])
        return out

    def geoms(self) -> list[dict]:
        """The robot's collision and visual shapes, per body, in that body's frame, for viewers:
        MuJoCo's type name, size (its convention: half sizes, radius + half length), pos, quat."""
        m = self.model
        names = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n): n for n in (mjcf.CHASSIS, *mjcf.TILTS, *mjcf.WHEELS)}
        out = []
        for g in range(m.ngeom):
            body = int(m.geom_bodyid[g])
            if body not in names:
                continue
            out.append({"body": names[body], "name": mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}",
                        "type": mujoco.mjtGeom(int(m.geom_type[g])).name.removeprefix("mjGEOM_").lower(),
                        "size": [float(x) for x in m.geom_size[g]], "pos": [float(x) for x in m.geom_pos[g]],
                        "quat_wxyz": [float(x) for x in m.geom_quat[g]], "rgba": [float(x) for x in m.geom_rgba[g]]})
        return out
