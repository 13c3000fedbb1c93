"""A campaign's results: campaign.json, campaign.csv and a self-contained campaign.html.

The page has a table of pass rates (coloured: green all passed, red below the campaign's
min_pass_rate), and for each plan one strip plot per measurement with its variants side by
side: every seed a dot, the limits as lines, p5-p95 as a bar. The worst run of each plan and
variant links to its report.html, with the `hil view` command of its recording.
"""
from __future__ import annotations

import html
import json
import math
from pathlib import Path
from typing import Callable

from hil.campaign.model import Campaign, summarise, write_csv
from hil.inspect.html_report import write_html_report

W, H, PAD = 260, 46, 8  # one variant's strip: px


def write_results(c: Campaign, records: list[dict], out: Path,
                  fetch: Callable[[dict], None] = lambda record: None) -> dict:
    """campaign.json, .csv and .html; each group's worst run gets its report.html drawn (its files
    fetched first, where they went to a store: `fetch`)."""
    groups = summarise(records)
    low = [g for g in groups if c.min_pass_rate is not None and g["pass_rate"] < c.min_pass_rate]
    summary = {"campaign": c.name, "source": str(c.source), "runs": len(records),
               "passed": sum(r["passed"] for r in records), "min_pass_rate": c.min_pass_rate,
               "below_min_pass_rate": [f"{g['plan']}/{g['variant']}" for g in low],
               "seeds": list(c.seeds), "variants": {v.name: {"vehicle": v.vehicle, "params": v.params,
                                                              "faults": list(v.faults)} for v in c.variants},
               "groups": [{k: v for k, v in g.items()} for g in groups],
               # runs whose first attempt died (its bench, worker or node), run again once: key -> why
               "retried": {r["key"]: r["retried"] for r in records if r.get("retried")}}
    for g in summary["groups"]:
        g["measurements"] = [{k: v for k, v in m.items() if k != "values"} for m in g["measurements"]]
    if not groups:  # every run skipped: nothing shows the plans pass
        summary["below_min_pass_rate"] = ["(no run ran: all skipped)"]
    out.mkdir(parents=True, exist_ok=True)
    by_dir = {r["dir"]: r for r in records}
    for g in groups:  # the runs ran without their plots (--no-traces): the worst of each gets its own
        w = g["worst"]
        if w is not None and w["dir"] in by_dir:
            fetch(by_dir[w["dir"]])
        if w is not None and (Path(w["dir"]) / "report.json").exists():
            write_html_report(Path(w["dir"]) / "report.json", draw=True)
    (out / "campaign.json").write_text(json.dumps(_finite(summary), indent=1, allow_nan=False))
    write_csv(records, out / "campaign.csv")
    (out / "campaign.html").write_text(_page(c, groups, summary))
    return summary


def _finite(x: object) -> object:
    """JSON has no NaN or infinity: null (a measurement with no value, a missing limit)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _colour(rate: float, floor: float | None) -> str:
    if rate >= 1.0:
        return "#c8f0c8"
    if floor is not None and rate < floor:
        return "#f4c0c0"
    return "#f6e6b0"


def _strip(m: dict) -> str:
    """One measurement of one variant: the seeds' values as dots against the limits."""
    vals = [v for _, v in m["values"] if v is not None and math.isfinite(v)]
    lims = [x for x in (m["low"], m["high"]) if x is not None and math.isfinite(x)]
    span = vals + lims
    if not span:
        return "<svg width='%d' height='%d'></svg>" % (W, H)
    lo, hi = min(span), max(span)
    if hi - lo < 1e-12:
        lo, hi = lo - 1.0, hi + 1.0
    pad = 0.05 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    x = lambda v: PAD + (v - lo) / (hi - lo) * (W - 2 * PAD)
    parts = [f"<svg width='{W}' height='{H}' style='background:#fafafa'>"]
    if vals:
        parts.append(f"<rect x='{x(m['p5']):.1f}' y='{H / 2 - 6}' width='{max(1.0, x(m['p95']) - x(m['p5'])):.1f}' "
                     f"height='12' fill='#dde6f5'/>")
    for lim in lims:
        parts.append(f"<line x1='{x(lim):.1f}' x2='{x(lim):.1f}' y1='2' y2='{H - 12}' stroke='#c00' stroke-width='1.5'/>")
        parts.append(f"<text x='{x(lim):.1f}' y='{H - 2}' font-size='9' text-anchor='middle' fill='#c00'>{lim:.3g}</text>")
    for seed, v in m["values"]:
        if v is None or not math.isfinite(v):
            continue
        ok = ((m["low"] is None or v >= m["low"]) and (m["high"] is None or v <= m["high"]))
        parts.append(f"<circle cx='{x(v):.1f}' cy='{H / 2}' r='3' fill='{'#2a6' if ok else '#d22'}' "
                     f"fill-opacity='0.6'><title>seed {seed}: {v:.4g}</title></circle>")
    parts.append("</svg>")
    return "".join(parts)


def _describe(v) -> str:
    """A variant's overrides, in a line."""
    parts = [f"{k} = {x}" for k, x in v.vehicle.items()] + [f"FC {k} = {x:g}" for k, x in v.params.items()]
    parts += ["fault " + json.dumps(f) for f in v.faults]
    return "; ".join(parts) or "nominal: the vehicle file and the FC's defaults"


def _page(c: Campaign, groups: list[dict], summary: dict) -> str:
    variants = [v.name for v in c.variants]
    plans = sorted({g["plan"] for g in groups})
    by = {(g["plan"], g["variant"]): g for g in groups}
    e = html.escape
    rows = []
    for p in plans:
        cells = []
        for v in variants:
            g = by.get((p, v))
            if g is None:
                cells.append("<td>-</td>")
                continue
            lo, hi = g["wilson95"]
            w = g["worst"]
            worst = ""
            if w is not None:
                report = Path(w["dir"]) / "report.html"
                view = f"hil view {w['recording']}" if w.get("recording") else ""
                worst = (f"<br><small>worst: <a href='{e(report.as_uri())}'>seed {w['seed']}</a>"
                         f"{' (failed)' if not w['passed'] else ''}<br><code>{e(view)}</code></small>")
            cells.append(f"<td style='background:{_colour(g['pass_rate'], c.min_pass_rate)}'>"
                         f"{g['passed']}/{g['runs']} = {g['pass_rate']:.0%}<br><small>95 % {lo:.0%}-{hi:.0%}</small>"
                         f"{worst}</td>")
        rows.append(f"<tr><th>{e(p)}</th>{''.join(cells)}</tr>")
    sections = []
    for p in plans:
        names: list[str] = []
        for v in variants:
            for m in (by.get((p, v)) or {"measurements": []})["measurements"]:
                if m["name"] not in names:
                    names.append(m["name"])
        trs = []
        for name in names:
            tds = []
            for v in variants:
                m = next((m for m in (by.get((p, v)) or {"measurements": []})["measurements"] if m["name"] == name), None)
                if m is None:
                    tds.append("<td></td>")
                    continue
                tds.append(f"<td>{_strip(m)}<br><small>p50 {m['p50']:.4g} {e(m['unit'])}, p5-p95 "
                           f"{m['p5']:.4g}-{m['p95']:.4g}, within limits {m['within']:.0%}</small></td>")
            trs.append(f"<tr><th>{e(name)}</th>{''.join(tds)}</tr>")
        head = "".join(f"<th>{e(v)}</th>" for v in variants)
        sections.append(f"<h2>{e(p)}</h2><table><tr><th></th>{head}</tr>{''.join(trs)}</table>")
    head = "".join(f"<th>{e(v)}</th>" for v in variants)
    verdict = ("every plan and variant at or above min_pass_rate" if not summary["below_min_pass_rate"] else
               "below min_pass_rate: " + ", ".join(summary["below_min_pass_rate"]))
    return f"""<!doctype html><html><head><meta charset='utf-8'><title>campaign {e(c.name)}</title>
<style>body{{font-family:sans-serif;margin:1.5em}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px;vertical-align:top;text-align:left}} small{{color:#444}}</style></head>
<body><h1>campaign {e(c.name)}</h1>
<p>{summary['runs']} runs: {len(plans)} plans x {len(c.seeds)} seeds ({c.seeds[0]}-{c.seeds[-1]}) x {len(variants)} variants;
{summary['passed']} passed. min_pass_rate {c.min_pass_rate if c.min_pass_rate is not None else 'not set'}: {e(verdict)}.
From {e(str(c.source))}.</p>
<table><tr><th>plan</th>{head}</tr>{''.join(rows)}</table>
<ul>{''.join(f"<li><b>{e(v.name)}</b>: {e(_describe(v))}</li>" for v in c.variants)}</ul>
<p><small>Dots: one seed each (green within limits, red outside); red lines: the limits; blue bar: p5-p95.</small></p>
{''.join(sections)}</body></html>
"""
