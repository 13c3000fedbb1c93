"""Physics and sensor models: contact poses, servo and motor limits, rangefinder, seeded noise."""
import math

import pytest

from sim_server.physics import ActuatorCommand, DoubleBeePhysics
from sim_server.sensors import SensorSuite
from sim_server.vehicle import load_vehicle


@pytest.fixture
def ph():
    return DoubleBeePhysics(load_vehicle())


def _run(ph, seconds, cmd=ActuatorCommand()):
    for _ in range(round(seconds / ph.control_period_s)):
        ph.apply(cmd)
        ph.step()


@pytest.mark.parametrize("lean_deg, flat_deg", [(-5, -90), (5, 90)])
def test_unpowered_robot_falls_and_lies_flat(ph, lean_deg, flat_deg):
    ph.place_on_wheels(math.radians(lean_deg))
    _run(ph, 2.0)
    gt = ph.ground_truth()
    assert math.degrees(gt.pitch_rad) == pytest.approx(flat_deg, abs=2.0)
    assert abs(gt.rates_rad_s[1]) < 0.05  # at rest on wheels and chassis
    assert gt.position_m[2] == pytest.approx(ph.params.wheels.radius_m, abs=0.01)


def test_held_robot_stays_put(ph):
    ph.place_on_wheels(math.radians(-20))
    ph.hold(True)
    _run(ph, 0.5)
    assert math.degrees(ph.pitch_rad()) == pytest.approx(-20, abs=0.2)
    ph.hold(False)
    _run(ph, 1.0)
    assert math.degrees(ph.pitch_rad()) < -80


def test_rangefinder_sees_the_floor_upright_and_loses_it_lying_flat(ph):
    s = SensorSuite(ph, seed=1)
    ph.place_on_wheels(0.0)
    ph.hold(True)
    _run(ph, 0.05)
    upright = s.sample().range_m
    assert upright is not None and upright == pytest.approx(0.13, abs=0.05)
    ph.hold(False)
    ph.place_on_wheels(math.radians(-90))
    _run(ph, 0.2)
    assert s.sample().range_m is None


def test_accelerometer_reads_minus_g_in_frd_at_rest(ph):
    s = SensorSuite(ph, seed=3)
    ph.place_on_wheels(0.0)
    ph.hold(True)
    _run(ph, 0.1)
    acc = [s.sample().accel_frd_m_s2 for _ in range(200)]
    mean = [sum(a[i] for a in acc) / len(acc) for i in range(3)]
    assert mean[2] == pytest.approx(-9.81, abs=0.3) and abs(mean[0]) < 0.3 and abs(mean[1]) < 0.3


def test_sensor_noise_is_seeded(ph):
    ph.place_on_wheels(0.0)
    a = [SensorSuite(ph, seed=7).sample() for _ in range(2)]
    b = SensorSuite(ph, seed=8).sample()
    assert a[0] == a[1]
    assert a[0].accel_frd_m_s2 != b.accel_frd_m_s2 and a[0].abs_pressure_hpa != b.abs_pressure_hpa


def test_servo_is_rate_limited(ph):
    ph.place_on_wheels(0.0)
    ph.hold(True)
    cmd = ActuatorCommand(tilt_rad=(1.0, 1.0))
    _run(ph, 0.05, cmd)
    moved = ph.ground_truth().tilt_rad[0]
    assert 0 < moved <= ph.params.servo.rate_max_rad_s * 0.05 + 1e-6
    _run(ph, 1.0, cmd)
    assert ph.ground_truth().tilt_rad[0] == pytest.approx(1.0, abs=0.05)


def test_wheel_motor_torque_saturates_at_stall_and_falls_with_speed(ph):
    ph.place_on_wheels(0.0)
    ph.hold(True)
    full = ActuatorCommand(wheel_voltage_v=(12.0, 12.0))
    ph.apply(full)
    ph.step()
    stall = ph.params.wheel_motor.stall_torque_nm
    assert ph.ground_truth().wheel_torque_nm[0] == pytest.approx(stall, rel=0.05)
    ph.hold(False)
    ph.place_on_wheels(math.radians(-90))  # lying flat: the wheels spin up, the chassis drags
    x0 = ph.ground_truth().position_m[0]
    _run(ph, 1.0, full)
    gt = ph.ground_truth()
    assert gt.wheel_speed_rad_s[0] > 0 and 0 < gt.wheel_torque_nm[0] < 0.8 * stall  # back-EMF
    assert gt.position_m[0] - x0 > 0.02  # positive wheel voltage pushes the robot forward (+x)


def test_thrust_lags_the_command(ph):
    ph.place_on_wheels(-math.pi / 2)
    tau = ph.params.propeller.motor_time_constant_s
    cmd = ActuatorCommand(thrust_n=(5.0, 5.0))
    _run(ph, tau, cmd)
    assert ph.ground_truth().thrust_n[0] == pytest.approx(5.0 * (1 - math.exp(-1)), rel=0.05)
