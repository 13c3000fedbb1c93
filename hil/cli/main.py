"""`hil`: the bench's command line. Its commands live in modules of their own, loaded when chosen."""
from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys

from bridges.link import LinkError
from bridges.signing import SigningError
from sim_server.vehicle import ConfigError

from hil.bench.errors import FcLinkError
from hil.cli.args import add_view_args
from hil.targets.base import FcTargetError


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
    r.set_defaults(command="hil.cli.run:cmd_run")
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
    b.set_defaults(command="hil.cli.bench_cmd:cmd_bench")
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
    s.set_defaults(command="hil.cli.serve_cmd:cmd_serve")
    j.set_defaults(command="hil.cli.serve_cmd:cmd_sitl_json")
    v = sub.add_parser("view", help="a run in Rerun: the 3-D robot, time series, modes, measurements")
    v.add_argument("mcap", help="a run.mcap")
    v.add_argument("-o", metavar="RUN.rrd", help="write an .rrd (and its blueprint .rbl) instead of spawning the viewer")
    v.set_defaults(command="hil.cli.records:cmd_view")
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
    rp.add_argument("--until", metavar="PHASE", help="a run.mcap: replay only up to the end of this phase")
    rp.set_defaults(command="hil.cli.records:cmd_replay")
    t = sub.add_parser("paper-table", help="the paper's results beside a run's measurements, as Markdown")
    t.add_argument("report", help="report.json of a run of the suite")
    t.add_argument("--out", help="write here (default: stdout)")
    t.set_defaults(command="hil.cli.records:cmd_paper_table")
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
    c.set_defaults(command="hil.cli.campaign_cmd:cmd_campaign")
    args = ap.parse_args(argv)
    # python-can's socketcand backend logs a warning for every TCP read that ends mid-frame; it
    # then waits for the rest, which is normal on a stream. Keep real errors only.
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    module, _, name = args.command.partition(":")
    # a command's module is loaded once it is chosen: `hil run` does not pay for Ray, the
    # benchmarks or the viewer (0.4 s of CPU a start, in a campaign's every run)
    command = getattr(importlib.import_module(module), name)
    try:
        return command(args)
    except (ConfigError, LinkError, FcLinkError, FcTargetError, SigningError, ValueError) as exc:  # CampaignError too
        print(f"hil: {exc}", file=sys.stderr)  # one line, no traceback: the message names what and where
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
