"""The emulated FC's failsafes, on its own (no bench): a silent GCS and a critical battery."""
import math

import hil_core
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges.can import dronecan_codec as dc
from bridges.mavlink_hil import Mode
from ci.fc import FlightController
from ci.params import PARAM_DEFS, ParamStore


def _armed_fc() -> FlightController:
    fc = FlightController(ParamStore.defaults())
    fc.ahrs.calibrated = True
    fc._enter(Mode.GROUND)
    fc.armed = True
    fc.take_broadcast()
    return fc


def _frame(msg, sysid):
    """A message as it arrives: packed by its sender, decoded by the FC's codec."""
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(mavlink.MAVLink(None, sysid, 1))))


def _sensor(t_us):
    """A still robot's IMU, with the small noise every real sensor has (an exact repeat is a stuck one)."""
    n = 1e-4 * ((t_us // 2500) % 7 - 3)
    return _frame(hil.hil_sensor(t_us, (n, -n, -9.81 + n), (n, n, -n), (0.2 + n, 0.0, 0.4), 1013.0 + n, 0.0, 25.0),
                  hil.SIM_SYSTEM_ID)


def _texts(fc):
    return [m.text for m in fc.take_broadcast() if m.get_type() == "STATUSTEXT"]


def test_gcs_silence_starts_and_a_message_ends_the_failsafe():
    fc = _armed_fc()
    timeout = fc.params.FS_GCS_TIMEOUT
    fc.handle(_sensor(0))
    fc.handle(_frame(mavlink.MAVLink_manual_control_message(1, 0, 0, 0, 500, 0), hil.GCS_SYSTEM_ID))  # sticks: speed
    texts = []
    t = 0
    while t <= int((timeout + 0.1) * 1e6):
        t += 2500
        fc.handle(_sensor(t))
        texts += _texts(fc)
        if fc.failsafe:
            break
    assert fc.failsafe == "gcs" and any("GCS lost" in str(x) for x in texts)
    assert abs(t * 1e-6 - timeout) <= 0.0026  # within one period of the timeout
    assert fc._pilot().speed_m_s == 0.0 and fc._pilot().steer_rate_rad_s == 0.0  # stop the wheels
    fc.handle(_frame(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), 245))  # a ground station again
    fc.handle(_sensor(t + 2500))
    assert fc.failsafe is None and any("regained" in str(x) for x in _texts(fc))


def test_a_critical_battery_for_its_time_starts_the_failsafe():
    fc = _armed_fc()
    crt, hold = fc.params.BATT_CRT_VOLT, fc.params.BATT_CRT_TIME
    low = hil.battery_status(6, crt - 0.3, 20.0, 4000, 90.0, 0.1)
    t = 0
    fc.handle(_frame(low, hil.SIM_SYSTEM_ID))
    while fc.failsafe is None and t < 5_000_000:
        t += 2500
        fc.handle(_sensor(t))
        if t % 100_000 == 0:
            fc.handle(_frame(low, hil.SIM_SYSTEM_ID))
    assert fc.failsafe == "battery" and abs(t * 1e-6 - hold) <= 0.0026
    fc._arm(False)
    assert fc.failsafe is None


def test_real_time_fc_disarms_when_its_sensor_stream_stops(make_bench):
    """Real time: the bench's HIL_SENSOR stream blacked out (a link fault on the bench's side);
    the FC disarms after FS_HIL_TIMEOUT of wall time and says why on its GCS link."""
    from bridges.faults import LinkFaults
    from hil import LinkFault
    from conftest import ground_scenario
    b = make_bench("hil_lost", fc="loopback:realtime", stall_timeout_s=5.0)
    ground_scenario(b, 0.5)
    assert b.vehicle.armed
    t0 = b.physics.time_s
    b.inject(LinkFault("hil", LinkFaults(blackout_from_s=t0, blackout_until_s=t0 + 1.5, directions=("tx",))))
    n = len(b.vehicle.status_texts)
    written_ns = b.pacing.last_written_ns  # the latest HIL_SENSOR the FC can have had (or one more, queued)
    took = b.run_until(lambda: not b.vehicle.armed, 1.5, "the FC disarming")
    wall_s = (hil_core.monotonic_ns() - written_ns) * 1e-9
    assert any("HIL sensors lost" in t for t in b.vehicle.status_texts[n:])
    timeout = PARAM_DEFS["FS_HIL_TIMEOUT"][0]  # wall time
    # the FC's timer runs on its wall clock from the last HIL_SENSOR it read, which was written no
    # earlier than that: measured on the same clock, whatever the bench's sim time lagged under load
    assert timeout <= wall_s and took <= timeout + 0.2, (took, wall_s)


def test_a_stuck_or_silent_imu_disarms_and_other_sensors_are_reported():
    fc = _armed_fc()
    t = 0
    for _ in range(100):
        t += 2500
        fc.handle(_sensor(t))
    assert fc.armed and not fc.unhealthy
    stuck = _sensor(t + 2500)
    texts, n = [], 0
    while fc.armed and n < 200:  # the same IMU sample, again and again
        t += 2500
        n += 1
        stuck.time_usec = t
        fc.handle(stuck)
        texts += _texts(fc)
    assert not fc.armed and "imu" in fc.unhealthy and n <= fc.params.FS_STUCK_SAMPLES + 1
    assert any("IMU lost" in str(x) for x in texts)
    fc2 = _armed_fc()
    t = 0
    fc2.handle(_frame(hil.distance_sensor(0, 0.13, 0.1, 12.0), hil.SIM_SYSTEM_ID))
    while t < 1_000_000:  # a rangefinder that stops: reported, the FC stays armed
        t += 2500
        fc2.handle(_sensor(t))
    assert "range" in fc2.unhealthy and fc2.armed
    status = fc2._message(mavlink.MAVLINK_MSG_ID_SYS_STATUS)
    assert not status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_LASER_POSITION
    assert status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO


def test_actuator_faults_scale_thrust_and_hold_a_stuck_servo():
    from sim_server.actuators import PlantControls
    from sim_server.plant import Plant
    from sim_server.vehicle import load_vehicle
    plant = Plant(load_vehicle(), seed=1)
    rng = plant.params.servo.range_rad
    plant.actuate(PlantControls(throttle=(0.5, 0.5), tilt_units=(0.01 / rng, 0.01 / rng)))
    plant.step(0.0)
    sp = plant.tilt_setpoint_rad
    assert sp == pytest.approx((0.01, 0.01))  # within one period's slew
    plant.set_actuator_faults(thrust_scale=(0.5, 1.0), servo_stuck=(True, False))
    cmd = plant.actuate(PlantControls(throttle=(0.5, 0.5), tilt_units=(0.3 / rng, 0.3 / rng)))
    v_ref, t_max = plant.params.power.thrust_reference_voltage_v, plant.params.propeller.thrust_max_n
    free = t_max * (plant.voltage_v / v_ref) ** 2 * 0.25  # throttle 0.5 at the pack's voltage
    assert cmd[0] == pytest.approx(0.5 * free) and cmd[1] == pytest.approx(free)
    assert cmd[2] == sp[0] and cmd[3] == pytest.approx(0.3)  # the left servo holds its set-point
    cmd = plant.actuate(PlantControls(tilt_units=(-0.4 / rng, -0.4 / rng)))
    assert cmd[2] == sp[0] and plant.tilt_setpoint_rad[0] == sp[0]  # still where it stuck
    assert plant.actuator_faults == ((0.5, 1.0), (True, False))
    plant.set_actuator_faults()
    assert plant.actuate(PlantControls(tilt_units=(-0.4 / rng, -0.4 / rng)))[2:4] == pytest.approx([-0.4, -0.4])


def test_sensor_faults_off_stuck_noise_bias():
    from sim_server.faults import MEASUREMENTS, SensorFaults
    # the plant's sensor row: time, accel 3, gyro 3, mag 3, pressure, pressure alt, temperature, range, wheels 2
    s0 = [0.0, 0.0, 0.0, -9.8, 0.01, 0.02, 0.03, 0.2, 0.0, 0.4, 1013.0, 0.0, 25.0, 0.13, 0.0, 0.0]
    f = SensorFaults(1)
    assert f.apply(s0) == (s0, MEASUREMENTS, True)
    f.set("range", "off")
    f.set("baro", "stuck")
    s1 = list(s0)
    s1[10], s1[4:7] = 1012.0, [0.5, 0.5, 0.5]
    out, fresh, send_range = f.apply(s1)
    assert not send_range and out[10] == 1013.0 and out[4:7] == [0.5, 0.5, 0.5]
    assert fresh == MEASUREMENTS  # stuck is sent as fresh: the FC has to notice
    f.set("imu", "off")
    out, fresh, _ = f.apply(s1)
    assert fresh == MEASUREMENTS - {"accel", "gyro"} and out[4:7] == [0.0, 0.0, 0.0] and out[1:4] == [0.0] * 3
    f.set("baro", "off")
    assert f.apply(s1)[1] == {"mag", "temperature"}
    f.set("baro", None)
    f.set("imu", "bias", 0.1)
    out, fresh, _ = f.apply(s1)
    assert out[4:7] == pytest.approx([0.6, 0.6, 0.6]) and fresh == MEASUREMENTS
    f.set("mag", "noise", 0.01)
    out, _, _ = f.apply(s1)
    assert out[7:10] != s1[7:10] and out[10:] == s1[10:]
    f.set("mag", None)
    assert f.apply(s1)[0][7:10] == s1[7:10]
    assert s1 == [0.0, 0.0, 0.0, -9.8, 0.5, 0.5, 0.5, 0.2, 0.0, 0.4, 1012.0, 0.0, 25.0, 0.13, 0.0, 0.0]  # left alone
    f.set("range", "bias", 0.5)
    none = list(s1)
    none[13] = math.nan  # no reading: nothing to bias
    assert math.isnan(f.apply(none)[0][13])


def _esc_status(node, errors, t_us):
    st = dc.EscStatus(esc_index=0, error_count=errors)
    return dc.Received(node, dc.DTID_ESC_STATUS, 0, st, 3)


def _node_status(node, health):
    return dc.Received(node, dc.DTID_NODE_STATUS, 0, dc.node_status(5, health=health), 1)


def test_a_wheel_driver_error_disarms_on_the_ground_and_refuses_ground_modes():
    fc = _armed_fc()
    fc.can_cycle([_esc_status(13, 0, 0), _node_status(13, 0)], 0)
    assert fc.armed and not _texts(fc)[1:]
    fc.can_cycle([_esc_status(13, 1, 2500)], 2500)
    texts = _texts(fc)
    assert not fc.armed and any("CAN node 13 reports errors (1): disarming" in str(t) for t in texts)
    fc.can_cycle([_esc_status(13, 2, 5000), _node_status(13, 2)], 5000)
    assert not [t for t in _texts(fc) if "CAN node" in t]  # reported once
    assert fc._mode_refusal(Mode.DECOUPLED) and fc._mode_refusal(Mode.TRANSITION)
    acks = fc._arm(True)
    assert acks[0].result == mavlink.MAV_RESULT_DENIED
    # the driver reboots (its uptime drops) healthy, counting errors from its own baseline
    rebooted = dc.Received(13, dc.DTID_NODE_STATUS, 1, dc.node_status(0), 1)
    fc.can_cycle([rebooted, _esc_status(13, 7, 7500)], 7500)
    assert not fc.wheels_failed and fc._mode_refusal(Mode.DECOUPLED) is None
    fc.can_cycle([_esc_status(13, 7, 10000)], 10000)
    assert not fc.wheels_failed
    # lost, then heard again: a node's own fault report outlives that, the loss does not
    fc.can_cycle([_esc_status(13, 8, 12500)], 12500)
    assert fc.wheels_failed
    fc.can_cycle([], 12500 + 2_100_000)
    assert 13 in fc.can.lost and any("lost" in t for t in _texts(fc))
    fc.can_cycle([dc.Received(13, dc.DTID_NODE_STATUS, 2, dc.node_status(3), 1)], 12500 + 2_200_000)
    assert 13 not in fc.can.lost and fc.wheels_failed


def test_a_wheel_driver_failing_in_the_air_keeps_flying_without_ground_modes():
    fc = _armed_fc()
    fc.mode = Mode.AERIAL
    fc.can_cycle([_esc_status(13, 0, 0), _node_status(13, 0)], 0)
    fc.can_cycle([_node_status(13, 2)], 2500)
    texts = _texts(fc)
    assert fc.armed and any("CAN node 13 health ERROR: no ground modes" in str(t) for t in texts)
    assert fc._mode_refusal(Mode.GROUND) == "GROUND: a wheel driver has failed"


def test_a_wheel_driver_failing_on_the_way_down_disarms_at_touchdown():
    fc = _armed_fc()
    fc.mode = Mode.TRANSITION
    fc.can_cycle([_esc_status(13, 0, 0), _node_status(13, 0)], 0)
    fc.can_cycle([_node_status(13, 2)], 2500)
    assert fc.armed and any("no ground modes" in t for t in _texts(fc))
    assert fc._mode_refusal(Mode.TRANSITION) is None  # the way down stays open
    fc._enter(Mode.GROUND)  # touchdown
    assert not fc.armed and any("GROUND: a wheel driver has failed, disarming" in t for t in _texts(fc))


def test_a_failing_servo_disarms_in_any_mode():
    fc = _armed_fc()
    fc.mode = Mode.AERIAL
    st = dc.ActuatorStatus()
    fc.can_cycle([dc.Received(11, dc.DTID_ACTUATOR_STATUS, 0, st, 2), _node_status(11, 3)], 0)
    assert not fc.armed and any("CAN node 11 health CRITICAL: disarming" in str(t) for t in _texts(fc))


def test_error_frames_are_reported_at_most_once_a_second_with_their_count():
    fc = _armed_fc()
    fc.can_cycle([], 0, error_frames=4)
    assert [t for t in _texts(fc) if "CAN1" in t] == ["CAN1: 4 error frames (total 4)"]
    fc.can_cycle([], 2500, error_frames=10)
    assert not _texts(fc)
    fc.can_cycle([], 1_000_000, error_frames=10)
    assert [t for t in _texts(fc) if "CAN1" in t] == ["CAN1: 6 error frames (total 10)"]
    fc.can_cycle([], 2_100_000, error_frames=10)
    assert not _texts(fc)


def _servo_status(node, aid, position_rad):
    st = dc.ActuatorStatus(actuator_id=aid, position=position_rad)
    return dc.Received(node, dc.DTID_ACTUATOR_STATUS, 0, st, 2)


def _servo_run(fc, positions, cmd_units=0.5):
    """A step command of cmd_units to servo 0; positions(t_s, model_rad) is what it reports at 10 Hz."""
    texts = []
    for k in range(400):  # 1 s at 400 Hz
        t_us = k * 2500
        fc.controls[hil.CH_TILT[0]] = cmd_units
        rx = [_servo_status(11, 0, positions(t_us * 1e-6, fc.can._srv_model_rad[0]))] if k % 40 == 0 else []
        fc.can_cycle(rx, t_us)
        texts += [(t_us * 1e-6, t) for t in _texts(fc)]
    return texts


def test_the_servo_monitor_lets_a_slewing_servo_be_and_names_a_stuck_one():
    fc = _armed_fc()
    fc.mode = Mode.AERIAL
    # a servo at its slew rate, a period behind the model: no alarm
    assert not [t for _, t in _servo_run(fc, lambda t, model: model - 0.02) if "stuck" in t]
    fc = _armed_fc()
    fc.mode = Mode.AERIAL
    texts = _servo_run(fc, lambda t, model: 0.0)  # never moves
    stuck = [(t, x) for t, x in texts if "stuck" in x]
    hold = fc.params.SRV_MON_TIME
    # the model leaves the SRV_MON_ERR band within 13 ms; the first report outside it is at
    # 0.1 s, and the first one SRV_MON_TIME (0.25 s) after that is at 0.4 s
    assert hold == 0.25 and stuck and stuck[0][0] == pytest.approx(0.4)
    assert "Servo 0 (node 11) stuck: 0 deg" in stuck[0][1]
    assert fc.failsafe == "servo" and fc.armed and any("Failsafe: tilt servo stuck" in x for _, x in texts)
    fc._arm(False)
    assert fc._arm(True)[0].result == mavlink.MAV_RESULT_DENIED  # not again with a stuck servo
    # the servo reboots: the monitor starts afresh
    fc.can_cycle([_node_status(11, 0), dc.Received(11, dc.DTID_NODE_STATUS, 1, dc.node_status(0), 1)], 1_000_000)
    assert not fc.can.stuck


def test_a_stuck_servo_outranks_the_gcs_failsafe():
    fc = _armed_fc()
    fc.mode = Mode.AERIAL
    fc.failsafe = "gcs"
    fc._servo_stuck(11, 0, 0.3, 0.0, 0)
    assert fc.failsafe == "servo"


def test_killing_a_real_fc_or_an_unstarted_one_is_a_clear_error(tmp_path):
    from hil.targets.base import FcTargetError
    from hil.targets.registry import make_target
    serial = make_target("serial:/dev/ttyACM9,921600", tmp_path)
    with pytest.raises(NotImplementedError, match="serial /dev/ttyACM9"):
        serial.kill()
    loop = make_target("loopback", tmp_path)
    with pytest.raises(FcTargetError, match="not started"):
        loop.kill()
    with pytest.raises(FcTargetError, match="after kill"):
        loop.restart(0)


def test_the_mode_rules_are_a_table_consulted_by_one_function():
    from types import SimpleNamespace
    from ci import modes
    params = ParamStore.defaults()

    def state(mode, armed=True, wheels_failed=False, c=0.0, airborne=False):
        return SimpleNamespace(mode=mode, armed=armed, wheels_failed=wheels_failed, transition_scale=c,
                               airborne=airborne, params=params, servo_stuck=False, gyro_calibrated=True)
    assert set(modes.RULES) == set(Mode)
    assert modes.refusal(state(Mode.IDLE), Mode.DECOUPLED) is None
    assert modes.refusal(state(Mode.AERIAL), Mode.DECOUPLED) == "DECOUPLED: not from AERIAL"
    assert modes.refusal(state(Mode.GROUND, armed=False), Mode.AERIAL) == "AERIAL: arm first"
    assert modes.refusal(state(Mode.DECOUPLED), Mode.TRANSITION) == "TRANSITION: only from GROUND"
    assert modes.refusal(state(Mode.AERIAL, c=0.3), Mode.GROUND) == "GROUND: lower the throttle to idle first"
    assert modes.refusal(state(Mode.GROUND, wheels_failed=True), Mode.GROUND) is None  # staying is allowed
    assert modes.refusal(state(Mode.IDLE, wheels_failed=True), Mode.GROUND) == "GROUND: a wheel driver has failed"
    assert modes.entered_as(Mode.AERIAL) == Mode.TRANSITION
    assert modes.automatic_change(state(Mode.TRANSITION, c=1.0)).target == Mode.AERIAL
    assert modes.automatic_change(state(Mode.TRANSITION, c=0.0, airborne=True)).target == Mode.GROUND
    assert modes.automatic_change(state(Mode.GROUND)) is None
    assert modes.arm_refusal(state(Mode.IDLE)).why == "select a mode other than IDLE first"


def test_every_disarm_path_goes_through_disarm():
    from ci.failsafes import DISARMS
    seen = []
    fc = _armed_fc()
    real = fc.disarm
    fc.disarm = lambda reason, text=None: seen.append(reason) or real(reason, text)
    fc._arm(False)                                   # the pilot
    fc.armed = True
    fc.hil_lost()                                    # nothing left to fly on
    fc.armed = True
    fc._enter(Mode.IDLE)                             # IDLE
    assert seen == ["pilot", "failsafe", "mode"] and set(seen) <= set(DISARMS) and not fc.armed
