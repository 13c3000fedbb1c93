"""The power and battery model (native, built by sim_server/power.py) against hand-computed
figures, and what the FC and a ground station see of it."""
import math

import pytest

from sim_server.actuators import PlantControls
from sim_server.plant import Plant
from sim_server.power import Battery, hover_estimate_w, power_model
from sim_server.vehicle import DEFAULT_VEHICLE, load_vehicle

P = load_vehicle(DEFAULT_VEHICLE)


def test_hover_power_in_the_momentum_theory_band():
    m = power_model(P)
    thrust = P.vehicle.mass_total_kg * 9.80665 / 2
    # ideal (momentum theory) power of one rotor, and the figure of merit the coefficients imply
    ideal = thrust ** 1.5 / math.sqrt(2 * P.power.air_density_kg_m3 * math.pi * (P.propeller.diameter_m / 2) ** 2)
    shaft = m.propeller_w(thrust) * P.power.motor_efficiency * P.power.esc_efficiency
    assert 0.55 < ideal / shaft < 0.8  # figure of merit of a small propeller
    assert 520 <= hover_estimate_w(P) <= 700


def test_battery_ocv_sag_and_coulombs():
    b = Battery(6, 5.3, 0.025, [0.0, 0.5, 1.0], [3.3, 3.8, 4.2])
    assert b.voltage_v == pytest.approx(25.2)
    b.draw(500.0, 1.0)
    i = (25.2 - math.sqrt(25.2 ** 2 - 4 * 0.025 * 500.0)) / (2 * 0.025)
    assert b.current_a == pytest.approx(i) and b.voltage_v == pytest.approx(25.2 - 0.025 * i)
    assert b.voltage_v * b.current_a == pytest.approx(500.0)
    assert b.consumed_ah == pytest.approx(i / 3600) and b.soc == pytest.approx(1 - i / 3600 / 5.3)
    for _ in range(420):  # 7 min more at 500 W: about half of a ~115 Wh pack
        b.draw(500.0, 1.0)
    assert 0.35 < b.soc < 0.65 and b.voltage_v < 24.0
    assert b.energy_wh == pytest.approx(421 * 500 / 3600, rel=1e-6)
    huge = Battery(6, 5.3, 0.025, [0.0, 1.0], [3.3, 4.2])
    huge.draw(1e6, 0.01)  # beyond OCV^2/4R: the pack gives its maximum, half its OCV
    assert huge.voltage_v == pytest.approx(12.6)


def test_wheel_motor_branch():
    m = power_model(P)
    wm, eta = P.wheel_motor, P.power.wheel_gearbox_efficiency
    tau = 0.5
    i = tau / wm.gear_ratio / eta / wm.kt_nm_per_a
    idle, i0 = P.power.wheel_driver_idle_w, P.power.wheel_no_load_current_a
    assert m.wheel_w(tau, 0.0) == pytest.approx(i * i * wm.resistance_ohm + idle)  # stalled: I^2 R (and the driver)
    w = 40.0  # near the motor's no-load speed at 12 V
    emf = wm.ke_v_s_per_rad * w * wm.gear_ratio
    assert m.wheel_w(tau, w) == pytest.approx(i * i * wm.resistance_ohm + emf * i + emf * i0 + idle)
    i_brake = -tau / wm.gear_ratio * eta / wm.kt_nm_per_a
    assert m.wheel_w(-tau, w) == pytest.approx(i_brake ** 2 * wm.resistance_ohm + emf * i_brake + emf * i0 + idle)
    assert m.wheel_w(-tau, w) < 0  # braking at speed gives power back


def test_a_low_pack_gives_less_thrust_headroom():
    plant = Plant(P, seed=1)
    v_full = plant.voltage_v
    full = plant.actuate(PlantControls(throttle=(1.0, 1.0)))[0]
    v_ref = P.power.thrust_reference_voltage_v
    assert full == pytest.approx(P.propeller.thrust_max_n * (v_full / v_ref) ** 2)
    for _ in range(400):  # 1 s at full throttle, held: the pack sags under ~1.5 kW
        plant.actuate(PlantControls(throttle=(1.0, 1.0)))
        plant.step(0.0)
    v_low = plant.voltage_v
    low = plant.actuate(PlantControls(throttle=(1.0, 1.0)))[0]
    assert v_low < v_full - 0.5 and plant.power.current_a > 20
    assert low == pytest.approx(full * (v_low / v_full) ** 2)
    hover = P.vehicle.mass_total_kg * 9.80665 / 2
    assert full / hover > 1.8 and low / hover < full / hover  # less margin above hover


def test_the_fc_reports_the_pack_it_is_fed(make_bench):
    from hil.plans.pilot import stand_up_and_arm
    from hil.record.runfile import read_run
    from pymavlink.dialects.v20 import common as mavlink
    from mcap.reader import make_reader
    b = make_bench()
    stand_up_and_arm(b, pitch_deg=-20.0)
    b.run_for(2.0)
    b.close()
    run = read_run(b.mcap_path)
    pw = run.columns["power"]
    assert len(pw["time_s"]) == run.counts["/sim/ground_truth"]
    assert pw["total_w"].mean() > P.power.avionics_w + 2 * P.power.servo_idle_w and pw["soc"][-1] < 1.0
    assert pw["voltage_v"][-1] < 25.2 and pw["consumed_mah"][-1] > 0
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    with open(b.mcap_path, "rb") as f:
        msgs = [(m.log_time * 1e-9, x) for _, _, m in make_reader(f).iter_messages(topics=["/gcs/mavlink/rx"])
                for x in mav.parse_buffer(m.data) or []]
    sys_status = [(t, x) for t, x in msgs if x.get_type() == "SYS_STATUS" and x.voltage_battery != 65535]
    assert sys_status
    t, last = sys_status[-1]
    k = max(i for i, ti in enumerate(pw["time_s"]) if ti <= t)
    # the FC's reading is the bench's power-module report of up to 0.1 s before, to the mV per cell
    assert last.voltage_battery / 1000 == pytest.approx(pw["voltage_v"][k], abs=0.02)
    assert last.battery_remaining == round(pw["soc"][k] * 100) or abs(last.battery_remaining - pw["soc"][k] * 100) <= 1
    assert any(x.get_type() == "BATTERY_STATUS" for _, x in msgs)


def test_the_native_ocv_table_is_numpys_interp_exactly():
    """The pack's OCV lookup (native) against np.interp: knots, between them, beyond both ends."""
    import numpy as np
    b = P.battery
    socs = [-0.1, 0.0, 1.0, 1.2, *b.ocv_soc, *np.linspace(0.0, 1.0, 257).tolist()]
    for soc in socs:
        pack = Battery(b.cells, 5.0, 0.02, list(b.ocv_soc), list(b.ocv_cell_v), soc)
        assert pack.ocv_v() == b.cells * float(np.interp(soc, b.ocv_soc, b.ocv_cell_v)), soc
    nan = Battery(b.cells, 5.0, 0.02, list(b.ocv_soc), list(b.ocv_cell_v), math.nan)
    assert math.isnan(nan.ocv_v()) and math.isnan(np.interp(math.nan, b.ocv_soc, b.ocv_cell_v))


def test_a_bad_battery_or_plant_wiring_is_refused_naming_it():
    import hil_core
    with pytest.raises(ValueError, match="SOC rising"):
        Battery(6, 5.0, 0.02, [0.0, 0.5, 0.4], [3.3, 3.8, 4.2])
    with pytest.raises(ValueError, match="capacity_ah > 0"):
        Battery(6, 0.0, 0.02, [0.0, 1.0], [3.3, 4.2])
    with pytest.raises(ValueError, match='missing "eta_prop"'):
        hil_core.PowerModel({"k_prop": 1.0})
    plant = Plant(P, seed=1)
    d = plant.physics.data
    arrays = {k: getattr(d, k) for k in ("qpos", "qvel", "act", "ctrl", "sensordata", "xmat", "actuator_force")}
    addr = {k: a.ctypes.data for k, a in arrays.items()}
    size = {k: a.size for k, a in arrays.items()}
    from sim_server.physics import libmujoco_path
    with pytest.raises(ValueError, match=r'index "ctrl_thrust" = \[0, 99\] is not two places in mjData.ctrl'):
        hil_core.Plant(str(libmujoco_path()), plant.physics.model._address, d._address, addr, size,
                       {"ctrl_thrust": [0, 99]}, 3, {}, {}, power_model(P), Battery(6, 5.0, 0.02, [0.0, 1.0], [3.3, 4.2]),
                       lambda: b"")
    with pytest.raises(ValueError, match="cannot load libmujoco"):
        hil_core.Plant("/nonexistent/libmujoco.so", 1, 1, addr, size, {}, 3, {}, {}, power_model(P),
                       Battery(6, 5.0, 0.02, [0.0, 1.0], [3.3, 4.2]), lambda: b"")


def test_the_emulated_fc_compensates_its_thrust_for_a_sagging_pack():
    """MOT_BAT_VOLT_MAX over the filtered pack voltage: thrust goes with (throttle x volts)^2 in
    the plant, so that throttle gives a low pack a full pack's thrust (ArduPilot's MOT_BAT_VOLT_MAX)."""
    from pymavlink.dialects.v20 import common as mavlink
    from bridges import mavlink_hil as hil
    from ci.controllers import Outputs
    from ci.fc import FlightController
    from ci.params import ParamStore

    def frame(msg):
        return mavlink.MAVLink(None).decode(bytearray(msg.pack(mavlink.MAVLink(None, hil.SIM_SYSTEM_ID, 1))))

    def after(volts: float, seconds: float, fc: FlightController, t0: int = 0) -> float:
        for t in range(t0, t0 + int(seconds * 1e6), 100_000):  # the power module at 10 Hz
            fc.last_time_us = t
            fc.handle(frame(hil.battery_status(6, volts, 20.0, 1000, 50.0, 0.5)))
        return fc._controls(Outputs(thrust=(0.5, 0.5)))[hil.CH_THRUST[0]]

    fc = FlightController(ParamStore.defaults())
    v_max, v_min = fc.params.MOT_BAT_VOLT_MAX, fc.params.MOT_BAT_VOLT_MIN
    assert fc._controls(Outputs(thrust=(0.5, 0.5)))[hil.CH_THRUST[0]] == 0.5  # no reading yet: as commanded
    assert after(21.0, 10.0, fc) == pytest.approx(0.5 * v_max / 21.0, rel=1e-3)
    step = after(25.0, 0.5, fc, t0=10_000_000)  # a step up: the 0.5 Hz filter follows it slowly
    assert 0.5 < step < 0.5 * v_max / 23.0
    assert after(25.0, 10.0, fc, t0=10_500_000) == pytest.approx(0.5)  # above MOT_BAT_VOLT_MAX: never less
    assert after(15.0, 20.0, fc, t0=20_500_000) == pytest.approx(0.5 * v_max / v_min, rel=1e-3)  # clamped
    fc.params.MOT_BAT_VOLT_MAX = 0.0
    assert fc._controls(Outputs(thrust=(0.5, 0.5)))[hil.CH_THRUST[0]] == 0.5  # off
