"""Power-consumption scenarios: declarative timelines of phases, run through the normal bench.

A scenario file (fixtures/scenarios/*.yaml, docs/power.md) has a `start` (how the robot is
placed, and how long it is held still for the FC's gyro calibration), a list of `phases` and
the `expect`ations. A phase:

    - name: III
      label: take off and hover above 0.5 m
      mode: AERIAL                 # requested at the phase start (optional)
      arm: true                    # arm at the phase start (optional); disarm: true at its end
      sticks: {throttle: [0.0, 0.8], pitch: 0.2}   # constant, or [from, to] ramped over ramp_s
      ramp_s: 3.0                  # (default: the phase's duration)
      pilot: {altitude_m: [1.0, 0.0]}   # the scripted pilot flies the throttle (and stops drift)
      duration_s: 8.0              # the phase's length, and its timeout when `until` is given
      until: {mode: GROUND}        # or {pitch_deg: [lo, hi], for_s: 1.0}: ends the phase early
    expect:
      mean_power_w: {II: [5, 80], III: [450, 800]}
      order: [II, V, III]          # mean power strictly rising along this list

Everything goes over the real links, as in a plan: modes and arming are COMMAND_LONGs on the
GCS link, sticks are MANUAL_CONTROL. The per-phase figures come from the power model's
samples of every period. Each phase start is a `phase` event in the recording, which is how
`hil replay RUN.mcap` finds the phases again.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from bridges.mavlink_hil import Mode
from sim_server.vehicle import ConfigError

from hil.plans.pilot import GYRO_CAL_S, AltitudePilot

STICKS = ("roll", "pitch", "throttle", "yaw")


@dataclass
class Phase:
    name: str
    duration_s: float
    label: str = ""
    mode: Mode | None = None
    arm: bool = False
    disarm: bool = False
    sticks: dict[str, float | tuple[float, float]] = field(default_factory=dict)
    ramp_s: float | None = None
    pilot_altitude_m: float | tuple[float, float] | None = None
    until_mode: Mode | None = None
    until_pitch_deg: tuple[float, float] | None = None
    until_for_s: float = 0.0


@dataclass
class Scenario:
    name: str
    source: Path
    phases: list[Phase]
    start_pitch_deg: float = 0.0
    start_hold_s: float = GYRO_CAL_S
    start_held: bool = False           # held by a hand until the first arming (upright starts)
    expect_mean_w: dict[str, tuple[float, float]] = field(default_factory=dict)
    expect_order: list[str] = field(default_factory=list)
    description: str = ""


@dataclass
class PhaseResult:
    name: str
    label: str
    mode: str
    t_start_s: float
    duration_s: float
    mean_power_w: float
    peak_power_w: float
    energy_wh: float
    charge_mah: float
    min_voltage_v: float

    def row(self) -> dict[str, Any]:
        return dict(vars(self))


def _num(path: Path, where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(path, where, f"expected a number, got {v!r}")
    return float(v)


def _pair_or_num(path: Path, where: str, v: Any) -> float | tuple[float, float]:
    if isinstance(v, list):
        if len(v) != 2:
            raise ConfigError(path, where, f"expected a number or [from, to], got {v!r}")
        return (_num(path, where + "[0]", v[0]), _num(path, where + "[1]", v[1]))
    return _num(path, where, v)


def _mode(path: Path, where: str, v: Any) -> Mode:
    try:
        return Mode[str(v).upper()]
    except KeyError:
        raise ConfigError(path, where, f"unknown mode {v!r} (one of {', '.join(m.name for m in Mode)})") from None


_PHASE_KEYS = {"name", "label", "mode", "arm", "disarm", "sticks", "ramp_s", "pilot", "duration_s", "until"}


def load_scenario(path: Path | str) -> Scenario:
    """Read and check a scenario file; a mistake is a ConfigError naming the file, field and reason."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(path, "<file>", "not found") from None
    except yaml.YAMLError as exc:
        raise ConfigError(path, "<syntax>", str(exc).replace("\n", " ")) from None
    if not isinstance(raw, dict):
        raise ConfigError(path, "<top>", "expected a mapping with name, start, phases, expect")
    unknown = set(raw) - {"name", "description", "start", "phases", "expect"}
    if unknown:
        raise ConfigError(path, sorted(unknown)[0], "unknown field (expected name, description, start, phases, expect)")
    phases_raw = raw.get("phases")
    if not isinstance(phases_raw, list) or not phases_raw:
        raise ConfigError(path, "phases", "expected a non-empty list")
    phases: list[Phase] = []
    for i, p in enumerate(phases_raw):
        where = f"phases[{i}]"
        if not isinstance(p, dict):
            raise ConfigError(path, where, "expected a mapping")
        bad = set(p) - _PHASE_KEYS
        if bad:
            raise ConfigError(path, f"{where}.{sorted(bad)[0]}", f"unknown field (expected {sorted(_PHASE_KEYS)})")
        if "name" not in p or "duration_s" not in p:
            raise ConfigError(path, where, "a phase needs name and duration_s")
        ph = Phase(name=str(p["name"]), duration_s=_num(path, f"{where}.duration_s", p["duration_s"]),
                   label=str(p.get("label", "")), arm=bool(p.get("arm", False)), disarm=bool(p.get("disarm", False)))
        if ph.duration_s <= 0:
            raise ConfigError(path, f"{where}.duration_s", "must be > 0")
        if "mode" in p:
            ph.mode = _mode(path, f"{where}.mode", p["mode"])
        for k, v in (p.get("sticks") or {}).items():
            if k not in STICKS:
                raise ConfigError(path, f"{where}.sticks.{k}", f"unknown stick (one of {', '.join(STICKS)})")
            ph.sticks[k] = _pair_or_num(path, f"{where}.sticks.{k}", v)
        if "ramp_s" in p:
            ph.ramp_s = _num(path, f"{where}.ramp_s", p["ramp_s"])
        if "pilot" in p:
            pilot = p["pilot"] or {}
            if set(pilot) != {"altitude_m"}:
                raise ConfigError(path, f"{where}.pilot", "expected {altitude_m: height or [from, to]}")
            ph.pilot_altitude_m = _pair_or_num(path, f"{where}.pilot.altitude_m", pilot["altitude_m"])
        until = p.get("until") or {}
        if "mode" in until:
            ph.until_mode = _mode(path, f"{where}.until.mode", until["mode"])
        if "pitch_deg" in until:
            band = until["pitch_deg"]
            if not (isinstance(band, list) and len(band) == 2):
                raise ConfigError(path, f"{where}.until.pitch_deg", "expected [low, high]")
            ph.until_pitch_deg = (_num(path, f"{where}.until.pitch_deg[0]", band[0]),
                                  _num(path, f"{where}.until.pitch_deg[1]", band[1]))
            ph.until_for_s = _num(path, f"{where}.until.for_s", until.get("for_s", 0.0))
        bad_until = set(until) - {"mode", "pitch_deg", "for_s"}
        if bad_until:
            raise ConfigError(path, f"{where}.until.{sorted(bad_until)[0]}", "unknown condition (mode, pitch_deg, for_s)")
        phases.append(ph)
    names = [p.name for p in phases]
    if len(set(names)) != len(names):
        raise ConfigError(path, "phases", f"phase names repeat: {names}")
    start = raw.get("start") or {}
    expect = raw.get("expect") or {}
    sc = Scenario(name=str(raw.get("name", path.stem)), source=path, phases=phases,
                  start_pitch_deg=_num(path, "start.pitch_deg", start.get("pitch_deg", 0.0)),
                  start_hold_s=_num(path, "start.hold_s", start.get("hold_s", GYRO_CAL_S)),
                  start_held=bool(start.get("held", False)), description=str(raw.get("description", "")))
    for k, band in (expect.get("mean_power_w") or {}).items():
        if k not in names:
            raise ConfigError(path, f"expect.mean_power_w.{k}", f"no phase {k!r} (phases: {names})")
        if not (isinstance(band, list) and len(band) == 2):
            raise ConfigError(path, f"expect.mean_power_w.{k}", "expected [low, high] in W")
        sc.expect_mean_w[k] = (_num(path, f"expect.mean_power_w.{k}[0]", band[0]),
                               _num(path, f"expect.mean_power_w.{k}[1]", band[1]))
    for k in expect.get("order") or []:
        if k not in names:
            raise ConfigError(path, "expect.order", f"no phase {k!r} (phases: {names})")
        sc.expect_order.append(str(k))
    return sc


class ScenarioRunner:
    """Drives a started bench through a scenario; collects the power of every period."""

    def __init__(self, bench: Any, scenario: Scenario) -> None:
        self.bench, self.sc = bench, scenario
        self.results: list[PhaseResult] = []
        self.trace: list[tuple[float, float, float, float, float]] = []  # t, W, altitude m, pitch deg, V

    def run(self) -> list[PhaseResult]:
        b, sc, v = self.bench, self.sc, self.bench.vehicle
        b.event("scenario", name=sc.name, source=str(sc.source))
        pitch0 = math.radians(sc.start_pitch_deg)
        if sc.start_held:
            b.hold_at_pitch(pitch0)
        else:
            b.place_at_pitch(pitch0)
        b.run_for(sc.start_hold_s)  # still: the FC calibrates its gyros
        pilot = None
        if any(p.pilot_altitude_m is not None for p in sc.phases):
            pilot = AltitudePilot(hover_throttle=v.get_param("TRANS_T_HOVER"),
                                  angle_max_rad=v.get_param("PILOT_ANGLE_MAX"))
        for ph in sc.phases:
            self.results.append(self._phase(ph, pilot))
        if b.physics.held:  # never armed: let go at the end, so the run ends as it would on a floor
            b.release()
        return self.results

    def _phase(self, ph: Phase, pilot: AltitudePilot | None) -> PhaseResult:
        b, v = self.bench, self.bench.vehicle
        b.event("phase", name=ph.name, label=ph.label)
        sticks = self._sticks(ph, 0.0)
        v.set_sticks(**sticks)
        if ph.mode is not None:
            v.set_mode(ph.mode)
        if ph.arm:
            v.arm()
            if b.physics.held:
                b.release()
        t0 = b.physics.time_s
        e0, q0 = b.plant.power.energy_wh, b.plant.power.consumed_mah
        powers, volts = [], []
        in_band_since: float | None = None
        while (t := b.physics.time_s - t0) < ph.duration_s - 1e-9:
            s = self._sticks(ph, t)
            if ph.pilot_altitude_m is not None and pilot is not None:
                truth = b.plant.ground_truth()
                s.update(pilot.stop_drift(truth))
                s["throttle"] = pilot.throttle(truth, self._value(ph.pilot_altitude_m, t, ph))
            v.set_sticks(**s)
            b.step()
            ps = b.plant.power
            powers.append(ps.total_w)
            volts.append(ps.voltage_v)
            now_s, truth = b.physics.time_s, b.plant.ground_truth()
            pitch_deg = math.degrees(truth.pitch_rad)
            self.trace.append((now_s, ps.total_w, truth.position_m[2], pitch_deg, ps.voltage_v))
            if ph.until_mode is not None and v.mode == ph.until_mode:
                break
            if ph.until_pitch_deg is not None:
                lo, hi = ph.until_pitch_deg
                if lo <= pitch_deg <= hi:
                    in_band_since = now_s if in_band_since is None else in_band_since
                    if now_s - in_band_since >= ph.until_for_s:
                        break
                else:
                    in_band_since = None
        if ph.disarm:
            v.disarm()
        dur = b.physics.time_s - t0
        mode = v.mode.name if v.mode is not None else "?"
        return PhaseResult(ph.name, ph.label, mode, t0, dur, sum(powers) / max(1, len(powers)),
                           max(powers, default=math.nan), b.plant.power.energy_wh - e0,
                           b.plant.power.consumed_mah - q0, min(volts, default=math.nan))

    @staticmethod
    def _value(x: float | tuple[float, float], t: float, ph: Phase) -> float:
        if isinstance(x, tuple):
            ramp = ph.ramp_s or ph.duration_s
            a = min(1.0, t / ramp) if ramp > 0 else 1.0
            return x[0] + a * (x[1] - x[0])
        return x

    def _sticks(self, ph: Phase, t: float) -> dict[str, float]:
        return {k: self._value(x, t, ph) for k, x in ph.sticks.items()}


def check_expectations(sc: Scenario, results: list[PhaseResult]) -> list[str]:
    """What failed, in words (empty: all met)."""
    by = {r.name: r for r in results}
    failures = []
    for name, (lo, hi) in sc.expect_mean_w.items():
        w = by[name].mean_power_w
        if not lo <= w <= hi:
            failures.append(f"phase {name}: mean power {w:.1f} W outside [{lo:g}, {hi:g}] W")
    for a, b in zip(sc.expect_order, sc.expect_order[1:]):
        if not by[a].mean_power_w < by[b].mean_power_w:
            failures.append(f"order: phase {a} ({by[a].mean_power_w:.1f} W) is not below phase {b} "
                            f"({by[b].mean_power_w:.1f} W)")
    return failures


def endurance_min(battery_wh: float, mean_power_w: float) -> float:
    """Minutes a full pack lasts at this mean power (usable energy to the critical voltage)."""
    return battery_wh / mean_power_w * 60.0 if mean_power_w > 0 else math.inf
