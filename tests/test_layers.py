"""The layers (docs/architecture.md): the plant knows no wire, the wire knows no plant."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FORBIDDEN = {"sim_server": ("bridges", "hil", "ci", "devices"), "bridges": ("sim_server", "hil", "ci", "devices")}


def _imports(path: Path) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_a_layer_imports_none_of_the_layers_it_must_not_know(package):
    bad = [f"{p.relative_to(ROOT)}:{line}: imports {mod}"
           for p in sorted((ROOT / package).rglob("*.py"))
           for line, mod in _imports(p) if mod.split(".")[0] in FORBIDDEN[package]]
    assert not bad, "\n".join(bad)


def test_the_vehicle_files_output_map_is_the_emulated_fcs_order_and_fills_the_plant_controls():
    from bridges import mavlink_hil as hil
    from sim_server.actuators import PlantControls
    from sim_server.vehicle import load_vehicle
    outputs = load_vehicle().outputs
    c = [0.0] * 16
    for (a, b), (u, v) in zip((hil.CH_THRUST, hil.CH_TILT, hil.CH_WHEEL), ((0.1, 0.2), (-0.3, 0.4), (0.5, -0.6))):
        c[a], c[b] = u, v
    assert outputs.plant_controls(c) == PlantControls(throttle=(0.1, 0.2), tilt_units=(-0.3, 0.4), wheel_duty=(0.5, -0.6))


def test_an_output_map_takes_ranges_signs_and_missing_actuators():
    from sim_server.actuators import OutputMap, PlantControls
    m = OutputMap.from_table({"thrust_left": {"index": 3, "range": [1000, 2000]},
                              "tilt_right": {"index": 0, "range": [-0.5, 0.5], "sign": -1},
                              "wheel_left": {"index": 7, "range": [1.0, -1.0]}})
    c = [0.0] * 16
    c[3], c[0], c[7] = 1500.0, 0.25, 0.4
    # thrust 1500 of 1000..2000 is half; the tilt's 0.25 of +-0.5 is half a throw, reversed;
    # a range given high to low reverses too; the unmapped actuators rest
    assert m.plant_controls(c) == PlantControls(throttle=(0.5, 0.0), tilt_units=(0.0, -0.5), wheel_duty=(-0.4, 0.0))
    c[3], c[0] = 2600.0, 2.0  # saturated at the ends of the unit range
    assert m.plant_controls(c).throttle[0] == 1.0 and m.plant_controls(c).tilt_units[1] == -1.0


def test_a_bad_output_map_names_the_file_and_the_field(tmp_path):
    from sim_server.vehicle import ConfigError, load_outputs
    cases = {
        'tilt_left = { index = 40, range = [-1, 1] }': "outputs.tilt_left.index: expected an output number 0..31, got 40",
        'tilt_left = { index = 1, range = [1, 1] }': "outputs.tilt_left.range: expected two different numbers",
        'thrust_left = { index = 1, range = [0, 1], sign = -1 }': "outputs.thrust_left.sign: a propeller's throttle",
        'rotor_left = { index = 1, range = [0, 1] }': "outputs.rotor_left: unknown actuator",
        'tilt_left = { index = 1, range = [-1, 1], gain = 2 }': "outputs.tilt_left.gain: unknown field",
        'tilt_left = { index = 1, range = [-1, 1] }\ntilt_right = { index = 1, range = [-1, 1] }':
            "outputs.tilt_right.index: output 1 already drives tilt_left",
    }
    for i, (body, msg) in enumerate(cases.items()):
        p = tmp_path / f"map{i}.toml"
        p.write_text("[outputs]\n" + body + "\n")
        with pytest.raises(ConfigError) as exc:
            load_outputs(p)
        assert str(exc.value).startswith(f"{p}: {msg}"), str(exc.value)


def test_fresh_measurements_map_to_the_hil_sensor_bits():
    from bridges import mavlink_hil as hil
    from sim_server.faults import MEASUREMENTS
    assert hil.fields_updated(MEASUREMENTS) == hil.FIELDS_ALL_SIM
    assert hil.fields_updated(MEASUREMENTS - {"accel", "gyro"}) == hil.FIELDS_ALL_SIM & ~0x3F
    assert hil.fields_updated(MEASUREMENTS - {"abs_pressure", "pressure_alt"}) == \
        hil.FIELDS_ALL_SIM & ~(hil.FIELD_ABS_PRESSURE | hil.FIELD_PRESSURE_ALT)
    assert hil.fields_updated(frozenset()) == 0
    with pytest.raises(ValueError, match="unknown measurement 'airspeed'"):
        hil.fields_updated({"airspeed"})
