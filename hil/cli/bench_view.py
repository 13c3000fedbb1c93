"""`hil bench --realtime --view-url URL`: the live view's cost on the period, A/B in the same minutes.

Rounds alternate without and with the live view (hil/inspect/live.py), each a real-time run of
the ground-recovery scenario, so a busy spell of the machine falls on both sides alike."""
from __future__ import annotations

from pathlib import Path

from sim_server.vehicle import DEFAULT_VEHICLE

from hil.cli.benchmark import run_realtime_benchmark


def run_view_ab(view: str, sim_s: float = 20.0, fc: str = "loopback:realtime", rounds: int = 3,
                vehicle_path: Path = DEFAULT_VEHICLE) -> list[dict]:
    out = []
    for k in range(rounds):
        for spec in (None, view):
            r = run_realtime_benchmark(sim_s=sim_s, fc=fc, vehicle_path=vehicle_path, view=spec)
            out.append({"round": k + 1, "view": spec or "off", **r})
    return out


def format_view_ab(rows: list[dict]) -> str:
    lines = [f"real time with and without the live view, {rows[0]['rate_hz']:.0f} Hz, {rows[0]['fc']}",
             "  round  view  period_err_p99_ms  max_ms  missed  stale  floor_p99_ms  live rows sent / dropped"]
    for r in rows:
        on = r["view"] != "off"
        lines.append(f"  {r['round']:>5}  {'on ' if on else 'off'}  {r['period_err_p99_ms']:>17.3f}  "
                     f"{r['period_err_max_ms']:>6.3f}  {r['missed_deadlines']:>6}  {r['stale_commands']:>5}  "
                     f"{r['floor_p99_ms']:>12.3f}  " + (f"{r['live_sent_rows']} / {r['live_dropped_rows']}" if on else "-"))
    for on in (False, True):
        sel = [r for r in rows if (r["view"] != "off") == on]
        lines.append(f"view_{'on' if on else 'off'}: period_err_p99_ms={max(r['period_err_p99_ms'] for r in sel):.3f} "
                     f"missed={sum(r['missed_deadlines'] for r in sel)} stale={sum(r['stale_commands'] for r in sel)} "
                     f"floor_p99_ms={max(r['floor_p99_ms'] for r in sel):.3f} (worst round; missed and stale summed)")
    return "\n".join(lines)
