"""The plan API's contract (issue 13): plans import only `hil`, the standard library and pytest.

Every test_plans/*.py is parsed, not imported, so a plan that breaks the rule fails here by
file, line and import, without a bench. `hil` means the package's own names (hil/plans/plan.py,
re-exported by hil/__init__.py), not its inner modules: `from hil.plans.pilot import ...` is refused
too, so what plans use stays in one place.
"""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

import hil

ROOT = Path(__file__).resolve().parents[1]
PLANS = sorted((ROOT / "test_plans").glob("*.py"))
ALLOWED = {"hil", "hil.plans.plan", "pytest"}   # besides the standard library


def allowed(module: str) -> bool:
    return module in ALLOWED or module.split(".")[0] in sys.stdlib_module_names


def plan_import_violations(source: str, filename: str) -> list[str]:
    """`file:line: import` for every import a plan may not make (nested and dynamic ones too)."""
    bad = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = ["." * node.level + (node.module or "")]
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and ast.unparse(node.func) in ("__import__", "importlib.import_module", "import_module")):
            names = [node.args[0].value]
        else:
            continue
        bad += [f"{filename}:{node.lineno}: {ast.unparse(node)}" for n in names if n.startswith(".") or not allowed(n)]
    return bad


def test_there_are_plans():
    assert len(PLANS) >= 13, PLANS


@pytest.mark.parametrize("plan", PLANS, ids=lambda p: p.name)
def test_plan_imports_only_hil_stdlib_and_pytest(plan):
    bad = plan_import_violations(plan.read_text(), str(plan.relative_to(ROOT)))
    assert not bad, ("plans import only hil, the standard library and pytest; import these from hil "
                     "(hil/plans/plan.py) instead:\n  " + "\n  ".join(bad))


def test_the_check_names_the_file_and_the_import():
    src = ("import math\nimport pytest\nfrom hil import Mode, truth\nfrom hil.plans.plan import time_s\n"
           "from bridges.mavlink_hil import Mode\nimport pymavlink.dialects.v20.common as mavlink\n"
           "from hil.plans.pilot import stand_up_and_arm\nfrom . import helpers\n"
           "def test_x():\n    from sim_server.physics import GroundTruth\n"
           "    importlib.import_module('ci.fc')\n")
    assert plan_import_violations(src, "test_plans/test_x.py") == [
        "test_plans/test_x.py:5: from bridges.mavlink_hil import Mode",
        "test_plans/test_x.py:6: import pymavlink.dialects.v20.common as mavlink",
        "test_plans/test_x.py:7: from hil.plans.pilot import stand_up_and_arm",
        "test_plans/test_x.py:8: from . import helpers",
        "test_plans/test_x.py:10: from sim_server.physics import GroundTruth",
        "test_plans/test_x.py:11: importlib.import_module('ci.fc')",
    ]


def test_hil_exports_the_plan_api():
    import hil.plans.plan
    assert hil.__all__ == hil.plans.plan.__all__
    for name in hil.__all__:
        assert getattr(hil, name) is getattr(hil.plans.plan, name), name
    with pytest.raises(AttributeError, match="no attribute 'bridges'"):
        hil.bridges  # noqa: B018


def test_mavlink_names_are_the_dialects():
    from pymavlink.dialects.v20 import common as mavlink
    for member in hil.MavResult:
        assert member == getattr(mavlink, f"MAV_RESULT_{member.name}"), member
    for member in hil.MavCmd:
        assert member == getattr(mavlink, f"MAV_CMD_{member.name}"), member


def test_import_hil_loads_neither_the_sim_nor_the_wire():
    code = ("import sys, hil; heavy = [m for m in ('mujoco', 'pymavlink', 'numpy', 'bridges', 'sim_server', 'hil.plans.plan')"
            " if m in sys.modules]; assert not heavy, heavy; "
            "from hil import Mode, truth, stand_up_and_arm; assert 'mujoco' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
