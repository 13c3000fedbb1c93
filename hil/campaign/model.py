"""A campaign's data: the campaign file loaded and checked (plans, seeds, variants, the FC
target), its runs, and the statistics of their records (Wilson intervals, quantiles, the worst
run), as campaign.json and campaign.csv hold them. No Ray here: hil.campaign.runner runs them.
"""
from __future__ import annotations

import csv
import itertools
import json
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import yaml

from ci.params import PARAM_DEFS
from sim_server.vehicle import DEFAULT_VEHICLE, ConfigError, read_toml, vehicle_from_table

from hil.bench.faults import fault_from_spec
from hil.plans.files import resolve_plans
from hil.targets.base import FIRMWARE_PARAM, FcTargetError
from hil.targets.loopback import LoopbackFc
from hil.targets.registry import make_target

KNOWN_FIELDS = {"name", "plans", "seeds", "variants", "min_pass_rate", "fc"}
VARIANT_FIELDS = {"vehicle", "params", "faults"}


class CampaignError(ValueError):
    """A wrong campaign file; one line naming the file and the field."""

    def __init__(self, path: Path | str, field_name: str, reason: str) -> None:
        super().__init__(f"{path}: {field_name}: {reason}")


@dataclass(frozen=True)
class Variant:
    name: str
    vehicle: dict[str, Any] = field(default_factory=dict)   # dotted vehicle-file field -> value
    params: dict[str, float] = field(default_factory=dict)  # FC parameter -> value
    faults: tuple[dict, ...] = ()                            # fault specs (hil.bench.faults.fault_from_spec)


@dataclass(frozen=True)
class RunSpec:
    plan: str        # plan file
    seed: int
    variant: str

    @property
    def plan_name(self) -> str:
        return Path(self.plan).stem.removeprefix("test_")

    @property
    def key(self) -> str:
        return f"{self.variant}/{self.plan_name}/seed-{self.seed}"


@dataclass(frozen=True)
class Campaign:
    source: Path
    name: str
    plans: tuple[str, ...]
    seeds: tuple[int, ...]
    variants: tuple[Variant, ...]
    min_pass_rate: float | None = None
    fc: str = "loopback"

    def runs(self) -> list[RunSpec]:
        """The product, seed-major, so the first results cover every plan and variant early."""
        return [RunSpec(p, s, v.name) for s, v, p in itertools.product(self.seeds, self.variants, self.plans)]

    def variant(self, name: str) -> Variant:
        return next(v for v in self.variants if v.name == name)


def _seeds(path: Path, value: Any) -> tuple[int, ...]:
    if isinstance(value, list) and value and all(isinstance(s, int) and not isinstance(s, bool) for s in value):
        return tuple(value)
    if isinstance(value, dict) and set(value) == {"from", "to"} and all(isinstance(value[k], int) for k in value):
        if value["to"] < value["from"]:
            raise CampaignError(path, "seeds", f"empty range {value['from']}..{value['to']}")
        return tuple(range(value["from"], value["to"] + 1))
    raise CampaignError(path, "seeds", f"expected a list of integers or {{from: A, to: B}}, got {value!r}")


def parse_seed_range(text: str) -> tuple[int, ...]:
    """`--seeds A-B` (or one seed `A`)."""
    a, _, b = text.partition("-")
    try:
        lo, hi = int(a), int(b or a)
    except ValueError:
        raise ValueError(f"--seeds {text!r}: expected A-B, such as 1-4") from None
    if hi < lo:
        raise ValueError(f"--seeds {text!r}: empty range")
    return tuple(range(lo, hi + 1))


def vehicle_overrides(base: dict, overrides: dict[str, Any], where: str) -> dict:
    """The vehicle file's tables with dotted fields replaced; a field the file lacks is a
    KeyError(field, reason), so a typo never runs as the nominal vehicle."""
    out = json.loads(json.dumps(base))  # a deep copy of plain TOML data
    for dotted, value in overrides.items():
        node = out
        parts = dotted.split(".")
        for i, part in enumerate(parts[:-1]):
            if not isinstance(node.get(part), dict):
                raise KeyError(f"{where}.{dotted}", f"the vehicle file has no table {'.'.join(parts[:i + 1])!r}")
            node = node[part]
        if parts[-1] not in node:
            raise KeyError(f"{where}.{dotted}", f"the vehicle file has no field {dotted!r}")
        node[parts[-1]] = value
    return out


def load_campaign(path: str | Path, plans: str | None = None, seeds: str | None = None) -> Campaign:
    """Load and check a campaign file; `plans` (names or patterns, comma-separated) and `seeds`
    (`A-B`) narrow it."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise CampaignError(path, "<file>", "not found") from None
    except yaml.YAMLError as exc:
        raise CampaignError(path, "<syntax>", " ".join(str(exc).split())) from None
    if not isinstance(raw, dict):
        raise CampaignError(path, "<file>", "expected a mapping of plans, seeds and variants")
    for key in raw:
        if key not in KNOWN_FIELDS:
            raise CampaignError(path, str(key), f"unknown field (expected one of {sorted(KNOWN_FIELDS)})")
    for key in ("plans", "seeds", "variants"):
        if key not in raw:
            raise CampaignError(path, key, "missing")
    patterns = raw["plans"]
    if not isinstance(patterns, list) or not patterns or not all(isinstance(p, str) for p in patterns):
        raise CampaignError(path, "plans", f"expected a list of plan names or patterns, got {patterns!r}")
    files: list[str] = []
    for pattern in patterns:
        try:
            files += [f for f in resolve_plans(pattern) if f not in files]
        except SystemExit as exc:
            raise CampaignError(path, "plans", str(exc).removeprefix("hil run: ")) from None
    if plans is not None:  # --plans narrows the file's plans, it does not add any
        try:  # names or patterns, comma-separated, as --seeds takes a range
            wanted = {Path(f).resolve() for one in plans.split(",") if one.strip() for f in resolve_plans(one.strip())}
        except SystemExit as exc:
            raise CampaignError(path, "--plans", str(exc).removeprefix("hil run: ")) from None
        files = [f for f in files if Path(f).resolve() in wanted]
        if not files:
            raise CampaignError(path, "--plans", f"{plans!r} matches none of the campaign's plans")
    seed_list = _seeds(path, raw["seeds"]) if seeds is None else parse_seed_range(seeds)
    if not isinstance(raw["variants"], dict) or not raw["variants"]:
        raise CampaignError(path, "variants", "expected a mapping of variant names to overrides")
    fc = raw.get("fc", "loopback")
    if not isinstance(fc, str):
        raise CampaignError(path, "fc", f"expected a flight controller target such as px4-sitl, got {fc!r}")
    try:
        target = make_target(fc, Path(tempfile.gettempdir()))  # its own options checked; nothing started
    except FcTargetError as exc:
        raise CampaignError(path, "fc", str(exc)) from None
    if not target.lockstep:
        raise CampaignError(path, "fc", f"{fc!r} runs on the wall clock: a campaign's runs must be repeatable "
                                        f"(lockstep targets: loopback, ardupilot-sitl, px4-sitl)")
    emulated = isinstance(target, LoopbackFc)  # its parameters are known here (ci/params.py)
    base = read_toml(DEFAULT_VEHICLE)
    variants = []
    for name, body in raw["variants"].items():
        where = f"variants.{name}"
        body = body or {}
        if not isinstance(body, dict):
            raise CampaignError(path, where, f"expected vehicle: and params: overrides, got {body!r}")
        for key in body:
            if key not in VARIANT_FIELDS:
                raise CampaignError(path, f"{where}.{key}", f"unknown field (expected one of {sorted(VARIANT_FIELDS)})")
        vehicle = body.get("vehicle") or {}
        params = body.get("params") or {}
        for key, table in (("vehicle", vehicle), ("params", params)):
            if not isinstance(table, dict):
                raise CampaignError(path, f"{where}.{key}", f"expected a mapping of fields to values, got {table!r}")
        try:
            table = vehicle_overrides(base, vehicle, f"{where}.vehicle")
        except KeyError as exc:
            raise CampaignError(path, *exc.args) from None  # (field, reason)
        try:
            vehicle_from_table(table, Path(f"{path}: {where}"))  # every check the vehicle loader makes
        except ConfigError as exc:
            raise CampaignError(path, f"{where}.vehicle: {exc.field_name}", exc.reason) from None
        for pname, value in params.items():
            if emulated and pname not in PARAM_DEFS:
                raise CampaignError(path, f"{where}.params.{pname}", "unknown FC parameter (docs/firmware-contract.md)")
            if not emulated and not FIRMWARE_PARAM.fullmatch(str(pname)):
                raise CampaignError(path, f"{where}.params.{pname}", "not a firmware parameter name (upper case, "
                                                                      "at most 16)")
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise CampaignError(path, f"{where}.params.{pname}", f"expected a finite number, got {value!r}")
        faults = body.get("faults") or []
        if not isinstance(faults, list):
            raise CampaignError(path, f"{where}.faults", f"expected a list of faults, got {faults!r}")
        for i, spec in enumerate(faults):
            try:
                fault_from_spec(spec)
            except ValueError as exc:
                raise CampaignError(path, f"{where}.faults[{i}]", str(exc)) from None
        variants.append(Variant(str(name), dict(vehicle), {k: float(v) for k, v in params.items()}, tuple(faults)))
    rate = raw.get("min_pass_rate")
    if rate is not None and (isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0.0 <= rate <= 1.0):
        raise CampaignError(path, "min_pass_rate", f"expected a number in 0..1, got {rate!r}")
    return Campaign(path, str(raw.get("name", path.stem)), tuple(files), seed_list, tuple(variants),
                    None if rate is None else float(rate), fc)


# --- statistics ----------------------------------------------------------------------------
def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a pass rate k/n (95 % by default)."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, centre - half), min(1.0, centre + half))


def quantile(xs: list[float], q: float) -> float:
    """Linear interpolation between closest ranks (numpy's default)."""
    if not xs:
        return math.nan
    s = sorted(xs)
    pos = q * (len(s) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def margin(m: dict) -> float:
    """How far a measurement is inside its limits, in units of its band (or of its one limit);
    negative outside."""
    v, lo, hi = m["value"], m.get("low"), m.get("high")
    lo = -math.inf if lo is None else lo
    hi = math.inf if hi is None else hi
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return -math.inf
    if math.isfinite(lo) and math.isfinite(hi):
        return min(v - lo, hi - v) / max(hi - lo, 1e-12)
    limit = lo if math.isfinite(lo) else hi
    if not math.isfinite(limit):
        return math.inf
    return (v - lo if math.isfinite(lo) else hi - v) / max(abs(limit), 1e-12)


def worst(records: Iterable[dict]) -> dict | None:
    """The run closest to failing (or furthest past): failed runs first, then the smallest margin."""
    def score(r: dict) -> tuple:
        ms = [margin(m) for m in r["measurements"]] or [-math.inf if not r["passed"] else math.inf]
        return (r["passed"], min(ms), r["seed"])
    rs = list(records)
    return min(rs, key=score) if rs else None


def summarise(records: list[dict]) -> list[dict]:
    """Per plan and variant: pass rate, Wilson interval, per measurement statistics, worst seed."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in records:
        if not r.get("skipped"):
            groups.setdefault((r["plan"], r["variant"]), []).append(r)
    out = []
    for (plan, variant), rs in groups.items():
        k, n = sum(r["passed"] for r in rs), len(rs)
        lo, hi = wilson(k, n)
        meas: dict[str, list[dict]] = {}
        for r in rs:
            for m in r["measurements"]:
                meas.setdefault(m["name"], []).append({**m, "seed": r["seed"]})
        stats = []
        for name, ms in meas.items():
            vals = [m["value"] for m in ms if m["value"] is not None and math.isfinite(m["value"])]
            stats.append({"name": name, "unit": ms[0].get("unit", ""), "low": ms[0].get("low"),
                          "high": ms[0].get("high"), "n": len(ms), "min": min(vals, default=math.nan),
                          "p5": quantile(vals, 0.05), "p50": quantile(vals, 0.5), "p95": quantile(vals, 0.95),
                          "max": max(vals, default=math.nan),
                          "within": sum(bool(m.get("passed")) for m in ms) / len(ms),
                          "values": [(m["seed"], m["value"]) for m in ms]})
        w = worst(rs)
        out.append({"plan": plan, "variant": variant, "runs": n, "passed": k, "pass_rate": k / n,
                    "wilson95": [lo, hi], "measurements": stats,
                    "worst": None if w is None else {"seed": w["seed"], "passed": w["passed"], "dir": w["dir"],
                                                     "recording": w.get("recording"), "error": w.get("error")}})
    return out


def write_csv(records: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "plan", "variant", "seed", "passed", "measurement", "value", "unit", "low", "high",
                    "within"])
        for r in records:
            for m in r["measurements"] or [{}]:
                w.writerow([r["key"], r["plan"], r["variant"], r["seed"], int(r["passed"]), m.get("name", ""),
                            m.get("value", ""), m.get("unit", ""), m.get("low", ""), m.get("high", ""),
                            "" if not m else int(bool(m.get("passed")))])
