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

The arithmetic of each period is native (native/src/plant.rs, `hil_core.PowerModel` and
`hil_core.Battery`, stepped by sim_server/plant.py); this module builds them from the vehicle
file and keeps the figures derived from the file alone.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import hil_core

from .vehicle import VehicleParams

Battery = hil_core.Battery   # Battery(cells, capacity_ah, resistance_ohm, ocv_soc, ocv_cell_v, soc=1.0)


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


def power_model(params: VehicleParams) -> hil_core.PowerModel:
    """The branches' power model of this vehicle file."""
    p, wm = params.power, params.wheel_motor
    # P_shaft = k T^1.5 with k = C_P / (C_T^1.5 sqrt(rho) D)
    k_prop = p.power_coefficient / (p.thrust_coefficient ** 1.5 * math.sqrt(p.air_density_kg_m3) * params.propeller.diameter_m)
    return hil_core.PowerModel({
        "k_prop": k_prop, "eta_prop": p.motor_efficiency * p.esc_efficiency, "gear_ratio": wm.gear_ratio,
        "kt_nm_per_a": wm.kt_nm_per_a, "ke_v_s_per_rad": wm.ke_v_s_per_rad, "resistance_ohm": wm.resistance_ohm,
        "gearbox_efficiency": p.wheel_gearbox_efficiency, "no_load_current_a": p.wheel_no_load_current_a,
        "driver_idle_w": p.wheel_driver_idle_w, "servo_idle_w": p.servo_idle_w, "servo_efficiency": p.servo_efficiency,
        "avionics_w": p.avionics_w})


def battery(params: VehicleParams) -> hil_core.Battery:
    """This vehicle file's pack, at its initial SOC."""
    b = params.battery
    return hil_core.Battery(b.cells, b.capacity_mah / 1000.0, b.internal_resistance_ohm, list(b.ocv_soc),
                            list(b.ocv_cell_v), b.soc_initial)


def usable_energy_wh(params: VehicleParams) -> float:
    """A full pack's energy down to the critical voltage, at rest (the OCV table integrated)."""
    b = params.battery
    soc = np.linspace(0.0, 1.0, 1001)
    ocv = b.cells * np.interp(soc, b.ocv_soc, b.ocv_cell_v)
    usable = ocv >= b.voltage_critical_v
    return float(np.trapezoid(np.where(usable, ocv, 0.0), soc) * b.capacity_mah / 1000.0)


def hover_estimate_w(params: VehicleParams) -> float:
    """Electrical power to hover the vehicle's mass (both propellers, the rest idle)."""
    t = params.vehicle.mass_total_kg * 9.80665 / 2.0
    p = params.power
    return 2 * power_model(params).propeller_w(t) + 2 * p.servo_idle_w + 2 * p.wheel_driver_idle_w + p.avionics_w
