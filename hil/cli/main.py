"""`hil`: the bench's command line. `hil run` is a thin front end over the pytest plugin."""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import ctypes
import tempfile
from pathlib import Path

import pytest
import yaml

from bridges.link import LinkError
from bridges.signing import SigningError
from sim_server.stand import StandConfig
from sim_server.vehicle import ConfigError

from hil.bench.errors import FcLinkError
from hil.campaign.model import load_campaign
from hil.campaign.runner import run_campaign
from hil.cli import benchmark as bm
from hil.cli.bench_stream import format_stream_report, run_stream_benchmark
from hil.cli.serve import ServeConfig, serve
from hil.cli.bench_view import format_view_ab, run_view_ab
from hil.inspect.live import check_viewer
from hil.inspect.view import convert
from hil.plans.files import PLAN_DIR, PROJECT_PLANS, resolve_plans
from hil.plans.paper_table import main_paper_table
from hil.record.tlog import scenario_from_tlog
from hil.scenario.replay import replay_recording, replay_scenario
from hil.targets.base import FcTargetError
from hil.targets.registry import make_target


def _exit_with_parent() -> None:
    """A campaign's run (hil/campaign/runner.py): SIGTERM when the worker that started it dies, checked
    against a parent that died before the request, and SIGTERM as Ctrl-C, so the plan's teardown
    closes its bench and FC."""
    parent = os.environ.get("HIL_EXIT_WITH_PARENT")
    if not parent:
        return
    ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    if os.getppid() != int(parent):
        raise SystemExit(130)
    # Ray runs its workers at nice 15, and a lockstep bench and its FC at nice 15 crawl behind
    # anything else on the machine (50x slower beside two busy loops): back to the usual
    # priority, where the machine allows it (root, CAP_SYS_NICE, RLIMIT_NICE)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, 0)
    except PermissionError:
        pass

    def as_ctrl_c(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, as_ctrl_c)


def cmd_run(args: argparse.Namespace) -> int:
    _exit_with_parent()
    plans = [p for a in args.plans for p in resolve_plans(a)] or [str(PLAN_DIR if PLAN_DIR.is_dir() else PROJECT_PLANS)]
    out = Path(args.out)
    pytest_args = [*plans, "--fc", args.fc, "--out", str(out), "--seed", str(args.seed),
                   "--junitxml", str(out / "junit.xml"), "-q", "-p", "no:cacheprovider",
                   "-p", "no:hypothesispytest"]  # plans need no hypothesis: its plugin costs 1 s a run
    if args.vehicle:
        pytest_args += ["--vehicle", args.vehicle]
    if args.k:
        pytest_args += ["-k", args.k]
    if args.gcs_client:
        pytest_args += ["--gcs-client", args.gcs_client]
    if args.signing_key:
        pytest_args += ["--signing-key", args.signing_key]
    if args.no_traces:
        pytest_args += ["--no-traces"]
    for fault in args.fault:
        pytest_args += ["--fault", fault]
    view = view_spec(args)
    if view:
        check_viewer(view)
        if view.startswith("serve") and args.workers != "1":
            raise ValueError("hil run: --view-serve serves one run at a time; with --workers, start one viewer "
                             "(rerun --serve-web) and give every plan --view-url")
        pytest_args += ["--live-view", view]
    if args.workers != "1":
        pytest_args += ["-n", args.workers]  # pytest-xdist: each plan's bench, FC and hub are its own
    return int(pytest.main(pytest_args))


def add_view_args(p: argparse.ArgumentParser) -> None:
    """--view, --view-url, --view-serve: watch the run live in Rerun (hil/inspect/live.py)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--view", action="store_true", help="watch it live: spawn the Rerun viewer that rerun-sdk ships")
    g.add_argument("--view-url", metavar="URL", help="watch it live in a Rerun viewer already running, here or on "
                   "another machine: rerun+http://HOST:9876/proxy")
    g.add_argument("--view-serve", metavar="[HOST:]PORT", nargs="?", const="127.0.0.1:9876",
                   help="watch it live from a browser: serve gRPC on PORT and the web viewer on PORT+1 "
                        "(default 127.0.0.1:9876; name an address to be seen from other machines)")


def view_spec(args: argparse.Namespace) -> str | None:
    """The flags as a live-view spec (hil.inspect.live.viewer_of), or None."""
    if getattr(args, "view_url", None):
        return f"grpc:{args.view_url}"
    if getattr(args, "view_serve", None):
        return f"serve:{args.view_serve}"
    return "spawn" if getattr(args, "view", False) else None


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


def cmd_campaign(args: argparse.Namespace) -> int:
    c = load_campaign(args.campaign, plans=args.plans, seeds=args.seeds)
    out = Path(args.resume or args.out)
    summary = run_campaign(c, out, address=args.address, workers=args.workers, resume=bool(args.resume),
                           tty=sys.stderr.isatty(), resources=args.resources,
                           artifacts=args.artifacts)
    for g in summary["groups"]:
        lo, hi = g["wilson95"]
        print(f"  {g['plan']:<32} {g['variant']:<16} {g['passed']:>3}/{g['runs']:<3} pass {g['pass_rate']:>5.0%} "
              f"(95 % {lo:.0%}-{hi:.0%}); worst seed {g['worst']['seed']}")
    print(f"campaign: {out}/campaign.json, campaign.csv, campaign.html")
    if summary["below_min_pass_rate"]:
        print(f"campaign: below min_pass_rate {summary['min_pass_rate']}: {', '.join(summary['below_min_pass_rate'])}",
              file=sys.stderr)
        return 1
    return 0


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
                             params=args.param, say=say)
    else:
        r = replay_scenario(src, fc=args.fc, out=out, seed=args.seed,
                            vehicle=Path(args.vehicle) if args.vehicle else None, params=args.param, say=say)
    return 1 if r.failures else 0


def cmd_paper_table(args: argparse.Namespace) -> int:
    return main_paper_table(Path(args.report), Path(args.out) if args.out else None)


def _serve_config(args: argparse.Namespace, fc: str):
    return ServeConfig(fc=fc, out_dir=Path(args.out), gcs_url=getattr(args, "gcs", ServeConfig.gcs_url),
                       api_url=getattr(args, "api", ServeConfig.api_url), seed=args.seed,
                       vehicle_path=Path(args.vehicle) if args.vehicle else None, pitch_deg=args.pitch_deg,
                       seconds=args.seconds if args.seconds is not None else math.inf,
                       signing_key=Path(args.signing_key) if getattr(args, "signing_key", None) else None,
                       servo_map=Path(args.servo_map) if args.servo_map else None,
                       stand=_stand_config(args), view=view_spec(args))


def _stand_config(args: argparse.Namespace):
    """--stand, --stand-release, --stand-catch -> a StandConfig, or None without --stand."""
    if not args.stand:
        if args.stand_release is not None or args.stand_catch is not None:
            raise SystemExit("hil serve: --stand-release and --stand-catch need --stand")
        return None
    try:
        return StandConfig(release_thrust_fraction=0.9 if args.stand_release is None else args.stand_release,
                           catch_within_m=args.stand_catch)
    except ValueError as exc:
        raise SystemExit(f"hil serve: {exc}") from None


def cmd_serve(args: argparse.Namespace) -> int:
    if view_spec(args):
        check_viewer(view_spec(args))
    return serve(_serve_config(args, args.fc), say=lambda line: print(line, flush=True))


def cmd_sitl_json(args: argparse.Namespace) -> int:
    """`hil sitl-json` = `hil serve --fc sitl-json:HOST:PORT`."""
    return serve(_serve_config(args, f"sitl-json:{args.host}:{args.port}"), say=lambda line: print(line, flush=True))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="hil", description="DoubleBee hardware-in-the-loop bench")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run test plans against a flight controller")
    r.add_argument("plans", nargs="*", metavar="PLAN", help="plan files or names (default: all of test_plans/)")
    r.add_argument("--fc", default="loopback", help="flight controller target (default: loopback)")
    r.add_argument("--out", default="runs/latest", help="output folder (default: runs/latest)")
    r.add_argument("--seed", type=int, default=1)
    r.add_argument("--vehicle", help="vehicle parameter file (default: fixtures/vehicles/doublebee.toml)")
    r.add_argument("-k", help="only plans matching this pytest -k expression")
    r.add_argument("--gcs-client", choices=("pymavlink", "mavsdk"),
                   help="ground station of every plan (default: each plan's own choice)")
    r.add_argument("--signing-key", help="MAVLink 2 signing on the HIL and GCS links, with this key file")
    r.add_argument("--fault", action="append", default=[], metavar="JSON",
                   help='a fault injected in every plan: {"fault": "sensor", "sensor": "gps", "kind": "noise", '
                        '"value": 2.0, "at_s": 5, "for_s": 10}; fault is sensor, actuator, can, can_bus, fc or link '
                        '(docs/faults.md); repeatable')
    r.add_argument("--no-traces", action="store_true",
                   help="report.html without each plan's traces plot (about a second a plan; a campaign's runs)")
    r.add_argument("-n", "--workers", default="1", metavar="N",
                   help="plans run at once (pytest-xdist), a number or 'auto' (one per core); only for targets "
                        "that can run several benches at once, such as loopback (default 1)")
    add_view_args(r)
    r.set_defaults(func=cmd_run)
    b = sub.add_parser("bench", help="benchmark the bench: real-time factors and a per-period breakdown")
    b.add_argument("--seconds", type=float, help="sim seconds of the run (default 20 lockstep, 60 real time)")
    b.add_argument("--fc", default="loopback")
    b.add_argument("--vehicle", help="vehicle parameter file (its [physics] sets the rates)")
    b.add_argument("--realtime", action="store_true",
                   help="wall-clock mode, as with real hardware: period error and round-trip statistics")
    b.add_argument("--campaign", metavar="FILE",
                   help="runs per minute of a campaign's slice (its first plan, seeds 1-4) with 1 and 2 Ray workers")
    b.add_argument("--no-fc", action="store_true",
                   help="with --realtime: the bench alone, against a peer that only echoes (its own CPU a period)")
    add_view_args(b)
    b.set_defaults(func=cmd_bench)
    s = sub.add_parser("serve", help="the sim and a flight controller in real time until Ctrl-C, for QGroundControl, "
                                     "MAVProxy or MAVSDK")
    s.add_argument("--fc", default="loopback", help="loopback (default), sitl-json[:HOST[:PORT]], or a serial FC "
                                                    "(/dev/ttyACM0,921600)")
    s.add_argument("--gcs", default="udpout:127.0.0.1:14550", help="ground-station link (default %(default)s)")
    s.add_argument("--api", default="udpout:127.0.0.1:14540", help="API link for MAVSDK (default %(default)s)")
    j = sub.add_parser("sitl-json", help="serve the physics to ArduPilot SITL over its JSON backend (UDP 9002); "
                                         "the same as hil serve --fc sitl-json")
    j.add_argument("--host", default="127.0.0.1")
    j.add_argument("--port", type=int, default=9002)
    for p in (s, j):
        p.add_argument("--out", default="runs/serve", help="recording folder (default %(default)s)")
        p.add_argument("--servo-map", help="sitl-json: SITL output -> actuator map (default fixtures/sitl/servo_map.toml)")
        p.add_argument("--vehicle", help="vehicle parameter file")
        p.add_argument("--seed", type=int, default=1)
        p.add_argument("--pitch-deg", type=float, default=None,
                       help="start pitch on the wheels (default -90, lying on its back, to stand up in DECOUPLED; "
                            "another firmware, PX4's, starts upright on the take-off stand)")
        p.add_argument("--seconds", type=float, help="stop after this much sim time (default: run until Ctrl-C)")
        p.add_argument("--stand", action="store_true",
                       help="start on a take-off stand: held where placed until the propellers' thrust reaches "
                            "--stand-release of the robot's weight (sim_server/stand.py)")
        p.add_argument("--stand-release", type=float, metavar="FRACTION",
                       help="with --stand: thrust / weight at which the stand lets go (default 0.9)")
        p.add_argument("--stand-catch", type=float, metavar="M",
                       help="with --stand: catch the robot again when it comes down to within M metres of where "
                            "it stood, with thrust under 0.8 of its weight (a landing onto the stand)")
    s.add_argument("--signing-key", help="MAVLink 2 signing on the FC links, with this key file")
    add_view_args(s)
    add_view_args(j)
    s.set_defaults(func=cmd_serve)
    j.set_defaults(func=cmd_sitl_json)
    v = sub.add_parser("view", help="a run in Rerun: the 3-D robot, time series, modes, measurements")
    v.add_argument("mcap", help="a run.mcap")
    v.add_argument("-o", metavar="RUN.rrd", help="write an .rrd (and its blueprint .rbl) instead of spawning the viewer")
    v.set_defaults(func=cmd_view)
    rp = sub.add_parser("replay", help="a power scenario (.yaml) or a recorded run (.mcap) through the bench, "
                                       "with the power of every phase")
    rp.add_argument("source", help="fixtures/scenarios/NAME.yaml, a run.mcap to re-drive, or a .tlog whose pilot "
                                   "inputs become a scenario")
    rp.add_argument("--fc", default="loopback")
    rp.add_argument("--out", default="runs/replay")
    rp.add_argument("--seed", type=int, default=1)
    rp.add_argument("--vehicle", help="vehicle parameter file (another battery, say)")
    rp.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="an FC parameter changed")
    rp.add_argument("--start-pitch-deg", type=float, default=0.0,
                    help="a .tlog does not say how the robot stood at the start: this does (default 0, upright)")
    rp.add_argument("--start-held", action="store_true", help="a .tlog: held by a hand until armed")
    rp.set_defaults(func=cmd_replay)
    t = sub.add_parser("paper-table", help="the paper's results beside a run's measurements, as Markdown")
    t.add_argument("report", help="report.json of a run of the suite")
    t.add_argument("--out", help="write here (default: stdout)")
    t.set_defaults(func=cmd_paper_table)
    c = sub.add_parser("campaign", help="plans x seeds x variants on Ray, with pass rates and statistics "
                                        "(docs/campaigns.md)")
    c.add_argument("campaign", help="a campaign file, such as fixtures/campaigns/paper_robustness.yaml")
    c.add_argument("--out", default="runs/campaign", help="results folder (default %(default)s)")
    c.add_argument("--address", help="an existing Ray cluster (ray start --head; default: Ray on this machine)")
    c.add_argument("--workers", type=int, help="local Ray: runs at once (default: one a core)")
    c.add_argument("--plans", metavar="PATTERN", help="only these plans of the campaign file (a quick look): "
                   "names or patterns, comma-separated")
    c.add_argument("--seeds", metavar="A-B", help="only these seeds")
    c.add_argument("--resume", metavar="DIR", help="go on with the campaign in DIR (its --out): skip the runs done")
    c.add_argument("--resources", metavar="JSON", type=json.loads, default=None,
                   help="Ray custom resources each run asks for, to pin runs to the nodes that offer them "
                        "(ray start --resources): '{\"bench\": 1}'; a run's retry goes anywhere")
    c.add_argument("--artifacts", metavar="URL", help="write each run's files there (an fsspec URL: a path, "
                   "s3://bucket/prefix, gs://...) instead of into --out, which then holds the records and the links")
    c.set_defaults(func=cmd_campaign)
    args = ap.parse_args(argv)
    # python-can's socketcand backend logs a warning for every TCP read that ends mid-frame; it
    # then waits for the rest, which is normal on a stream. Keep real errors only.
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    try:
        return args.func(args)
    except (ConfigError, LinkError, FcLinkError, FcTargetError, SigningError, ValueError) as exc:  # CampaignError too
        print(f"hil: {exc}", file=sys.stderr)  # one line, no traceback: the message names what and where
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
