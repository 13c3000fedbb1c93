"""The FC's own estimator and ground controller, driven in-process by the sim's sensors."""
import math

import pytest

from bridges import mavlink_hil as hil
from bridges.mavlink_hil import Mode
from ci.estimator import MahonyFilter
from ci.fc import FlightController
from ci.params import ParamStore
from sim_server.plant import Plant
from sim_server.vehicle import load_vehicle
from pymavlink.dialects.v20 import common as mavlink


@pytest.mark.parametrize("pitch_deg", [-90, -60, -20, 0, 35, 90])
def test_mahony_finds_pitch_from_the_accelerometer_even_lying_flat(pitch_deg):
    th = math.radians(pitch_deg)
    f = MahonyFilter(kp=1.0, ki=0.05)
    # a still robot at paper pitch th: NED down in body FRD is (sin th, 0, cos th); accel = -g * down
    accel = (-9.80665 * math.sin(th), 0.0, -9.80665 * math.cos(th))
    for _ in range(10):
        f.update((0.0, 0.0, 0.0), accel, 0.0025)
    assert math.degrees(f.pitch_paper_rad()) == pytest.approx(pitch_deg, abs=0.1)


def test_mahony_waits_for_a_sane_accelerometer():
    f = MahonyFilter(1.0, 0.05)
    f.update((0, 0, 0), (0.01, 0.0, 0.02), 0.0025)  # free fall: not gravity
    assert not f.initialised


def test_mahony_tracks_a_rotation_from_the_gyro():
    f = MahonyFilter(kp=0.0, ki=0.0)
    f.update((0, 0, 0), (0.0, 0.0, -9.80665), 0.0025)
    rate = math.radians(30)  # nose up about FRD +y = top backwards = negative paper pitch
    for _ in range(400):
        f.update((0.0, rate, 0.0), (0.0, 0.0, -9.80665), 0.0025)
    assert math.degrees(f.pitch_paper_rad()) == pytest.approx(-30, abs=0.5)


def _closed_loop(seconds, params=None):
    p = load_vehicle()
    plant = Plant(p, seed=1)  # actuators at the pack's voltage, physics, power, sensors
    ph, s = plant.physics, plant
    fc = FlightController(params or ParamStore.defaults())
    ph.place_on_wheels(math.radians(-20))
    ph.hold(True)
    est_err = []
    for i in range(round(seconds * 400) + 480):
        if i == 480:  # held still 1.2 s: the FC has calibrated its gyros
            fc.handle(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, Mode.GROUND, 0, 0, 0, 0, 0))
            (ack, *_) = fc.handle(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED
            ph.hold(False)
        x = s.sample()
        if i % 4 == 0:
            fc.handle(hil.wheel_distance(x.time_us, x.wheel_distance_m))
        (reply, *_) = fc.handle(hil.hil_sensor(x.time_us, x.accel_frd_m_s2, x.gyro_frd_rad_s, x.mag_frd_gauss,
                                               x.abs_pressure_hpa, x.pressure_alt_m, x.temperature_c))
        plant.actuate(plant.params.outputs.plant_controls(reply.controls))
        plant.step(ph.time_s)
        if i > 480:
            est_err.append(abs(fc.ahrs.pitch_paper_rad() - ph.pitch_rad()))
    return ph, fc, est_err


def test_ground_controller_balances_on_its_own_estimate():
    ph, fc, est_err = _closed_loop(5.0)
    assert abs(math.degrees(ph.pitch_rad())) < 3.0
    assert math.degrees(max(est_err)) < 5.0


def test_wrong_sign_gains_make_it_fall():
    """The loop is really closed on the FC's outputs: flip K_p and the robot falls over."""
    params = ParamStore.defaults()
    params.set("GND_KP", -params.GND_KP)
    ph, _, _ = _closed_loop(3.0, params)
    assert abs(math.degrees(ph.pitch_rad())) > 60


def test_fc_refuses_arming_in_idle_and_aerial_while_disarmed():
    fc = FlightController(ParamStore.defaults())
    out = fc.handle(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    assert out[0].result == mavlink.MAV_RESULT_DENIED and out[-1].get_type() == "STATUSTEXT"
    out = fc.handle(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, Mode.AERIAL, 0, 0, 0, 0, 0))
    assert out[0].result == mavlink.MAV_RESULT_DENIED and not fc.armed and fc.mode == Mode.IDLE
    assert "arm first" in out[-1].text
