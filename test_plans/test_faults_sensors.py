"""Sensor faults while balancing in ground mode (injected in the sim, docs/faults.md): the FC
must report a silent or stuck sensor within its documented time, disarm when its IMU is
lost, and keep balancing through the faults it can live with. Detection times come from
the FC's own STATUSTEXT; the robot's state from sim ground truth."""
import pytest

from hil import SensorFault, period_s, pitch_deg, stand_up_and_arm

pytestmark = pytest.mark.hil


def _detect(bench, vehicle, text, timeout_s):
    n = len(vehicle.status_texts)
    return bench.run_until(lambda: any(text in t for t in vehicle.status_texts[n:]), timeout_s, f"STATUSTEXT {text!r}")


def test_faults_sensors(bench, vehicle, measure):
    stand_up_and_arm(bench, vehicle)
    bench.run_for(2.0)
    period = period_s(bench)
    timeout_s = vehicle.get_param("FS_SENS_TIMEOUT")
    stuck_n = vehicle.get_param("FS_STUCK_SAMPLES")
    pitch = lambda b: abs(pitch_deg(b))

    fault = bench.inject(SensorFault("range", "off"))
    t = _detect(bench, vehicle, "Sensor lost: range", timeout_s + 0.5)
    measure("range_off_detected_s", t, "s", low=timeout_s - 0.02, high=timeout_s + 0.02 + 2 * period)
    bench.end_fault(fault)
    measure("range_back_detected_s", _detect(bench, vehicle, "Sensor back: range", 0.5), "s", high=0.05)

    fault = bench.inject(SensorFault("baro", "stuck"))
    measure("baro_stuck_detected_s", _detect(bench, vehicle, "Sensor lost: baro", 1.0), "s",
            high=(stuck_n + 1) * period)
    bench.end_fault(fault)
    _detect(bench, vehicle, "Sensor back: baro", 0.5)

    bias = bench.inject(SensorFault("mag", "bias", 0.3))          # gauss: a magnet near the Cube
    noise = bench.inject(SensorFault("imu", "noise", 0.02))       # rad/s and m/s^2 of extra noise
    tr = bench.run_for(4.0, probe=pitch)
    measure("max_pitch_with_mag_bias_and_imu_noise_deg", max(p for _, p in tr), "deg", high=5.0)
    bench.end_fault(bias)
    bench.end_fault(noise)
    bench.run_for(1.0)
    assert vehicle.armed

    bench.inject(SensorFault("imu", "stuck"))
    t = _detect(bench, vehicle, "IMU lost, disarming", 1.0)
    measure("imu_stuck_disarm_s", t, "s", high=(stuck_n + 1) * period)
    bench.run_for(0.1)
    measure("armed_after_imu_lost", float(vehicle.armed), "1", high=0.0)
