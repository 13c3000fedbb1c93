"""The layers (docs/architecture.md): the plant knows no wire, the wire knows no plant."""
import ast
import io
import tokenize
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


# --- the rooms of hil/, no import cycles, sizes, imports inside functions: read with ast, nothing imported ---

PACKAGES = ("hil", "bridges", "sim_server", "devices", "ci")
HIL = ROOT / "hil"
ROOMS = ("record", "inspect", "targets", "gcs", "bench", "plans", "scenario", "campaign", "cli")  # lowest first
NEVER = {"targets": ("gcs", "plans"), "record": ("bench",)}  # said outright, whatever the order of ROOMS
FUNCTIONS = (ast.FunctionDef, ast.AsyncFunctionDef)


def _files(root: Path = ROOT, packages=PACKAGES) -> list[Path]:
    return [p for pkg in packages for p in sorted((root / pkg).rglob("*.py"))]


def _name(path: Path, root: Path = ROOT) -> str:
    """The module's dotted name: pkg/sub/__init__.py is pkg.sub."""
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _resolve(path: Path, node: ast.ImportFrom, root: Path = ROOT) -> str:
    """The absolute module of `from <module> import ...`: level 1 is the file's own package, 2 its parent, ..."""
    if not node.level:
        return node.module
    package = _name(path, root).split(".")
    if path.name != "__init__.py":
        package.pop()  # a module's package is its parent; an __init__.py's is its own
    assert node.level <= len(package), f"{path.relative_to(root)}:{node.lineno}: a relative import beyond the top package"
    return ".".join(package[:len(package) - node.level + 1] + ([node.module] if node.module else []))


def _every_import(path: Path, root: Path = ROOT) -> list[tuple[int, str, str | None]]:
    """(line, module, name) of every import anywhere in the file (in functions, under `if TYPE_CHECKING:`):
    `import m` and importlib.import_module("m") give (line, "m", None); `from m import a, b` gives one per name."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            out += [(node.lineno, _resolve(path, node, root), a.name) for a in node.names]
        elif (isinstance(node, ast.Call) and ast.unparse(node.func) in ("importlib.import_module", "import_module")
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            out.append((node.lineno, node.args[0].value, None))
    return sorted(out, key=lambda imp: imp[0])


def test_no_module_lies_loose_in_hil():
    loose = [f"{p.relative_to(ROOT)}:1: a module in no room (hil/<room>/, ROOMS)" for p in sorted(HIL.rglob("*.py"))
             if not (p.parent == HIL and p.name in ("__init__.py", "__main__.py") or p.relative_to(HIL).parts[0] in ROOMS)]
    assert not loose, f"{len(loose)} modules outside the rooms:\n" + "\n".join(loose)


@pytest.mark.parametrize("room", ROOMS)
def test_a_room_is_a_package_whose_docstring_says_what_it_is_and_may_import(room):
    init = HIL / room / "__init__.py"
    assert init.is_file(), f"hil/{room}/__init__.py: missing: the room {room} does not exist yet"
    doc = ast.get_docstring(ast.parse(init.read_text(), str(init))) or ""
    assert doc.strip() and len(doc.splitlines()) <= 6, \
        f"hil/{room}/__init__.py:1: the docstring must say in 1 to 6 lines what the room is and what it may import " \
        f"(it has {len(doc.splitlines())} lines)"


@pytest.mark.parametrize("room", ROOMS)
def test_a_room_imports_only_the_rooms_below_it(room):
    assert (HIL / room / "__init__.py").is_file(), f"hil/{room}/__init__.py: missing: the room {room} does not exist yet"
    allowed = [r for r in (ROOMS if room == "cli" else ROOMS[:ROOMS.index(room) + 1]) if r not in NEVER.get(room, ())]
    bad = []
    for p in sorted((HIL / room).rglob("*.py")):
        for line, module, name in _every_import(p):
            parts, where = (f"{module}.{name}" if name else module).split("."), f"{p.relative_to(ROOT)}:{line}"
            if parts[0] != "hil":
                continue
            if len(parts) == 1 or module == "hil" and name not in ROOMS:
                what = f"from hil import {name}" if name else "import hil"
                bad.append(f"{where}: `{what}`: through the top package (hil/__init__.py), not a room")
            elif parts[1] not in ROOMS:
                bad.append(f"{where}: imports {'.'.join(parts[:2])}, which is no room")
            elif parts[1] not in allowed:
                bad.append(f"{where}: imports the room {parts[1]}: {room} may import only {', '.join(allowed)}")
    bad = list(dict.fromkeys(bad))  # `from m import a, b` once
    assert not bad, f"hil/{room}: {len(bad)} imports out of bounds:\n" + "\n".join(bad)


def _graph(root: Path = ROOT, packages=PACKAGES) -> dict[str, dict[str, list[str]]]:
    """module -> {module it imports: [file:line, ...]} over every module of the packages. `from a.b import c` goes
    to a.b.c if that is a module, else to a.b. The one relaxation: importing a.b.c runs a/__init__.py and
    a/b/__init__.py too, but adds no edge to them (else every package would be in a cycle with its modules)."""
    files = {_name(p, root): p for p in _files(root, packages)}
    graph = {m: {} for m in files}
    for m, p in files.items():
        for line, module, name in _every_import(p, root):
            to = f"{module}.{name}" if name and f"{module}.{name}" in files else module if module in files else None
            where = f"{p.relative_to(root)}:{line}"
            if to and to != m and where not in graph[m].get(to, ()):  # a module importing itself is no cycle
                graph[m].setdefault(to, []).append(where)
    return graph


def _cycles(graph: dict[str, dict]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's, iterative), each sorted."""
    index, low, on_stack, stack, work, out = {}, {}, set(), [], [], []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        work.append((v, iter(graph[v])))

    for start in graph:
        if start in index:
            continue
        visit(start)
        while work:
            v, edges = work[-1]
            for w in edges:
                if w not in index:
                    visit(w)
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    scc = [stack.pop()]
                    while scc[-1] != v:
                        scc.append(stack.pop())
                    on_stack.difference_update(scc)
                    if len(scc) > 1:
                        out.append(sorted(scc))
    return sorted(out)


def test_no_import_cycles():
    graph = _graph()
    report = [f"a cycle among {len(c)} modules: {', '.join(c)}\n" + "\n".join(
        f"    {a} -> {b}: {', '.join(graph[a][b])}" for a in c for b in sorted(graph[a]) if b in c) for c in _cycles(graph)]
    assert not report, f"{len(report)} import cycles:\n" + "\n".join(report)


def test_the_checker_resolves_relative_imports_and_finds_cycles(tmp_path):
    for f, src in {"p/__init__.py": "", "p/a.py": "from .b import x\n", "p/b.py": "def f():\n    from . import a\n",
                   "p/s/__init__.py": "from .. import a\n", "p/s/d.py": "from .c import y\n",
                   "p/s/c.py": "import importlib\nfrom ..b import x\nif 0:\n    from . import d\nimportlib.import_module('p')\n"}.items():
        (tmp_path / f).parent.mkdir(exist_ok=True)
        (tmp_path / f).write_text(src)
    graph = _graph(tmp_path, ("p",))
    assert graph["p.s"] == {"p.a": ["p/s/__init__.py:1"]} and graph["p.a"] == {"p.b": ["p/a.py:1"]}
    assert graph["p.s.c"] == {"p.b": ["p/s/c.py:2"], "p.s.d": ["p/s/c.py:4"], "p": ["p/s/c.py:5"]}
    assert _cycles(graph) == [["p.a", "p.b"], ["p.s.c", "p.s.d"]]


def _methods(cls: ast.ClassDef) -> int:
    return sum(isinstance(n, FUNCTIONS) for n in cls.body)


def test_no_module_over_500_lines_and_no_class_over_25_methods():
    bad = []
    for p in _files():
        text = p.read_text()
        if (n := len(text.splitlines())) > 500:
            bad.append(f"{p.relative_to(ROOT)}:1: {n} lines (at most 500)")
        bad += [f"{p.relative_to(ROOT)}:{c.lineno}: class {c.name} has {_methods(c)} methods (at most 25)"
                for c in ast.walk(ast.parse(text, str(p))) if isinstance(c, ast.ClassDef) and _methods(c) > 25]
    assert not bad, f"{len(bad)} too big:\n" + "\n".join(bad)


def test_the_bench_has_at_most_20_methods():
    benches = [(p, c) for p in _files(packages=("hil",)) for c in ast.walk(ast.parse(p.read_text(), str(p)))
               if isinstance(c, ast.ClassDef) and c.name == "Bench"]
    assert benches, "hil/: no class Bench"
    bad = [f"{p.relative_to(ROOT)}:{c.lineno}: class Bench has {_methods(c)} methods (at most 20)"
           for p, c in benches if _methods(c) > 20]
    assert not bad, "\n".join(bad)


def test_an_import_inside_a_function_is_a_heavy_optional_one():
    """`import` in a function hides a dependency; allowed only with `# heavy optional: <why>` on its line or above."""
    bad = []
    for p in _files():
        text = p.read_text()
        tree, comments = ast.parse(text, str(p)), {t.start[0]: t.string.lower() for t in tokenize.generate_tokens(
            io.StringIO(text).readline) if t.type == tokenize.COMMENT}  # the comments, which ast drops, by line
        inner = {n for f in ast.walk(tree) if isinstance(f, FUNCTIONS)
                 for n in ast.walk(f) if isinstance(n, (ast.Import, ast.ImportFrom))}
        for n in sorted(inner, key=lambda n: n.lineno):
            if not any("heavy optional" in comments.get(line, "") for line in (n.lineno - 1, n.lineno)):
                names = ", ".join(a.name for a in n.names)
                what = f"import {names}" if isinstance(n, ast.Import) else f"from {_resolve(p, n)} import {names}"
                bad.append(f"{p.relative_to(ROOT)}:{n.lineno}: `{what}` inside a function, with no `# heavy optional` comment")
    assert not bad, f"{len(bad)} imports inside functions:\n" + "\n".join(bad)
