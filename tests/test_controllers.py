"""Each mode controller against hand-computed outputs; the mixer; C(throttle); the T_e sign rules."""
import math

import pytest

from ci.controllers import (AerialController, DecoupledController, GroundController, PilotInput, VehicleState,
                            bicopter_mix, thrust_error_paper, thrust_error_physical, transition_scale,
                            TransitionController)
from ci.params import ParamStore


def _params(**kw):
    p = ParamStore.defaults()
    for k, v in kw.items():
        p.set(k, v)
    return p


def test_mixer_matches_the_paper_matrix():
    # [T1 T2 s1 s2] = [[1 0 0 1], [-1 0 0 1], [0 1 -1 0], [0 1 1 0]] [tx ty tz T]
    (t1, t2), (s1, s2) = bicopter_mix((0.1, 0.2, 0.05), 0.6)
    assert (t1, t2) == pytest.approx((0.7, 0.5)) and (s1, s2) == pytest.approx((0.15, 0.25))


@pytest.mark.parametrize("throttle, c", [(0.0, 0.0), (0.1, 0.0), (0.42, 0.5), (0.74, 1.0), (0.9, 1.0),
                                         (0.1 + 1e-9, 0.0), (0.26, 0.25)])
def test_transition_scale_end_points_and_middle(throttle, c):
    assert transition_scale(throttle, idle=0.1, hover=0.74) == pytest.approx(c, abs=1e-6)


def test_transition_scale_is_continuous_and_monotonic_unlike_the_printed_formula():
    xs = [i / 1000 for i in range(1001)]
    cs = [transition_scale(x, 0.1, 0.74) for x in xs]
    assert all(b >= a for a, b in zip(cs, cs[1:])) and max(cs) == 1.0
    assert max(abs(b - a) for a, b in zip(cs, cs[1:])) < 0.002
    printed = lambda x: (x - 0.1) / (0.74 - x)  # the paper's middle case: blows up at hover
    assert printed(0.73) > 50


# (theta, theta_dot, theta_dot_d): one case per quadrant of (sign theta, sign theta_dot_d)
QUADRANTS = [(0.5, 0.0, -0.4), (0.5, 0.0, 0.4), (-0.5, 0.0, 0.4), (-0.5, 0.0, -0.4)]


@pytest.mark.parametrize("theta, rate, rate_d", QUADRANTS)
def test_physical_rule_raises_thrust_to_push_towards_upright(theta, rate, rate_d):
    e = rate_d - rate
    te = thrust_error_physical(theta, rate, rate_d, e)
    # more thrust accelerates theta towards 0: wanted when the needed acceleration points there
    towards_upright = e * theta < 0
    assert (te > 0) == towards_upright and abs(te) == abs(e)


@pytest.mark.parametrize("theta, rate, rate_d, expected_sign", [
    (0.5, -0.6, -0.4, -1),   # theta > 0, theta_dot <= theta_dot_d < 0: -e
    (0.5, 0.0, -0.4, +1),    # theta > 0 otherwise: +e
    (-0.5, 0.6, 0.4, +1),    # theta < 0 and theta_dot >= theta_dot_d > 0: +e
    (-0.5, 0.0, 0.4, -1),    # theta < 0 and not that: -e
    (0.5, 0.0, 0.4, +1),
    (-0.5, 0.0, -0.4, -1),
])
def test_paper_rule_as_printed_in_all_quadrants(theta, rate, rate_d, expected_sign):
    e = rate_d - rate
    assert thrust_error_paper(theta, rate, rate_d, e) == pytest.approx(expected_sign * e)


def test_ground_controller_hand_computed():
    p = _params(GND_KV=0.1, GND_KP=-10.0, GND_KI=-2.0, GND_KD=-0.5, GND_KS=0.2, GND_D_LPF_HZ=20.0)
    g = GroundController(p)
    s = VehicleState(0.0, pitch_rad=0.05, pitch_rate_rad_s=0.1, steer_rate_rad_s=0.3, speed_m_s=0.2)
    pilot = PilotInput(speed_m_s=0.5, steer_rate_rad_s=0.5)
    theta_e = 0.1 * (0.5 - 0.2) - 0.05                      # -0.02
    theta_e_rate = -0.1 * 1.0 - 0.1                         # -0.2
    alpha = 1 - math.exp(-2 * math.pi * 20.0 * 0.01)        # the D-term filter's step: 0.715
    steer = 0.2 * (0.5 - 0.3)
    rate_f = 0.0
    for k in (1, 2):  # the D term's filtered input closes on its raw value
        out = g.update(s, pilot, dt_s=0.01, speed_accel_m_s2=1.0)
        rate_f += alpha * (theta_e_rate - rate_f)
        base = -10.0 * theta_e + -2.0 * (theta_e * 0.01 * k) + -0.5 * rate_f
        assert out.wheel_torque_nm == pytest.approx((base - steer, base + steer))
    assert out.thrust == (0.0, 0.0) and out.tilt_rad == (0.0, 0.0)
    p.GND_D_LPF_HZ = 0.0  # no filter: the raw rate
    g.reset()
    out = g.update(s, pilot, dt_s=0.01, speed_accel_m_s2=1.0)
    base = -10.0 * theta_e + -2.0 * (theta_e * 0.01) + -0.5 * theta_e_rate
    assert out.wheel_torque_nm == pytest.approx((base - steer, base + steer))


def test_decoupled_controller_hand_computed():
    p = _params(DEC_KP=2.0, DEC_T_HOLD=0.4, DEC_T_P=0.5, DEC_T_I=0.0, DEC_T_D=0.0, DEC_S_P=0.3, DEC_S_I=0.0,
                DEC_S_D=0.0, DEC_KV=0.6, DEC_KS=0.1, DEC_TE_RULE=0, DEC_T_WFF=0.08)
    d = DecoupledController(p)
    s = VehicleState(0.0, pitch_rad=-1.0, pitch_rate_rad_s=0.2, steer_rate_rad_s=0.0, speed_m_s=0.0)
    out = d.update(s, PilotInput(pitch_setpoint_rad=-0.5, speed_m_s=0.5, steer_rate_rad_s=1.0), 0.0025)
    rate_e = 2.0 * (-0.5 - -1.0) - 0.2                     # 0.8, towards upright
    ff = -0.08 * (2 * 0.6 * 0.5) / math.sin(1.0)           # the wheels' reaction, fed forward: -0.057
    assert out.thrust == pytest.approx((0.4 + ff + 0.5 * rate_e,) * 2)   # theta < 0: +e
    assert out.tilt_rad == pytest.approx((1.0 + 0.3 * rate_e,) * 2)  # -theta + bias
    assert out.wheel_torque_nm == pytest.approx((0.6 * 0.5 - 0.1, 0.6 * 0.5 + 0.1))


def test_aerial_controller_level_hover_and_a_roll_error():
    p = _params(AIR_ANG_RLL=5.0, AIR_RLL_P=0.2, AIR_RLL_I=0.0, AIR_RLL_D=0.0, AIR_PIT_I=0.0, AIR_YAW_I=0.0,
                AIR_PIT_D=0.0)
    a = AerialController(p)
    level = VehicleState(0.0, 0.0, 0.0, 0.0, 0.0)
    out = a.update(level, PilotInput(throttle=0.7), 0.0025)
    assert out.thrust == pytest.approx((0.7, 0.7)) and out.tilt_rad == pytest.approx((0.0, 0.0))
    # a 0.1 rad roll command from level: e_R = -0.1 about x -> omega_d = +0.5 rad/s -> tau_x = 0.1
    a.reset()
    out = a.update(level, PilotInput(throttle=0.7, roll_rad=0.1), 0.0025)
    e = AerialController.attitude_error(AerialController.desired_rotation(0.1, 0.0, 0.0), level.rot)
    assert e[0] == pytest.approx(-math.sin(0.1)) and e[1] == pytest.approx(0.0)
    tau_x = 0.2 * (5.0 * math.sin(0.1))
    assert out.thrust == pytest.approx((0.7 + tau_x, 0.7 - tau_x))


def test_transition_blends_tilt_and_wheels_by_c():
    p = _params(TRANS_T_IDLE=0.1, TRANS_T_HOVER=0.74)
    aerial, ground = AerialController(p), GroundController(p)
    tr = TransitionController(p, aerial, ground)
    s = VehicleState(0.0, pitch_rad=0.05, pitch_rate_rad_s=0.0, steer_rate_rad_s=0.0, speed_m_s=0.0,
                     rot=tuple(v for row in AerialController.desired_rotation(0.0, 0.05, 0.0) for v in row))
    pilot = PilotInput(throttle=0.42)
    out = tr.update(s, pilot, 0.0025, 0.0)
    assert tr.scale == pytest.approx(0.5)
    a = AerialController(p).update(s, pilot, 0.0025)
    g = GroundController(p).update(s, pilot, 0.0025, 0.0)
    assert out.tilt_rad == pytest.approx(tuple(0.5 * x for x in a.tilt_rad))
    assert out.wheel_torque_nm == pytest.approx(tuple(0.5 * x for x in g.wheel_torque_nm))
    assert out.thrust == pytest.approx(a.thrust)
