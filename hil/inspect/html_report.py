"""report.html: one self-contained page per run, one section per plan.

Each section has the plan's measurement table (value, unit, limits, verdict) and a PNG of
its key traces, read back from the plan's run.mcap: pitch (truth, the FC's estimate, its
set-point), the axle's tilt (roll), thrust and tilt, wheel torque, altitude. Modes shade the background.
Every measurement taken in sim time is drawn where it was taken, on the axis of its unit,
with its allowed range as a bar, so a failure shows where and by how much. Images are
embedded (base64), so the file can be mailed or attached to a CI run as it is.
"""
from __future__ import annotations

import base64
import html
import io
import json
import math
from pathlib import Path

import numpy as np

from bridges.can.dronecan_codec import type_name

from hil.record.runfile import RunData, axle_tilt_deg, iter_messages, mode_names, read_run

MODE_COLORS = {0: "#eeeeee", 1: "#d8ecd8", 2: "#d8e4f4", 3: "#f6e6c8", 4: "#f4d8d8"}
MODE_NAMES = {0: "IDLE", 1: "GROUND", 2: "DECOUPLED", 3: "TRANSITION", 4: "AERIAL"}
TRACES = "traces.png"   # a run's plot, beside its run.mcap
# which axis a measurement's unit is drawn on
_UNIT_AXIS = {"deg": 0, "m": 3}


def plot_run(run: RunData, title: str) -> bytes:
    """The key traces of one run as a PNG."""
    # heavy optional: matplotlib (not pyplot: no backend or figure manager, files only)
    from matplotlib.figure import Figure

    gt = run.columns.get("ground_truth", {})
    t = gt.get("time_s", np.empty(0))
    fig = Figure(figsize=(10, 9), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    fig.suptitle(title)
    ax_att, ax_act, ax_whl, ax_alt = axes
    if len(t):
        ax_att.plot(t, np.degrees(gt["pitch_rad"]), label="pitch θ, truth", color="C0")
        # not Euler roll, which jumps by 180 deg near pitch +-90 deg (lying down, decoupled mode)
        ax_att.plot(t, axle_tilt_deg(gt["quat_wxyz"]), label="axle tilt (roll), left wheel up, truth", color="C1",
                    lw=0.8)
        for i, side in enumerate(("left", "right")):
            ax_act.plot(t, gt["thrust_n"][:, i], label=f"thrust {side} (N)", color=f"C{i}")
        ax_tilt = ax_act.twinx()
        for i, side in enumerate(("left", "right")):
            ax_tilt.plot(t, np.degrees(gt["tilt_rad"][:, i]), label=f"tilt {side} (deg)", color=f"C{i + 2}", lw=0.8)
        ax_tilt.set_ylabel("tilt (deg)")
        ax_tilt.legend(loc="upper right", fontsize=7)
        for i, side in enumerate(("left", "right")):
            ax_whl.plot(t, gt["wheel_torque_nm"][:, i], label=f"wheel torque {side}", color=f"C{i}", lw=0.8)
        ax_alt.plot(t, gt["position_m"][:, 2], label="chassis CG height, truth", color="C0")
    fc = run.columns.get("fc_state", {})
    if len(fc.get("time_s", ())):
        ax_att.plot(fc["time_s"], np.degrees(fc["theta_rad"]), label="pitch θ, FC estimate", color="C2", lw=0.8,
                    ls="--")
        _shade_modes(axes, fc["time_s"], fc["mode"], t[-1] if len(t) else fc["time_s"][-1], mode_names(run))
    sp = run.columns.get("setpoints", {})
    if len(sp.get("time_s", ())):
        ax_att.step(sp["time_s"], np.degrees(sp["theta_rad"]), where="post", label="pitch θ, FC set-point",
                    color="k", lw=0.8, ls=":")
    faults = [e for e in run.events if e.get("event") == "fault"]
    span = (t[-1] - t[0]) if len(t) > 1 else 1.0
    last_label = -math.inf
    for e in faults:  # injected faults: a red dashed line on every axis, named on the top one where it fits
        for ax in axes:
            ax.axvline(e["time_s"], color="red", ls="--", lw=0.8)
        if e["time_s"] - last_label < 0.03 * span:
            continue
        last_label = e["time_s"]
        label = e.get("sensor") or e.get("link") or e.get("target", "fault")
        ax_att.annotate(f"fault: {label} {e.get('kind', '')}".strip(), (e["time_s"], 0.02),
                        xycoords=("data", "axes fraction"), fontsize=6, color="red", rotation=90, va="bottom")
    for e in (e for e in run.events if e.get("event") == "stand"):  # the take-off stand holds, lets go, catches
        for ax in axes:
            ax.axvline(e["time_s"], color="grey", ls=":", lw=0.8)
        ax_att.annotate(f"stand: {e.get('phase', '')}", (e["time_s"], 0.98), xycoords=("data", "axes fraction"),
                        fontsize=6, color="grey", rotation=90, va="top")
    measured = [e for e in run.events if e.get("event") == "measurement"]
    for k, e in enumerate(measured, start=1):  # numbered as in the table
        if e.get("unit") not in _UNIT_AXIS:
            continue
        ax = axes[_UNIT_AXIS[e["unit"]]]
        lo = e.get("low") if e.get("low") is not None else -np.inf
        hi = e.get("high") if e.get("high") is not None else np.inf
        ymin, ymax = ax.get_ylim()
        bar_lo, bar_hi = max(lo, ymin), min(hi, ymax)
        color = "green" if e.get("passed") else "red"
        ax.vlines(e["time_s"], bar_lo, bar_hi, colors=color, alpha=0.35, lw=6)
        ax.plot([e["time_s"]], [e["value"]], marker="D", color=color, ms=5)
        ax.annotate(str(k), (e["time_s"], e["value"]), fontsize=7, xytext=(4, 2 + 7 * (k % 3)),
                    textcoords="offset points", color=color)
    ax_att.set_ylabel("deg")
    ax_act.set_ylabel("thrust (N)")
    ax_whl.set_ylabel("torque (N m)")
    ax_alt.set_ylabel("height (m)")
    ax_alt.set_xlabel("sim time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper left", fontsize=7)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return buf.getvalue()


def _shade_modes(axes, t: np.ndarray, mode: np.ndarray, t_end: float, names: dict[int, str]) -> None:
    spans, start, cur = [], None, None
    for ti, m in zip(t, mode):
        if math.isnan(m) or m == cur:
            continue
        if cur is not None:
            spans.append((start, ti, cur))
        start, cur = ti, m
    if cur is not None:
        spans.append((start, t_end, cur))
    for ax in axes:
        for a, b, m in spans:
            ax.axvspan(a, b, color=MODE_COLORS.get(int(m), "#ffffff"), alpha=0.6, lw=0)
    top = axes[0]
    span_s = max(t_end - t[0], 1e-9) if len(t) else 1.0
    for a, b, m in spans:
        if (b - a) / span_s >= 0.06:  # a label where it fits; the colours say the rest
            top.text(a, 1.0, names.get(int(m), str(int(m))), transform=top.get_xaxis_transform(), fontsize=7,
                     va="bottom")


def _table(measurements: list[dict]) -> str:
    rows = []
    for k, m in enumerate(measurements, start=1):
        lo = "" if m.get("low") is None else f"{m['low']:g}"
        hi = "" if m.get("high") is None else f"{m['high']:g}"
        verdict = "PASS" if m["passed"] else "FAIL"
        rows.append(f"<tr class='{verdict.lower()}'><td>{k}</td><td>{html.escape(m['name'])}</td><td>{m['value']:.4g}</td>"
                    f"<td>{html.escape(m['unit'])}</td><td>{lo}</td><td>{hi}</td><td>{verdict}</td></tr>")
    return ("<table><tr><th>#</th><th>measurement</th><th>value</th><th>unit</th><th>low</th><th>high</th><th></th></tr>"
            + "".join(rows) + "</table>")


def write_traces(mcap: Path | str, title: str) -> Path:
    """traces.png beside a run's run.mcap: its plot, drawn where the plan ran (a pytest-xdist
    worker), so a suite's report is not drawn plan after plan at its end."""
    out = Path(mcap).with_name(TRACES)
    out.write_bytes(plot_run(read_run(mcap), title))
    return out


def write_html_report(report_json: Path, out: Path | None = None, per_plan: bool = True, draw: bool = False) -> Path:
    """report.html beside report.json, from it and each plan's run.mcap; with per_plan, also a
    report.html of its own in each plan's folder, beside its run.mcap. A plan's plot is its
    traces.png where the run drew one, else it is drawn here; none for a run of `--no-traces`
    unless `draw` (a campaign's worst runs)."""
    report = json.loads(Path(report_json).read_text())
    out = out or Path(report_json).with_name("report.html")
    sections = [_section(plan, draw) for plan in report["plans"]]
    out.write_text(_page(report, sections))
    if per_plan:
        for plan, section in zip(report["plans"], sections):
            mcap = plan.get("artifacts", {}).get("mcap")
            if mcap and Path(mcap).parent.exists():
                Path(mcap).with_name("report.html").write_text(_page({**report, "plans": [plan]}, [section]))
    return out


def _section(plan: dict, draw: bool = False) -> str:
    """One plan: verdict, its measurement table, its traces."""
    verdict = "PASS" if plan["passed"] else "FAIL"
    parts = [f"<h2 class='{verdict.lower()}'>{html.escape(plan['name'])}: {verdict}</h2>",
             f"<p>sim {plan.get('sim_time_s', 0):.1f} s, wall {plan.get('wall_time_s', 0):.1f} s, "
             f"ground station {html.escape(plan.get('artifacts', {}).get('gcs_client', '?'))}</p>"]
    if plan.get("error"):
        parts.append(f"<pre class='fail'>{html.escape(plan['error'])}</pre>")
    parts.append(_table(plan["measurements"]))
    artifacts = plan.get("artifacts", {})
    mcap = artifacts.get("mcap")
    if mcap and Path(mcap).exists():
        try:
            png = _traces(artifacts, Path(mcap), plan["name"], draw)
            parts.append("<p>traces not drawn for this run (hil run --no-traces); <code>hil view</code> shows "
                         "them</p>" if png is None else
                         f"<img alt='{html.escape(plan['name'])} traces' "
                         f"src='data:image/png;base64,{base64.b64encode(png).decode()}'/>")
        except Exception as exc:  # a plot is a convenience; the table above is the record
            parts.append(f"<p class='fail'>no plot: {html.escape(str(exc))}</p>")
        parts.append(_can_table(Path(mcap)))
        parts.append(f"<p>recording: <code>{html.escape(mcap)}</code> "
                     f"(<code>hil view {html.escape(mcap)}</code>)</p>")
    return "<section>" + "".join(parts) + "</section>"


def _can_table(mcap: Path) -> str:
    """The CAN bus of the run, from its /can/stats (one row a second): bus load, and the mean
    rate of each bench node's frames and of each transfer type the other nodes (the FC) sent."""
    stats = [json.loads(d) for _, _, d in iter_messages(mcap, ["/can/stats"])]
    if not stats:
        return ""
    load = [s["bus_load_pct"] for s in stats]
    rows = [("bus load, mean / max", f"{np.mean(load):.1f} / {max(load):.1f} %")]
    for key, what in (("node_frames_per_s", "bench node {} frames"), ("rx_transfers_per_s", "from node {}")):
        names = sorted({k for s in stats for k in s.get(key, {})})
        rows += [(what.format(_transfer(k) if key == "rx_transfers_per_s" else k),
                  f"{np.mean([s.get(key, {}).get(k, 0.0) for s in stats]):.1f} /s") for k in names]
    body = "".join(f"<tr><td>{html.escape(a)}</td><td>{html.escape(b)}</td></tr>" for a, b in rows)
    return f"<h3>CAN bus ({len(stats)} s of /can/stats)</h3><table>{body}</table>"


def _transfer(key: str) -> str:
    """"10:1030" -> "10: uavcan.equipment.esc.RawCommand" ("s" after the type: a service)."""
    node, _, dtid = key.partition(":")
    service = dtid.endswith("s")
    return f"{node}: {type_name(int(dtid.rstrip('s')), service)}{' (service)' if service else ''}"


def _traces(artifacts: dict, mcap: Path, title: str, draw: bool) -> bytes | None:
    """The traces.png the run drew (its record names it), else drawn now; None: not wanted."""
    if artifacts.get("no_traces") and not draw:
        return None
    if artifacts.get("traces_error"):
        raise RuntimeError(artifacts["traces_error"])
    if artifacts.get("traces") and Path(artifacts["traces"]).exists():
        return Path(artifacts["traces"]).read_bytes()
    return plot_run(read_run(mcap), title)


def _page(report: dict, sections: list[str]) -> str:
    meta = report.get("meta", {})
    passed = sum(1 for p in report["plans"] if p["passed"])
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>DoubleBee HIL report</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:auto}} table{{border-collapse:collapse;margin:8px 0}}
td,th{{border:1px solid #ccc;padding:2px 8px;text-align:left}} tr.fail td{{background:#fdd}} .fail{{color:#b00}}
.pass{{color:#070}} img{{max-width:100%}} section{{border-top:2px solid #888;margin-top:24px}}</style></head><body>
<h1>DoubleBee HIL report</h1>
<p>{passed} of {len(report['plans'])} plans passed. {html.escape(', '.join(f'{k}: {v}' for k, v in meta.items()))}</p>
<p>Background: the FC's mode, a colour each, named at the top of each plot in its firmware's own modes (the emulated FC's: {', '.join(f'<span style="background:{c}">{MODE_NAMES[m]}</span>' for m, c in MODE_COLORS.items())}).
A red dashed line is a fault the plan injected (docs/faults.md). A numbered diamond is that row of the table, drawn where and when it was taken on the axis of its unit
(degrees on the top axis, metres on the bottom one); its bar is the allowed range (green: pass, red: fail).</p>
{''.join(sections)}</body></html>"""
    return page
