"""Electrical power and the battery: what each actuator draws, and what the pack gives back.

Branches (docs/power.md has the derivations and every parameter's source):
- propellers: static thrust and power coefficients, T = C_T rho n^2 D^4, P_shaft = C_P rho
  n^3 D^5, so P_shaft = C_P / C_T^1.5 * T^1.5 / sqrt(rho D^2); electrical = shaft / (motor
  efficiency * ESC efficiency). From the actual (lagged) thrust of each motor.
- wheels: the DC motor, I = tau_motor / k_t with tau_motor the joint torque through the
  gearbox (divided by its efficiency when driving, multiplied when braking); P = I^2 R +
  k_e w_motor I (negative when the motor brakes hard: it regenerates), plus the no-load
  friction k_e |w_motor| I_0 and the driver's quiescent draw.
- servos: idle power plus |tau w| / efficiency.
- avionics: a constant.
Battery: OCV(SOC) per cell, interpolated in the table of the vehicle file, times the cells;
V = OCV - I R for the pack current I that delivers the total power (the root of
R I^2 - OCV I + P = 0); SOC integrates the coulombs. A low pack is felt: propeller thrust
scales with (V / V_ref)^2 (sim_server/actuators.py), as rotor speed follows the ESC's duty
times the pack voltage.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .vehicle import VehicleParams


@dataclass
class PowerSample:
    """One control period's draw, W, and the pack's state."""
    time_s: float = 0.0
    propeller_w: tuple[float, float] = (0.0, 0.0)
    wheel_w: tuple[float, float] = (0.0, 0.0)
    servo_w: tuple[float, float] = (0.0, 0.0)
    avionics_w: float = 0.0
    total_w: float = 0.0
    voltage_v: float = 0.0
    current_a: float = 0.0
    soc: float = 1.0
    consumed_mah: float = 0.0
    energy_wh: float = 0.0


POWER_LAYOUT = [("time_s", 1), ("propeller_w", 2), ("wheel_w", 2), ("servo_w", 2), ("avionics_w", 1),
                ("total_w", 1), ("voltage_v", 1), ("current_a", 1), ("soc", 1), ("consumed_mah", 1),
                ("energy_wh", 1)]


@dataclass
class Battery:
    """A LiPo pack: open-circuit voltage over SOC, internal resistance, coulomb counting."""
    cells: int
    capacity_ah: float
    resistance_ohm: float
    ocv_soc: np.ndarray
    ocv_cell_v: np.ndarray
    soc: float = 1.0
    consumed_ah: float = 0.0
    energy_wh: float = 0.0
    current_a: float = 0.0
    voltage_v: float = 0.0

    def __post_init__(self) -> None:
        self.voltage_v = self.ocv_v()

    def ocv_v(self) -> float:
        return self.cells * float(np.interp(self.soc, self.ocv_soc, self.ocv_cell_v))

    def draw(self, power_w: float, dt_s: float) -> None:
        """Deliver power_w for dt_s: the current, the sagged voltage, the charge used."""
        ocv, r = self.ocv_v(), self.resistance_ohm
        disc = ocv * ocv - 4.0 * r * power_w
        if disc < 0.0:  # more than the pack can give (P > OCV^2 / 4R): it delivers its maximum
            disc = 0.0
        i = (ocv - math.sqrt(disc)) / (2.0 * r)
        self.current_a = i
        self.voltage_v = ocv - i * r
        self.consumed_ah += i * dt_s / 3600.0
        self.energy_wh += self.voltage_v * i * dt_s / 3600.0
        self.soc = min(1.0, max(0.0, self.soc - i * dt_s / 3600.0 / self.capacity_ah))


class PowerModel:
    """The branches' electrical power each control period, and the battery that supplies them."""

    def __init__(self, params: VehicleParams) -> None:
        p, b = params.power, params.battery
        self.params = params
        d = params.propeller.diameter_m
        # P_shaft = k T^1.5 with k = C_P / (C_T^1.5 sqrt(rho) D)
        self._k_prop = p.power_coefficient / (p.thrust_coefficient ** 1.5 * math.sqrt(p.air_density_kg_m3) * d)
        self._eta_prop = p.motor_efficiency * p.esc_efficiency
        wm = params.wheel_motor
        self._gear, self._kt, self._ke, self._r = wm.gear_ratio, wm.kt_nm_per_a, wm.ke_v_s_per_rad, wm.resistance_ohm
        self._eta_gear = p.wheel_gearbox_efficiency
        self.battery = Battery(b.cells, b.capacity_mah / 1000.0, b.internal_resistance_ohm, np.array(b.ocv_soc),
                               np.array(b.ocv_cell_v), soc=b.soc_initial)
        self.reset()

    def reset(self) -> None:
        b = self.params.battery
        self.battery.soc, self.battery.consumed_ah, self.battery.energy_wh = b.soc_initial, 0.0, 0.0
        self.battery.current_a, self.battery.voltage_v = 0.0, self.battery.ocv_v()
        self.sample = PowerSample(voltage_v=self.battery.voltage_v, soc=self.battery.soc)

    @property
    def voltage_v(self) -> float:
        return self.battery.voltage_v

    def propeller_w(self, thrust_n: float) -> float:
        """Electrical power of one propeller branch at this static thrust."""
        return self._k_prop * max(0.0, thrust_n) ** 1.5 / self._eta_prop

    def wheel_w(self, joint_torque_nm: float, joint_speed_rad_s: float) -> float:
        """Electrical power of one wheel motor (negative: braking, returned to the pack)."""
        w_motor = joint_speed_rad_s * self._gear
        driving = joint_torque_nm * joint_speed_rad_s >= 0.0
        tau_motor = joint_torque_nm / self._gear / (self._eta_gear if driving else 1.0 / self._eta_gear)
        i = tau_motor / self._kt
        p = self.params.power
        # the no-load current is friction the motor always overcomes: k_e |w| I_0, plus the driver's own draw
        return i * i * self._r + self._ke * w_motor * i + self._ke * abs(w_motor) * p.wheel_no_load_current_a \
            + p.wheel_driver_idle_w

    def servo_w(self, torque_nm: float, speed_rad_s: float) -> float:
        p = self.params.power
        return p.servo_idle_w + abs(torque_nm * speed_rad_s) / p.servo_efficiency

    def step(self, time_s: float, thrust_n: tuple[float, float], wheel_torque_nm: tuple[float, float],
             wheel_speed_rad_s: tuple[float, float], servo_torque_nm: tuple[float, float],
             servo_speed_rad_s: tuple[float, float], dt_s: float) -> PowerSample:
        prop = (self.propeller_w(thrust_n[0]), self.propeller_w(thrust_n[1]))
        wheel = (self.wheel_w(wheel_torque_nm[0], wheel_speed_rad_s[0]),
                 self.wheel_w(wheel_torque_nm[1], wheel_speed_rad_s[1]))
        servo = (self.servo_w(servo_torque_nm[0], servo_speed_rad_s[0]),
                 self.servo_w(servo_torque_nm[1], servo_speed_rad_s[1]))
        avionics = self.params.power.avionics_w
        total = sum(prop) + sum(wheel) + sum(servo) + avionics
        b = self.battery
        b.draw(total, dt_s)
        self.sample = PowerSample(time_s, prop, wheel, servo, avionics, total, b.voltage_v, b.current_a, b.soc,
                                  b.consumed_ah * 1000.0, b.energy_wh)
        return self.sample

    def usable_energy_wh(self) -> float:
        """A full pack's energy down to the critical voltage, at rest (the OCV table integrated)."""
        b = self.params.battery
        soc = np.linspace(0.0, 1.0, 1001)
        ocv = b.cells * np.interp(soc, b.ocv_soc, b.ocv_cell_v)
        usable = ocv >= b.voltage_critical_v
        return float(np.trapezoid(np.where(usable, ocv, 0.0), soc) * b.capacity_mah / 1000.0)

    def hover_estimate_w(self) -> float:
        """Electrical power to hover the vehicle's mass (both propellers, the rest idle)."""
        t = self.params.vehicle.mass_total_kg * 9.80665 / 2.0
        p = self.params.power
        return 2 * self.propeller_w(t) + 2 * p.servo_idle_w + 2 * p.wheel_driver_idle_w + p.avionics_w
