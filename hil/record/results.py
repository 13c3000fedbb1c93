"""The test record: measurements with units and limits, one record per plan (OpenHTF style).

Plans produce measurements; report.json, JUnit XML and any later report format consume the
same records, so they cannot disagree.
"""
from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class Measurement:
    name: str
    value: float
    unit: str
    low: float | None = None
    high: float | None = None

    @property
    def passed(self) -> bool:
        if self.value is None or (isinstance(self.value, float) and math.isnan(self.value)):
            return False
        if self.low is not None and self.value < self.low:
            return False
        if self.high is not None and self.value > self.high:
            return False
        return True

    def describe(self) -> str:
        lo = "-inf" if self.low is None else f"{self.low:g}"
        hi = "+inf" if self.high is None else f"{self.high:g}"
        verdict = "PASS" if self.passed else "FAIL"
        return f"{self.name} = {self.value:.4g} {self.unit} in [{lo}, {hi}]: {verdict}"

    def to_json(self) -> dict:
        d = asdict(self)
        d["passed"] = self.passed
        return d

    @classmethod
    def from_json(cls, d: dict) -> "Measurement":
        return cls(d["name"], d["value"], d["unit"], d.get("low"), d.get("high"))


@dataclass
class PlanRecord:
    name: str
    measurements: list[Measurement] = field(default_factory=list)
    error: str | None = None
    outcome: str = "not run"          # passed, failed, error, skipped
    artifacts: dict[str, str] = field(default_factory=dict)
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0

    @property
    def passed(self) -> bool:
        return self.outcome == "passed" and all(m.passed for m in self.measurements)

    def failed_measurements(self) -> list[Measurement]:
        return [m for m in self.measurements if not m.passed]

    def to_json(self) -> dict:
        return {"name": self.name, "passed": self.passed, "outcome": self.outcome, "error": self.error,
                "measurements": [m.to_json() for m in self.measurements], "artifacts": self.artifacts,
                "sim_time_s": self.sim_time_s, "wall_time_s": self.wall_time_s}

    @classmethod
    def from_json(cls, d: dict) -> "PlanRecord":
        """The inverse of to_json: how a pytest-xdist worker's record reaches the controller."""
        return cls(name=d["name"], measurements=[Measurement.from_json(m) for m in d["measurements"]],
                   error=d.get("error"), outcome=d.get("outcome", "not run"), artifacts=dict(d.get("artifacts", {})),
                   sim_time_s=d.get("sim_time_s", 0.0), wall_time_s=d.get("wall_time_s", 0.0))


def write_report(path: Path, records: list[PlanRecord], meta: dict) -> None:
    doc = {"meta": meta, "passed": all(r.passed for r in records), "plans": [r.to_json() for r in records]}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(path)


def write_junit(path: Path, records: list[PlanRecord], suite: str = "hil") -> None:
    """JUnit XML of plan records (one testcase each, measurements as properties), for CI
    systems that read JUnit: pytest's own --junitxml covers a whole run, this one a plan."""
    failures = sum(1 for r in records if r.outcome == "failed" or (r.outcome == "passed" and not r.passed))
    errors = sum(1 for r in records if r.outcome == "error")
    ts = ET.Element("testsuite", name=suite, tests=str(len(records)), failures=str(failures), errors=str(errors),
                    time=f"{sum(r.wall_time_s for r in records):.3f}")
    for r in records:
        tc = ET.SubElement(ts, "testcase", classname=f"test_plans.{r.name.split('::')[0]}", name=r.name,
                           time=f"{r.wall_time_s:.3f}")
        props = ET.SubElement(tc, "properties")
        for m in r.measurements:
            ET.SubElement(props, "property", name=m.name, value=json.dumps(m.to_json()))
        if r.outcome == "error":
            ET.SubElement(tc, "error", message=r.error or "error")
        elif not r.passed and r.outcome != "skipped":
            bad = "; ".join(m.describe() for m in r.failed_measurements())
            ET.SubElement(tc, "failure", message=r.error or bad or r.outcome)
        elif r.outcome == "skipped":
            ET.SubElement(tc, "skipped")
    path.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(ts).write(path, encoding="utf-8", xml_declaration=True)
