"""`hil bench`: which benchmark a target's pacing calls for (hil/cli/benchmark.py and its peers)."""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from hil.cli import benchmark as bm
from hil.cli.args import view_spec
from hil.cli.bench_stream import format_stream_report, run_stream_benchmark
from hil.cli.bench_view import format_view_ab, run_view_ab
from hil.inspect.live import check_viewer
from hil.targets.registry import make_target


def cmd_bench(args: argparse.Namespace) -> int:
    kw = {"vehicle_path": Path(args.vehicle)} if args.vehicle else {}
    if args.campaign:
        print(bm.format_campaign_report(bm.run_campaign_benchmark(Path(args.campaign))))
        return 0
    if args.no_fc and not args.realtime:
        print("hil bench: --no-fc measures the bench alone in real time; add --realtime", file=sys.stderr)
        return 2
    if args.no_fc:
        print(bm.format_realtime_alone_report(bm.run_realtime_alone(sim_s=args.seconds or 60.0, **kw)))
        return 0
    pacing = make_target(args.fc, Path(tempfile.gettempdir())).pacing
    if pacing == "realtime-stream":  # an FC that streams its commands (PX4 HITL): real time only
        if not args.realtime:
            print(f"hil bench: --fc {args.fc} runs in real time only (no lockstep); add --realtime", file=sys.stderr)
            return 2
        print(format_stream_report(run_stream_benchmark(sim_s=args.seconds or 20.0, fc=args.fc, **kw)))
        return 0
    if view_spec(args) and not args.realtime:
        print("hil bench: the live view's benchmark is its cost on the real-time period; add --realtime",
              file=sys.stderr)
        return 2
    if args.realtime and view_spec(args):  # the live view's cost: A/B rounds
        check_viewer(view_spec(args))
        fc = args.fc if args.fc != "loopback" else "loopback:realtime"
        print(format_view_ab(run_view_ab(view_spec(args), sim_s=args.seconds or 20.0, fc=fc, **kw)))
        return 0
    if args.realtime:
        fc = args.fc if args.fc != "loopback" else "loopback:realtime"
        print(bm.format_realtime_report(bm.run_realtime_benchmark(sim_s=args.seconds or 60.0, fc=fc, **kw)))
        return 0
    # what a lockstep run measures depends on how the target is paced (hil/bench/pacing.py)
    run, fmt, seconds = {"sitl-json": (bm.run_sitl_benchmark, bm.format_sitl_report, 20.0),  # SITL paces itself
                         "lockstep-free-start": (bm.run_free_start_benchmark, bm.format_free_start_report, 30.0),
                         }.get(pacing, (bm.run_benchmark, bm.format_report, 20.0))
    print(fmt(run(sim_s=args.seconds or seconds, fc=args.fc, **kw)))
    return 0
