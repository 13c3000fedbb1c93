"""The plant (sim_server/plant.py, natively stepped): contact poses, servo and motor limits,
rangefinder, seeded noise."""
import math

import pytest

from sim_server.actuators import PlantControls
from sim_server.plant import Plant
from sim_server.vehicle import load_vehicle


@pytest.fixture
def plant():
    return Plant(load_vehicle(), seed=1)


@pytest.fixture
def ph(plant):
    return plant.physics


def _run(plant, seconds, controls=PlantControls()):
    for _ in range(round(seconds / plant.physics.control_period_s)):
        plant.actuate(controls)
        plant.step(plant.physics.time_s)


@pytest.mark.parametrize("lean_deg, flat_deg", [(-5, -90), (5, 90)])
def test_unpowered_robot_falls_and_lies_flat(plant, ph, lean_deg, flat_deg):
    ph.place_on_wheels(math.radians(lean_deg))
    _run(plant, 2.0)
    gt = plant.ground_truth()
    assert math.degrees(gt.pitch_rad) == pytest.approx(flat_deg, abs=2.0)
    assert abs(gt.rates_rad_s[1]) < 0.05  # at rest on wheels and chassis
    assert gt.position_m[2] == pytest.approx(ph.params.wheels.radius_m, abs=0.01)


def test_held_robot_stays_put(plant, ph):
    ph.place_on_wheels(math.radians(-20))
    ph.hold(True)
    _run(plant, 0.5)
    assert math.degrees(ph.pitch_rad()) == pytest.approx(-20, abs=0.2)
    ph.hold(False)
    _run(plant, 1.0)
    assert math.degrees(ph.pitch_rad()) < -80


def test_rangefinder_sees_the_floor_upright_and_loses_it_lying_flat(plant, ph):
    ph.place_on_wheels(0.0)
    ph.hold(True)
    _run(plant, 0.05)
    upright = plant.sample().range_m
    assert upright is not None and upright == pytest.approx(0.13, abs=0.05)
    ph.hold(False)
    ph.place_on_wheels(math.radians(-90))
    _run(plant, 0.2)
    assert plant.sample().range_m is None
    assert math.isnan(plant.sense(0)[13])  # the flat row: NaN for no reading


def test_accelerometer_reads_minus_g_in_frd_at_rest(ph):
    plant = Plant(ph.params, seed=3)
    plant.physics.place_on_wheels(0.0)
    plant.physics.hold(True)
    _run(plant, 0.1)
    acc = [plant.sample().accel_frd_m_s2 for _ in range(200)]
    mean = [sum(a[i] for a in acc) / len(acc) for i in range(3)]
    assert mean[2] == pytest.approx(-9.81, abs=0.3) and abs(mean[0]) < 0.3 and abs(mean[1]) < 0.3


def test_sensor_noise_is_seeded(ph):
    plants = [Plant(ph.params, seed=k) for k in (7, 7, 8)]
    for p in plants:
        p.physics.place_on_wheels(0.0)
    a = [p.sample() for p in plants[:2]]
    b = plants[2].sample()
    assert a[0] == a[1]
    assert a[0].accel_frd_m_s2 != b.accel_frd_m_s2 and a[0].abs_pressure_hpa != b.abs_pressure_hpa


def test_sensor_noise_blocks_follow_on(ph):
    """Past one block of noise rows the next is drawn: no sample repeats an earlier one."""
    from sim_server.plant import NOISE_BLOCK
    plant = Plant(ph.params, seed=2)
    plant.physics.place_on_wheels(0.0)
    rows = [tuple(plant.sense(0)) for _ in range(NOISE_BLOCK + 2)]
    assert len(set(rows)) == len(rows)


def test_servo_is_rate_limited(plant, ph):
    ph.place_on_wheels(0.0)
    ph.hold(True)
    cmd = PlantControls(tilt_units=(1.0 / ph.params.servo.range_rad,) * 2)  # 1 rad
    _run(plant, 0.05, cmd)
    moved = plant.ground_truth().tilt_rad[0]
    assert 0 < moved <= ph.params.servo.rate_max_rad_s * 0.05 + 1e-6
    assert plant.tilt_setpoint_rad[0] == pytest.approx(ph.params.servo.rate_max_rad_s * 0.05)
    _run(plant, 1.0, cmd)
    assert plant.ground_truth().tilt_rad[0] == pytest.approx(1.0, abs=0.05)


def test_wheel_motor_torque_saturates_at_stall_and_falls_with_speed(plant, ph):
    ph.place_on_wheels(0.0)
    ph.hold(True)
    full = PlantControls(wheel_duty=(1.0, 1.0))
    applied = plant.actuate(full)
    assert applied[4:] == [ph.params.wheel_motor.voltage_max_v] * 2  # the pack clamped to the motor's rating
    plant.step(0.0)
    stall = ph.params.wheel_motor.stall_torque_nm
    assert plant.ground_truth().wheel_torque_nm[0] == pytest.approx(stall, rel=0.05)
    ph.hold(False)
    ph.place_on_wheels(math.radians(-90))  # lying flat: the wheels spin up, the chassis drags
    x0 = plant.ground_truth().position_m[0]
    _run(plant, 1.0, full)
    gt = plant.ground_truth()
    assert gt.wheel_speed_rad_s[0] > 0 and 0 < gt.wheel_torque_nm[0] < 0.8 * stall  # back-EMF
    assert gt.position_m[0] - x0 > 0.02  # positive wheel voltage pushes the robot forward (+x)


def test_thrust_lags_the_command(plant, ph):
    ph.place_on_wheels(-math.pi / 2)
    tau = ph.params.propeller.motor_time_constant_s
    # throttle u gives T_max (u V / V_ref)^2 at the pack's voltage V
    v_ref, t_max = ph.params.power.thrust_reference_voltage_v, ph.params.propeller.thrust_max_n
    u = math.sqrt(5.0 / t_max) * v_ref / plant.voltage_v
    assert plant.actuate(PlantControls(throttle=(u, u)))[0] == pytest.approx(5.0)
    _run(plant, tau, PlantControls(throttle=(u, u)))
    assert plant.ground_truth().thrust_n[0] == pytest.approx(5.0 * (1 - math.exp(-1)), rel=0.05)


def test_the_gps_error_wanders_with_its_correlation_time_not_white():
    """The receiver's position error: std noise_m over a long run, but from one fix to the next
    it moves by only sqrt(2 (1 - a)) of that (a = exp(-period / correlation time)), as a real
    receiver's does; a white error would read as metres a second of drift."""
    import math
    import numpy as np
    from sim_server.gps import EARTH_RADIUS_M, GpsModel
    from sim_server.physics import GroundTruth
    from sim_server.vehicle import load_vehicle
    params = load_vehicle()
    g = params.sensors.gps
    model = GpsModel(params, seed=5)
    still = GroundTruth(0.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0,
                        (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
    north = np.array([math.radians(model.fix(still).lat_deg - g.home_lat_deg) * EARTH_RADIUS_M for _ in range(60000)])
    a = math.exp(-1.0 / (g.rate_hz * g.noise_correlation_s))
    assert north.std() == pytest.approx(g.noise_m, rel=0.25)  # 100 minutes: about 200 correlation times
    assert np.diff(north).std() == pytest.approx(g.noise_m * math.sqrt(2 * (1 - a)), rel=0.05)
