"""`hil replay`: a scenario (YAML) or a recorded run (MCAP) through the normal bench, with the
power of every phase: power.csv, power.json, a Fig. 4-like plot in report.html, and an
endurance estimate per mode. Exit code 1 when an expectation fails.

Replaying a recording re-drives its pilot inputs and mode commands, at the sim times they
were sent, through a fresh sim and FC (lockstep, so the same parameters give the same run);
`--param NAME=VALUE` changes an FC parameter and `--vehicle` the vehicle (a battery, say),
and the table shows each phase beside the original.
"""
from __future__ import annotations

import base64
import bisect
import csv
import html
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from bridges.mavlink_hil import Mode
from sim_server.power import usable_energy_wh
from sim_server.stand import StandConfig
from sim_server.vehicle import ConfigError

from hil.bench.bench import Bench, BenchConfig
from hil.record.runfile import iter_messages, read_run
from hil.targets.registry import fc_spec
from hil.scenario.scenario import PhaseResult, ScenarioRunner, check_expectations, endurance_min, load_scenario

FIELDS = ["name", "label", "mode", "t_start_s", "duration_s", "mean_power_w", "peak_power_w", "energy_wh",
          "charge_mah", "min_voltage_v"]


@dataclass
class ReplayResult:
    results: list[PhaseResult]
    failures: list[str]
    out_dir: Path
    endurance_min: dict[str, float]
    usable_wh: float
    original: list[dict] | None = None


def write_outputs(out: Path, title: str, results: list[PhaseResult], trace: list, failures: list[str],
                  endurance: dict[str, float], usable_wh: float, original: list[dict] | None = None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "power.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        for r in results:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.row().items()})
    (out / "power.json").write_text(json.dumps({
        "scenario": title, "phases": [r.row() for r in results], "expectations_failed": failures,
        "endurance_min_by_mode": endurance, "usable_battery_wh": usable_wh,
        "original": original}, indent=2) + "\n")
    png = plot_power(trace, results, title)
    rows = "".join(
        f"<tr><td>{html.escape(r.name)}</td><td>{html.escape(r.label)}</td><td>{r.mode}</td><td>{r.duration_s:.1f}</td>"
        f"<td>{r.mean_power_w:.1f}</td><td>{r.peak_power_w:.1f}</td><td>{r.energy_wh:.3f}</td><td>{r.charge_mah:.1f}</td>"
        f"<td>{r.min_voltage_v:.2f}</td>"
        + (f"<td>{_orig(original, r.name, 'energy_wh')}</td>" if original is not None else "") + "</tr>"
        for r in results)
    head = ("<tr><th>phase</th><th></th><th>mode at end</th><th>s</th><th>mean W</th><th>peak W</th><th>Wh</th>"
            "<th>mAh</th><th>min V</th>" + ("<th>original Wh</th>" if original is not None else "") + "</tr>")
    fails = "".join(f"<li class='fail'>{html.escape(x)}</li>" for x in failures) or "<li class='pass'>all met</li>"
    endur = "".join(f"<li>{m}: {v:.1f} min at the measured mean power</li>" for m, v in endurance.items())
    (out / "report.html").write_text(f"""<!doctype html><html><head><meta charset="utf-8">
<title>{html.escape(title)}: power</title><style>body{{font-family:sans-serif;max-width:1000px;margin:auto}}
table{{border-collapse:collapse}} td,th{{border:1px solid #ccc;padding:2px 8px}} .fail{{color:#b00}} .pass{{color:#070}}
img{{max-width:100%}}</style></head><body><h1>{html.escape(title)}: power per phase</h1>
<table>{head}{rows}</table><h2>Expectations</h2><ul>{fails}</ul>
<h2>Endurance (full pack, {usable_wh:.0f} Wh usable)</h2><ul>{endur}</ul>
<img alt="power, altitude and pitch" src="data:image/png;base64,{base64.b64encode(png).decode()}"/>
</body></html>""")


def _orig(original: list[dict] | None, name: str, key: str) -> str:
    for o in original or []:
        if o["name"] == name:
            return f"{o[key]:.3f}"
    return "-"


def plot_power(trace: list, results: list[PhaseResult], title: str) -> bytes:
    """Stacked electrical power, altitude and pitch over the phases, as the paper's Fig. 4."""
    # heavy optional: matplotlib (not pyplot: no backend or figure manager, files only)
    from matplotlib.figure import Figure
    t = [x[0] for x in trace]
    fig = Figure(figsize=(10, 7), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    fig.suptitle(title)
    axes[0].plot(t, [x[1] for x in trace], lw=0.6)
    axes[0].set_ylabel("electrical power (W)")
    axes[1].plot(t, [x[2] for x in trace], color="C1")
    axes[1].set_ylabel("CG height (m)")
    axes[2].plot(t, [x[3] for x in trace], color="C2")
    axes[2].set_ylabel("pitch θ (deg)")
    axes[2].set_xlabel("sim time (s)")
    for i, r in enumerate(results):
        for ax in axes:
            ax.axvspan(r.t_start_s, r.t_start_s + r.duration_s, color="#eeeeee" if i % 2 else "#ffffff", lw=0)
            ax.axvline(r.t_start_s, color="#999999", lw=0.5)
        axes[0].text(r.t_start_s + 0.2, 1.0, f"{r.name}\n{r.mean_power_w:.0f} W", transform=axes[0].get_xaxis_transform(),
                     va="top", fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return buf.getvalue()


def endurance_by_mode(results: list[PhaseResult], usable_wh: float) -> dict[str, float]:
    """Per mode: a full pack's minutes at the time-weighted mean power of its phases."""
    energy: dict[str, float] = {}
    time: dict[str, float] = {}
    for r in results:
        energy[r.mode] = energy.get(r.mode, 0.0) + r.mean_power_w * r.duration_s
        time[r.mode] = time.get(r.mode, 0.0) + r.duration_s
    return {m: endurance_min(usable_wh, energy[m] / time[m]) for m in energy if time[m] > 0}


def _with_params(fc: str, params: list[str] | tuple[str, ...]) -> str:
    """`--param NAME=VALUE`s on the target spec (hil.targets.registry.fc_spec)."""
    return fc_spec(fc, dict(p.partition("=")[::2] for p in params))


def replay_scenario(path: Path, fc: str = "loopback", out: Path = Path("runs/replay"), seed: int = 1,
                    vehicle: Path | None = None, params: list[str] = (), say: Callable[[str], None] = print) -> ReplayResult:
    sc = load_scenario(path)
    kw = {"vehicle_path": vehicle} if vehicle else {}
    run_dir = out / sc.name
    bench = Bench(BenchConfig(out_dir=run_dir, fc=_with_params(fc, params), seed=seed, plan=f"scenario:{sc.name}", **kw))
    with bench:
        runner = ScenarioRunner(bench, sc)
        results = runner.run()
    usable = usable_energy_wh(bench.params)
    failures = check_expectations(sc, results)
    endurance = endurance_by_mode(results, usable)
    write_outputs(run_dir, sc.name, results, runner.trace, failures, endurance, usable)
    _print_table(results, failures, endurance, usable, say)
    say(f"outputs: {run_dir}/power.csv, power.json, report.html, run.mcap")
    return ReplayResult(results, failures, run_dir, endurance, usable)


def _print_table(results: list[PhaseResult], failures: list[str], endurance: dict[str, float], usable: float,
                 say: Callable[[str], None], original: list[dict] | None = None) -> None:
    hdr = f"{'phase':6} {'mode':10} {'s':>6} {'mean W':>8} {'peak W':>8} {'Wh':>8} {'mAh':>8} {'min V':>6}"
    say(hdr + ("   original Wh  change" if original is not None else ""))
    for r in results:
        line = (f"{r.name:6} {r.mode:10} {r.duration_s:6.1f} {r.mean_power_w:8.1f} {r.peak_power_w:8.1f} "
                f"{r.energy_wh:8.3f} {r.charge_mah:8.1f} {r.min_voltage_v:6.2f}")
        if original is not None:
            o = next((x for x in original if x["name"] == r.name), None)
            if o is not None and o["energy_wh"]:
                line += f"   {o['energy_wh']:11.3f}  {100 * (r.energy_wh / o['energy_wh'] - 1):+6.2f} %"
        say(line)
    for m, v in endurance.items():
        say(f"endurance in {m}: {v:.1f} min on a full pack ({usable:.0f} Wh usable) at the measured mean power")
    for f in failures:
        say(f"EXPECTATION FAILED: {f}")


def phase_stats(t: list[float], power_w: list[float], volt_v: list[float], energy_wh: list[float],
                mah: list[float], phases: list[tuple[float, str, str]], modes: Callable[[float], str],
                dt_s: float) -> list[PhaseResult]:
    """Per-phase figures from per-period power samples; a phase runs to the next one's start."""
    out = []
    bounds = [p[0] for p in phases[1:]] + [t[-1] + dt_s if t else 0.0]
    for (t0, name, label), t1 in zip(phases, bounds):
        idx = [i for i, ti in enumerate(t) if t0 - 1e-9 <= ti < t1 - 1e-9]
        if not idx:
            continue
        p = [power_w[i] for i in idx]
        e_before = energy_wh[idx[0] - 1] if idx[0] > 0 else 0.0
        q_before = mah[idx[0] - 1] if idx[0] > 0 else 0.0
        out.append(PhaseResult(name, label, modes(t[idx[-1]]), t0, len(idx) * dt_s, sum(p) / len(p), max(p),
                               energy_wh[idx[-1]] - e_before, mah[idx[-1]] - q_before,
                               min(volt_v[i] for i in idx)))
    return out


def replay_recording(path: Path, fc: str = "loopback", out: Path = Path("runs/replay"), vehicle: Path | None = None,
                     params: list[str] = (), say: Callable[[str], None] = print, until: str | None = None) -> ReplayResult:
    """Re-drive a recorded run: the ground station's frames, byte for byte, on the sim periods
    they were sent in, and the world events (place, hold, release) at theirs; with `until`, only
    up to the end of that phase."""
    rec = read_run(path)
    meta = rec.metadata.get("run", {})
    schedule = _gcs_schedule(path)
    world = [(e["time_s"], e) for e in rec.events if e.get("event") in ("place", "hold", "release", "stand")]
    phases = [(e["time_s"], e["name"], e.get("label", "")) for e in rec.events if e.get("event") == "phase"]
    if not phases:
        phases = [(0.0, "run", "the whole recording")]
    t_end = float(rec.series("ground_truth", "time_s")[-1]) if len(rec.series("ground_truth", "time_s")) else 0.0
    if until is not None:
        phases, t_end = _until(path, phases, t_end, until)
    kw = {"vehicle_path": vehicle} if vehicle else {}
    name = Path(path).parent.name or "replay"
    bench = Bench(BenchConfig(out_dir=out / name, fc=_with_params(fc, params), seed=int(meta.get("seed", 1)),
                              gcs_client="replayer", plan=f"replay:{meta.get('plan', name)}", **kw))
    bench.vehicle.schedule = schedule  # type: ignore[attr-defined]
    t, pw, vv, ee, qq, trace, modes = [], [], [], [], [], [], []
    with bench:
        i = 0
        while bench.physics.time_s < t_end - 1e-9:
            while i < len(world) and world[i][0] <= bench.physics.time_s + 1e-9:
                _world_event(bench, world[i][1])
                i += 1
            ts = bench.physics.time_s
            bench.step()
            s = bench.plant.power
            t.append(ts), pw.append(s.total_w), vv.append(s.voltage_v), ee.append(s.energy_wh), qq.append(s.consumed_mah)
            modes.append(bench.vehicle.mode)  # type: ignore[attr-defined]
            truth = bench.plant.ground_truth()
            trace.append((ts, s.total_w, truth.position_m[2], math.degrees(truth.pitch_rad), s.voltage_v))
    dt = bench.physics.control_period_s
    # the mode after the period that starts at ti (the replay may not start at time 0)
    mode_at = lambda ti: (modes[max(0, bisect.bisect_right(t, ti + 1e-9) - 1)] or Mode.IDLE).name if modes else "?"
    results = phase_stats(t, pw, vv, ee, qq, phases, mode_at, dt)
    p = rec.columns.get("power", {})
    n = len(p.get("time_s", []))
    if until is not None:  # the original up to where this replay stopped
        n = sum(1 for ti in p.get("time_s", []) if ti < t_end - 1e-9)
    fc_modes = rec.columns.get("fc_state", {})
    orig_mode = lambda ti: _mode_name_at(fc_modes, ti)
    original = [r.row() for r in phase_stats(*(list(p.get(k, []))[:n] for k in (
        "time_s", "total_w", "voltage_v", "energy_wh", "consumed_mah")), phases, orig_mode, dt)]
    usable = usable_energy_wh(bench.params)
    endurance = endurance_by_mode(results, usable)
    write_outputs(out / name, f"replay of {path}", results, trace, [], endurance, usable, original)
    _print_table(results, [], endurance, usable, say, original)
    say(f"outputs: {out / name}/power.csv, power.json, report.html, run.mcap")
    return ReplayResult(results, [], out / name, endurance, usable, original)


def _until(path: Path, phases: list[tuple[float, str, str]], t_end: float,
           until: str) -> tuple[list[tuple[float, str, str]], float]:
    """The phases up to and including `until`, and the time it ends (the next one's start)."""
    names = [name for _, name, _ in phases]
    if until not in names:
        raise ConfigError(path, "--until", f"no phase {until!r} in the recording (it has {', '.join(names)})")
    k = names.index(until)
    return phases[:k + 1], (phases[k + 1][0] if k + 1 < len(phases) else t_end)


def _mode_name_at(fc_state: dict, t: float) -> str:
    ts, ms = fc_state.get("time_s", []), fc_state.get("mode", [])
    last = None
    for ti, m in zip(ts, ms):
        if ti > t:
            break
        last = m
    try:
        return Mode(int(last)).name if last is not None and not math.isnan(last) else "?"
    except ValueError:
        return "?"


def _world_event(bench: Bench, e: dict) -> None:
    kind = e["event"]
    if kind == "place":
        bench.place_at_pitch(e["pitch_rad"])
    elif kind == "hold":
        bench.hold_at_pitch(e["pitch_rad"])
    elif kind == "release":
        bench.release()
    elif kind == "stand" and e.get("phase") == "hold":  # its release and catches follow from the physics
        bench.stand(e["pitch_rad"], StandConfig(e["release_thrust_fraction"], e.get("catch_within_m"),
                                                e["catch_thrust_fraction"]))


def _gcs_schedule(path: Path) -> dict[int, list[bytes]]:
    """The ground station's frames of a recording, by the sim time (us) of the period they went in
    (a cut-off recording: what it has)."""
    out: dict[int, list[bytes]] = {}
    for _, log_time_ns, data in iter_messages(path, ["/gcs/mavlink/tx"]):
        out.setdefault(round(log_time_ns / 1000), []).append(data)
    return out
