"""`hil view`, `hil replay` and `hil paper-table`: what a recorded run becomes."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from sim_server.vehicle import ConfigError

from hil.inspect.view import convert
from hil.plans.paper_table import main_paper_table
from hil.record.tlog import scenario_from_tlog
from hil.scenario.replay import replay_recording, replay_scenario


def cmd_view(args: argparse.Namespace) -> int:
    if not Path(args.mcap).is_file():
        print(f"hil view: {args.mcap}: no such file", file=sys.stderr)
        return 2
    r = convert(Path(args.mcap), Path(args.o) if args.o else None, spawn=args.o is None)
    rows = sum(r["rows"].values())
    where = args.o or "the viewer"
    note = f"; recording cut short ({r['truncated']}), every complete chunk shown" if r["truncated"] else ""
    print(f"hil view: {len(r['rows'])} entities, {rows} rows to {where} in {r['seconds']:.2f} s{note}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    say = lambda line: print(line, flush=True)
    out = Path(args.out)
    src = Path(args.source)
    if src.suffix == ".tlog":  # a scenario of the log's pilot inputs, then that scenario
        out.mkdir(parents=True, exist_ok=True)
        sc_path = out / f"{src.stem}.scenario.yaml"
        sc_path.write_text(yaml.safe_dump(scenario_from_tlog(src, start_pitch_deg=args.start_pitch_deg,
                                                             start_held=args.start_held), sort_keys=False))
        say(f"scenario of {src}: {sc_path}")
        src = sc_path
    if src.suffix == ".mcap":
        r = replay_recording(src, fc=args.fc, out=out, vehicle=Path(args.vehicle) if args.vehicle else None,
                             params=args.param, say=say, until=args.until)
    elif args.until:
        raise ConfigError(src, "--until", "only a recorded run (.mcap) is replayed up to a phase")
    else:
        r = replay_scenario(src, fc=args.fc, out=out, seed=args.seed,
                            vehicle=Path(args.vehicle) if args.vehicle else None, params=args.param, say=say)
    return 1 if r.failures else 0


def cmd_paper_table(args: argparse.Namespace) -> int:
    return main_paper_table(Path(args.report), Path(args.out) if args.out else None)
