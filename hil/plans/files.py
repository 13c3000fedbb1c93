"""Plans by name or pattern, as `hil run` and a campaign file give them: looked up here, then in
the project's test_plans/ (so `hil run` works from any folder)."""
from __future__ import annotations

from pathlib import Path

PLAN_DIR = Path("test_plans")
PROJECT_PLANS = Path(__file__).resolve().parents[2] / "test_plans"  # when run from elsewhere


def resolve_plan(arg: str) -> str:
    """A plan by path or by name: test_plans/ground_recovery, ground_recovery, or a file;
    looked up here, then in the project (so `hil run` works from any folder)."""
    looked: list[str] = []
    for root in (Path("."), PROJECT_PLANS.parent):
        p = root / arg
        base = p.parent if Path(arg).parent != Path(".") else root / PLAN_DIR
        candidates = [p, p.with_suffix(".py"), base / f"test_{p.name}.py", base / f"{p.name}.py"]
        for c in candidates:
            if c.exists():
                return str(c)
        looked += [str(c) for c in candidates]
    raise SystemExit(f"hil run: no plan {arg!r} (looked for {', '.join(looked)})")


def resolve_plans(arg: str) -> list[str]:
    """A plan, or a pattern of plan names: test_plans/faults_* is every test_faults_*.py."""
    if not any(c in arg for c in "*?["):
        return [resolve_plan(arg)]
    p = Path(arg)
    for root in (Path("."), PROJECT_PLANS.parent):
        base = root / (p.parent if str(p.parent) != "." else PLAN_DIR)
        found = sorted(str(c) for c in base.glob(f"test_{p.name}.py")) + sorted(str(c) for c in base.glob(p.name))
        if found:
            return sorted(set(found))
    raise SystemExit(f"hil run: no plan matches {arg!r}")
