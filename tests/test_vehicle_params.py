"""Vehicle file: the paper's figures, checked fields, and the physics/control period contract."""
import re
from pathlib import Path

import mujoco
import pytest

from sim_server import mjcf
from sim_server.physics import DoubleBeePhysics
from sim_server.vehicle import DEFAULT_VEHICLE, ConfigError, load_vehicle


def _variant(tmp_path: Path, pattern: str, replacement: str) -> Path:
    text = DEFAULT_VEHICLE.read_text()
    new, n = re.subn(pattern, replacement, text, count=1, flags=re.M)
    assert n == 1, pattern
    path = tmp_path / "vehicle.toml"
    path.write_text(new)
    return path


def test_paper_figures_and_model_mass():
    p = load_vehicle()
    assert p.vehicle.mass_total_kg == 2.78
    assert p.wheels.radius_m * 2 == pytest.approx(0.12) and p.wheels.width_m == pytest.approx(0.06)
    assert p.wheel_motor.gear_ratio == 30 and p.servo.torque_max_nm == pytest.approx(0.15 * 9.80665, rel=1e-3)
    assert p.propeller.diameter_m == pytest.approx(0.254)
    ph = DoubleBeePhysics(p)
    chassis = mujoco.mj_name2id(ph.model, mujoco.mjtObj.mjOBJ_BODY, mjcf.CHASSIS)
    assert ph.model.body_subtreemass[chassis] == pytest.approx(2.78)


def test_control_period_is_a_whole_number_of_physics_steps():
    p = load_vehicle()
    ph = DoubleBeePhysics(p)
    assert ph.substeps >= 1 and ph.model.opt.timestep <= 0.001
    assert ph.substeps * ph.model.opt.timestep == pytest.approx(1 / p.physics.control_rate_hz, rel=1e-12)


def test_a_period_that_is_not_a_multiple_is_refused(tmp_path):
    path = _variant(tmp_path, r"^timestep_s = .*$", "timestep_s = 0.0007")
    with pytest.raises(ConfigError, match=r"vehicle.toml: physics.control_rate_hz: .*not a whole multiple"):
        load_vehicle(path)


def test_a_step_coarser_than_1khz_is_refused(tmp_path):
    path = _variant(tmp_path, r"^timestep_s = .*$", "timestep_s = 0.00125")
    with pytest.raises(ConfigError, match=r"physics.timestep_s: .*coarser than 1 kHz"):
        load_vehicle(path)


@pytest.mark.parametrize("pattern, replacement, message", [
    (r"^radius_m = .*$", 'radius_m = "big"', r"wheels.radius_m: expected a number"),
    (r"^gear_ratio = .*$", "gear_ratioo = 30.0", r"wheel_motor.gear_ratioo: unknown field"),
    (r"^mass_kg = .*$", "", r"wheels.mass_kg: missing"),
    (r"^size_m = .*$", "size_m = [0.1, 0.2]", r"vehicle.size_m: expected a list of 3"),
    (r"^rate_hz = 50.0.*$", "rate_hz = 70.0", r"sensors.rangefinder.rate_hz: .*does not divide"),
    (r"^\[wheels\]$", "[wheels", r"<syntax>"),
    (r"^wheel_left_node = .*$", "wheel_left_node = 11", r"can: node ids \[11, 12, 11, 14\] are not distinct"),
    (r"^tilt_left_node = .*$", "tilt_left_node = 200", r"can.tilt_left_node: node id 200 outside"),
])
def test_bad_files_give_one_line_naming_file_and_field(tmp_path, pattern, replacement, message):
    path = _variant(tmp_path, pattern, replacement)
    with pytest.raises(ConfigError, match=message) as err:
        load_vehicle(path)
    assert str(path) in str(err.value)


def test_missing_file():
    with pytest.raises(ConfigError, match="nope.toml: <file>: not found"):
        load_vehicle("/tmp/nope.toml")
