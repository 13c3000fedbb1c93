"""DoubleBee mode controllers, as in the paper's section III. One class per mode.

All quantities in the paper's frame and signs (docs/frames.md): pitch theta positive with the
top leaning forward, wheel torque positive rolling the robot forward.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .params import ParamStore


@dataclass
class VehicleState:
    """What the FC believes, from its own estimator and sensors (paper frame, body FLU)."""
    time_s: float
    pitch_rad: float
    pitch_rate_rad_s: float
    steer_rate_rad_s: float       # yaw rate about world up
    speed_m_s: float              # forward speed from wheel odometry
    rot: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)  # body FLU -> world NWU, row major
    rates_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)           # body FLU


@dataclass
class PilotInput:
    """Sticks, already mapped to set-points by the FC for its current mode."""
    throttle: float = 0.0          # T_in, 0..1
    roll_rad: float = 0.0          # aerial attitude set-points
    pitch_rad: float = 0.0
    yaw_rate_rad_s: float = 0.0
    speed_m_s: float = 0.0         # v_d
    steer_rate_rad_s: float = 0.0  # omega_gamma_d
    pitch_setpoint_rad: float = 0.0  # theta_d of decoupled mode


@dataclass
class Outputs:
    thrust: tuple[float, float] = (0.0, 0.0)         # throttle 0..1
    tilt_rad: tuple[float, float] = (0.0, 0.0)
    wheel_torque_nm: tuple[float, float] = (0.0, 0.0)


def clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def lowpass_alpha(cutoff_hz: float, dt_s: float) -> float:
    """The step of a first-order low-pass at cutoff_hz sampled every dt_s; 1 (no filter) at 0 Hz."""
    return 1.0 if cutoff_hz <= 0 else 1.0 - math.exp(-2 * math.pi * cutoff_hz * dt_s)


class Pid:
    """P + clamped I + D on the error, with the derivative given by the caller when it has a
    better one (a gyro) than a difference. Hand-written: three lines, no library does less."""

    def __init__(self, kp: float, ki: float, kd: float, i_max: float) -> None:
        self.kp, self.ki, self.kd, self.i_max = kp, ki, kd, i_max
        self.integral = 0.0
        self._prev: float | None = None

    def reset(self) -> None:
        self.integral = 0.0
        self._prev = None

    def update(self, error: float, dt_s: float, error_rate: float | None = None) -> float:
        if error_rate is None:
            error_rate = 0.0 if self._prev is None else (error - self._prev) / dt_s
        self._prev = error
        self.integral = clamp(self.integral + error * dt_s, -self.i_max, self.i_max)
        return self.kp * error + self.ki * self.integral + self.kd * error_rate


def bicopter_mix(tau: tuple[float, float, float], throttle: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Paper eq. (bicopter): T1 = tau_x + T, T2 = -tau_x + T, sigma1 = tau_y - tau_z, sigma2 = tau_y + tau_z."""
    tx, ty, tz = tau
    return (tx + throttle, -tx + throttle), (ty - tz, ty + tz)


def transition_scale(throttle: float, idle: float, hover: float) -> float:
    """C(T_in): 0 at or below idle, 1 at or above hover, linear between.

    The paper prints (T_in - T_idle)/(T_hover - T_in) for the middle case, which is not
    continuous at T_hover; this is the evident intent (docs/paper-notes.md)."""
    if throttle <= idle:
        return 0.0
    if throttle <= hover:
        return (throttle - idle) / (hover - idle)
    return 1.0


def thrust_error_paper(pitch: float, rate: float, rate_d: float, rate_e: float) -> float:
    """The paper's printed sign rule for T_e (section III-D), literally."""
    if (pitch > 0 and rate <= rate_d < 0) or (pitch < 0 and not (rate >= rate_d > 0)):
        return -rate_e
    return rate_e


def thrust_error_physical(pitch: float, rate: float, rate_d: float, rate_e: float) -> float:
    """T_e = -sign(theta) * rate error: more thrust pushes the top towards upright (section II-B).

    With the tilts near -theta the thrust is vertical at the propellers, so its torque about
    the axle is -L T sin(theta): raising T accelerates theta towards 0 from either side."""
    return -rate_e if pitch > 0 else rate_e


THRUST_ERROR_RULES = {0: thrust_error_physical, 1: thrust_error_paper}


class GroundController:
    """Balance-bot cascade (paper eq. for ground mode):

    theta_e = K_v (v_d - v) - theta
    tau_w1,2 = K_p theta_e + K_i int(theta_e) + K_d d(theta_e)/dt -/+ K_gamma (omega_d - gamma_dot)
    """

    def __init__(self, params: ParamStore) -> None:
        self.p = params
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self.pitch_target_rad = 0.0  # the speed loop's pitch set-point, reported as ATTITUDE_TARGET
        self.theta_e_rate = 0.0      # the D term's input, low-passed (GND_D_LPF_HZ)

    def update(self, s: VehicleState, pilot: PilotInput, dt_s: float, speed_accel_m_s2: float) -> Outputs:
        p = self.p
        kv = p.GND_KV
        self.pitch_target_rad = kv * (pilot.speed_m_s - s.speed_m_s)  # the speed loop's pitch set-point
        theta_e = self.pitch_target_rad - s.pitch_rad
        # d(theta_e)/dt from the gyro and the filtered speed derivative, not a noisy difference
        # the D term low-passed, as a firmware's D-term filter: its raw input carries the wheel-contact
        # and gyro noise that made the wheel torque buzz at 20-200 Hz
        raw_rate = -kv * speed_accel_m_s2 - s.pitch_rate_rad_s
        self.theta_e_rate += lowpass_alpha(p.GND_D_LPF_HZ, dt_s) * (raw_rate - self.theta_e_rate)
        i_max = p.GND_I_MAX
        self.integral = max(-i_max, min(i_max, self.integral + theta_e * dt_s))
        base = p.GND_KP * theta_e + p.GND_KI * self.integral + p.GND_KD * self.theta_e_rate
        steer = p.GND_KS * (pilot.steer_rate_rad_s - s.steer_rate_rad_s)
        return Outputs(wheel_torque_nm=(base - steer, base + steer))


class AerialController:
    """SO(3) attitude P, body-rate PID, bicopter mixer (paper section III-A).

    omega_d = -K_R e_R with e_R = 1/2 (R_d^T R - R^T R_d)^vee, R body FLU -> world. The paper
    writes omega_d = K_R e_R; its R maps inertial to body, which flips the sign of e_R.
    """

    def __init__(self, params: ParamStore) -> None:
        self.p = params
        self.rate_pids = [Pid(0, 0, 0, 0) for _ in range(3)]
        self.reset()

    def reset(self, yaw_rad: float = 0.0) -> None:
        self.yaw_d = yaw_rad
        self.sync()
        for pid in self.rate_pids:
            pid.reset()

    def sync(self) -> None:
        """Take the current gains (after a PARAM_SET) without touching the integrators."""
        p = self.p
        gains = ((p.AIR_RLL_P, p.AIR_RLL_I, p.AIR_RLL_D), (p.AIR_PIT_P, p.AIR_PIT_I, p.AIR_PIT_D),
                 (p.AIR_YAW_P, p.AIR_YAW_I, p.AIR_YAW_D))
        for pid, (kp, ki, kd) in zip(self.rate_pids, gains):
            pid.kp, pid.ki, pid.kd = kp, ki, kd
            pid.i_max = p.AIR_I_MAX

    @staticmethod
    def desired_rotation(roll: float, pitch: float, yaw: float) -> list[list[float]]:
        """R_d = Rz(yaw) Ry(pitch) Rx(roll), paper signs, body FLU -> world NWU."""
        cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
        return [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                [-sp, cp * sr, cp * cr]]

    @staticmethod
    def attitude_error(r_d: list[list[float]], r: tuple[float, ...]) -> tuple[float, float, float]:
        """e_R = 1/2 (R_d^T R - R^T R_d)^vee."""
        m = [[sum(r_d[k][i] * r[3 * k + j] for k in range(3)) for j in range(3)] for i in range(3)]  # R_d^T R
        # R^T R_d is the transpose of m
        return (0.5 * (m[2][1] - m[1][2]), 0.5 * (m[0][2] - m[2][0]), 0.5 * (m[1][0] - m[0][1]))

    def update(self, s: VehicleState, pilot: PilotInput, dt_s: float) -> Outputs:
        p = self.p
        self.yaw_d += pilot.yaw_rate_rad_s * dt_s
        r_d = self.desired_rotation(pilot.roll_rad, pilot.pitch_rad, self.yaw_d)
        e = self.attitude_error(r_d, s.rot)
        gains = (p.AIR_ANG_RLL, p.AIR_ANG_PIT, p.AIR_ANG_YAW)
        tau = tuple(pid.update(-k * ei - w, dt_s) for pid, k, ei, w in zip(self.rate_pids, gains, e, s.rates_rad_s))
        thrust, tilt = bicopter_mix(tau, pilot.throttle)  # type: ignore[arg-type]
        return Outputs(thrust=thrust, tilt_rad=tilt)


class TransitionController:
    """Aerial-ground transition (paper section III-C): sigma = C sigma^a, tau_w = (1 - C) tau^b."""

    def __init__(self, params: ParamStore, aerial: AerialController, ground: GroundController) -> None:
        self.p, self.aerial, self.ground = params, aerial, ground
        self.scale = 0.0

    def update(self, s: VehicleState, pilot: PilotInput, dt_s: float, speed_accel_m_s2: float) -> Outputs:
        c = transition_scale(pilot.throttle, self.p.TRANS_T_IDLE, self.p.TRANS_T_HOVER)
        self.scale = c
        a = self.aerial.update(s, pilot, dt_s)
        g = self.ground.update(s, pilot, dt_s, speed_accel_m_s2)
        return Outputs(thrust=a.thrust, tilt_rad=(c * a.tilt_rad[0], c * a.tilt_rad[1]),
                       wheel_torque_nm=((1 - c) * g.wheel_torque_nm[0], (1 - c) * g.wheel_torque_nm[1]))


class DecoupledController:
    """Pitch by thrust and tilt, translation by the wheels (paper section III-D).

    theta_dot_d = K_p (theta_d - theta);  e = theta_dot_d - theta_dot
    T1 = T2 = T_hold + PID_T(T_e),  T_e from the sign rule DEC_TE_RULE
    sigma1 = sigma2 = -theta + PID_sigma(e)
    tau_w1,2 = K_v v_d -/+ K_s omega_d   (open loop)
    """

    def __init__(self, params: ParamStore) -> None:
        self.p = params
        self.thrust_pid = Pid(0, 0, 0, 0)
        self.tilt_pid = Pid(0, 0, 0, 0)
        self.reset()

    def reset(self) -> None:
        self.sync()
        self.thrust_pid.reset()
        self.tilt_pid.reset()

    def sync(self) -> None:
        """Take the current gains (after a PARAM_SET) without touching the integrators."""
        p = self.p
        gains = ((p.DEC_T_P, p.DEC_T_I, p.DEC_T_D), (p.DEC_S_P, p.DEC_S_I, p.DEC_S_D))
        for pid, (kp, ki, kd) in zip((self.thrust_pid, self.tilt_pid), gains):
            pid.kp, pid.ki, pid.kd = kp, ki, kd
            pid.i_max = p.DEC_I_MAX

    def update(self, s: VehicleState, pilot: PilotInput, dt_s: float) -> Outputs:
        p = self.p
        rate_d = p.DEC_KP * (pilot.pitch_setpoint_rad - s.pitch_rad)
        rate_e = rate_d - s.pitch_rate_rad_s
        rule = THRUST_ERROR_RULES[int(p.DEC_TE_RULE)]
        t_e = rule(s.pitch_rad, s.pitch_rate_rad_s, rate_d, rate_e)
        fwd, steer = p.DEC_KV * pilot.speed_m_s, p.DEC_KS * pilot.steer_rate_rad_s
        # the wheels' torque reacts on the chassis; the thrust that cancels it, fed forward, so the
        # integrator need not carry it (and unwind through an overshoot when the wheels stop)
        ff = -p.DEC_T_WFF * 2.0 * fwd / max(abs(math.sin(s.pitch_rad)), 0.2)
        thrust = clamp(p.DEC_T_HOLD + ff + self.thrust_pid.update(t_e, dt_s), 0.0, 1.0)
        tilt = -s.pitch_rad + self.tilt_pid.update(rate_e, dt_s)
        return Outputs(thrust=(thrust, thrust), tilt_rad=(tilt, tilt), wheel_torque_nm=(fwd - steer, fwd + steer))
