"""DoubleBee mode controllers, as in the paper's section III. One class per mode.

All quantities in the paper's frame and signs (docs/frames.md): pitch theta positive with the
top leaning forward, wheel torque positive rolling the robot forward.
"""
from __future__ import annotations

from dataclasses import dataclass

from .params import ParamStore


@dataclass
class VehicleState:
    """What the FC believes, from its own estimator and sensors."""
    time_s: float
    pitch_rad: float
    pitch_rate_rad_s: float
    steer_rate_rad_s: float       # yaw rate about world up
    speed_m_s: float              # forward speed from wheel odometry


@dataclass
class PilotInput:
    speed_m_s: float = 0.0        # v_d
    steer_rate_rad_s: float = 0.0  # omega_gamma_d


@dataclass
class Outputs:
    thrust: tuple[float, float] = (0.0, 0.0)         # throttle 0..1
    tilt_rad: tuple[float, float] = (0.0, 0.0)
    wheel_torque_nm: tuple[float, float] = (0.0, 0.0)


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

    def update(self, s: VehicleState, pilot: PilotInput, dt_s: float, speed_accel_m_s2: float) -> Outputs:
        p = self.p
        kv = p["GND_KV"]
        theta_e = kv * (pilot.speed_m_s - s.speed_m_s) - s.pitch_rad
        # d(theta_e)/dt from the gyro and the filtered speed derivative, not a noisy difference
        theta_e_rate = -kv * speed_accel_m_s2 - s.pitch_rate_rad_s
        i_max = p["GND_I_MAX"]
        self.integral = max(-i_max, min(i_max, self.integral + theta_e * dt_s))
        base = p["GND_KP"] * theta_e + p["GND_KI"] * self.integral + p["GND_KD"] * theta_e_rate
        steer = p["GND_KS"] * (pilot.steer_rate_rad_s - s.steer_rate_rad_s)
        return Outputs(wheel_torque_nm=(base - steer, base + steer))
