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


def test_the_channel_map_fills_the_plant_controls():
    from bridges import mavlink_hil as hil
    from hil.actuation import plant_controls
    from sim_server.actuators import PlantControls
    c = [0.0] * 16
    for (a, b), (u, v) in zip((hil.CH_THRUST, hil.CH_TILT, hil.CH_WHEEL), ((0.1, 0.2), (-0.3, 0.4), (0.5, -0.6))):
        c[a], c[b] = u, v
    assert plant_controls(c) == PlantControls(throttle=(0.1, 0.2), tilt_units=(-0.3, 0.4), wheel_duty=(0.5, -0.6))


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
