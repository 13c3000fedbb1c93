"""The physics layer: MuJoCo model and data of one DoubleBee, with named getters.

Physics knows nothing of flight controllers, links or plans (dm_control's Physics/Task
split). Frames: world NWU (x north, y west, z up), body FLU; see docs/frames.md.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass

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


# Flat layouts of the recorded records, in field order (hil.recorder packs and unpacks these)
GROUND_TRUTH_LAYOUT = _layout(GroundTruth)
ACTUATORS_LAYOUT = [("time_s", 1), *_layout(ActuatorCommand), ("controls", 6)]


def ground_truth_from_vector(v: typing.Sequence[float]) -> GroundTruth:
    out, i = {}, 0
    for name, n in GROUND_TRUTH_LAYOUT:
        out[name] = v[i] if n == 1 else tuple(v[i:i + n])
        i += n
    return GroundTruth(**out)


def pitch_from_rotation(r: np.ndarray | list) -> float:
    """Pitch of the body z-axis from vertical about the axle, in the paper's sign.

    Uses the world up-vector expressed in the body, so it is defined through +-90 deg
    (lying flat), where Euler angles are singular.
    """
    return math.atan2(-float(r[2][0]), float(r[2][2]))


class DoubleBeePhysics:
    """One MuJoCo DoubleBee. Step it with apply() + step(); read it with the getters."""

    def __init__(self, params: VehicleParams) -> None:
        self.params = params
        self.model = mujoco.MjModel.from_xml_string(mjcf.build_mjcf(params))
        self.data = mujoco.MjData(self.model)
        m = self.model
        act = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
        jnt = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
        self._act_thrust = [act(n) for n in mjcf.THRUSTS]
        self._act_tilt = [act(n) for n in mjcf.TILTS]
        self._act_wheel = [act(n) for n in mjcf.WHEELS]
        self._qadr_wheel = [int(m.jnt_qposadr[jnt(n)]) for n in mjcf.WHEELS]
        self._dadr_wheel = [int(m.jnt_dofadr[jnt(n)]) for n in mjcf.WHEELS]
        self._qadr_tilt = [int(m.jnt_qposadr[jnt(n)]) for n in mjcf.TILTS]
        self._dadr_tilt = [int(m.jnt_dofadr[jnt(n)]) for n in mjcf.TILTS]
        self.chassis_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, mjcf.CHASSIS)
        self._hand_mocap = m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, mjcf.HAND)]
        self._weld = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, mjcf.HAND)
        self._actadr_thrust = [int(m.actuator_actadr[i]) for i in self._act_thrust]
        self.substeps = params.physics.substeps
        self.control_period_s = self.substeps * m.opt.timestep
        self._tilt_setpoint = [0.0, 0.0]
        self._tilt_slew_rad = params.servo.rate_max_rad_s * self.control_period_s
        self.reset()

    # --- state set-up (used by tasks and plans) -------------------------------------------
    def reset(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self._tilt_setpoint = [0.0, 0.0]
        mujoco.mj_forward(self.model, self.data)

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

    @property
    def held(self) -> bool:
        return bool(self.data.eq_active[self._weld])

    # --- stepping -------------------------------------------------------------------------
    def apply(self, cmd: ActuatorCommand) -> None:
        """Set the actuator set-points for the next control period."""
        ctrl = self.data.ctrl
        for i in range(2):
            ctrl[self._act_thrust[i]] = cmd.thrust_n[i]
            ctrl[self._act_wheel[i]] = cmd.wheel_voltage_v[i]
            # servo rate limit, applied to the set-point once per control period
            sp = self._tilt_setpoint[i]
            sp += max(-self._tilt_slew_rad, min(self._tilt_slew_rad, cmd.tilt_rad[i] - sp))
            self._tilt_setpoint[i] = sp
            ctrl[self._act_tilt[i]] = sp

    def step(self) -> None:
        """Advance one control period (an exact number of physics steps)."""
        mujoco.mj_step(self.model, self.data, nstep=self.substeps)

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
        q = self.data.qpos
        return float(q[self._qadr_wheel[0]]), float(q[self._qadr_wheel[1]])

    def ground_truth_vector(self) -> list[float]:
        """The ground truth as flat floats in GROUND_TRUTH_LAYOUT order (cheap to record)."""
        d = self.data
        q, v = d.qpos.tolist(), d.qvel.tolist()  # one conversion, then plain floats
        act, force = d.act.tolist(), d.actuator_force.tolist()
        r = d.xmat[self.chassis_id].tolist()
        gear = self.params.wheel_motor.gear_ratio
        qw, dw, qt, at, aw = self._qadr_wheel, self._dadr_wheel, self._qadr_tilt, self._actadr_thrust, self._act_wheel
        return [float(d.time), *q[0:7], *v[0:6], math.atan2(-r[6], r[8]),
                q[qw[0]], q[qw[1]], v[dw[0]], v[dw[1]], q[qt[0]], q[qt[1]],
                act[at[0]], act[at[1]], force[aw[0]] * gear, force[aw[1]] * gear]

    @property
    def tilt_setpoint_rad(self) -> tuple[float, float]:
        """The servos' rate-limited set-points as applied last period."""
        return (self._tilt_setpoint[0], self._tilt_setpoint[1])

    def power_inputs(self) -> tuple[tuple[float, float], ...]:
        """What the power model needs of this instant: thrust (N, actual), wheel joint torque
        (N m) and speed (rad/s, relative to the chassis), servo torque (N m) and speed (rad/s)."""
        d = self.data
        act, force, v = d.act, d.actuator_force, d.qvel
        gear = self.params.wheel_motor.gear_ratio
        at, aw, ats = self._actadr_thrust, self._act_wheel, self._act_tilt
        dw, dt = self._dadr_wheel, self._dadr_tilt
        return ((float(act[at[0]]), float(act[at[1]])),
                (float(force[aw[0]]) * gear, float(force[aw[1]]) * gear),
                (float(v[dw[0]]), float(v[dw[1]])),
                (float(force[ats[0]]), float(force[ats[1]])),
                (float(v[dt[0]]), float(v[dt[1]])))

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

    def ground_truth(self) -> GroundTruth:
        return ground_truth_from_vector(self.ground_truth_vector())
