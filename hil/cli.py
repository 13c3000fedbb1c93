"""`hil`: the bench's command line. `hil run` is a thin front end over the pytest plugin."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

PLAN_DIR = Path("test_plans")


def resolve_plan(arg: str) -> str:
    """A plan by path or by name: test_plans/ground_recovery, ground_recovery, or a file."""
    p = Path(arg)
    if p.exists():
        return str(p)
    base = p.parent if str(p.parent) != "." else PLAN_DIR
    candidates = [p.with_suffix(".py"), base / f"test_{p.name}.py", base / f"{p.name}.py"]
    for c in candidates:
        if c.exists():
            return str(c)
    raise SystemExit(f"hil run: no plan {arg!r} (looked for {', '.join(str(c) for c in [p, *candidates])})")


def cmd_run(args: argparse.Namespace) -> int:
    import pytest
    plans = [resolve_plan(a) for a in args.plans] or [str(PLAN_DIR)]
    out = Path(args.out)
    pytest_args = [*plans, "--fc", args.fc, "--out", str(out), "--seed", str(args.seed),
                   "--junitxml", str(out / "junit.xml"), "-q", "-p", "no:cacheprovider"]
    if args.vehicle:
        pytest_args += ["--vehicle", args.vehicle]
    if args.k:
        pytest_args += ["-k", args.k]
    return int(pytest.main(pytest_args))


def cmd_bench(args: argparse.Namespace) -> int:
    from .benchmark import format_realtime_report, format_report, run_benchmark, run_realtime_benchmark
    kw = {"vehicle_path": Path(args.vehicle)} if args.vehicle else {}
    if args.realtime:
        fc = args.fc if args.fc != "loopback" else "loopback:realtime"
        print(format_realtime_report(run_realtime_benchmark(sim_s=min(args.seconds, 10.0), fc=fc, **kw)))
        return 0
    r = run_benchmark(sim_s=args.seconds, fc=args.fc, **kw)
    print(format_report(r))
    return 0


def cmd_paper_table(args: argparse.Namespace) -> int:
    from .paper_table import main_paper_table
    return main_paper_table(Path(args.report), Path(args.out) if args.out else None)


def cmd_sitl_json(args: argparse.Namespace) -> int:
    """Serve the physics to ArduPilot SITL (`sim_vehicle.py --model JSON:127.0.0.1`) until Ctrl-C."""
    import math
    from sim_server.physics import DoubleBeePhysics
    from sim_server.sensors import SensorSuite
    from sim_server.sitl_json import DEFAULT_SERVO_MAP, ServoMap, SitlJsonServer
    from sim_server.vehicle import DEFAULT_VEHICLE, load_vehicle
    ph = DoubleBeePhysics(load_vehicle(args.vehicle or DEFAULT_VEHICLE))
    srv = SitlJsonServer(ph, SensorSuite(ph, args.seed), ServoMap.load(Path(args.servo_map or DEFAULT_SERVO_MAP)),
                         host=args.host, port=args.port, initial_pitch_rad=math.radians(args.pitch_deg))
    print(f"JSON SITL physics on udp {args.host}:{srv.port}; run: sim_vehicle.py --model JSON:{args.host}", flush=True)
    try:
        while True:
            srv.serve_once(1.0)
    except KeyboardInterrupt:
        st = srv.stats
        print(f"frames {st.frames}, duplicates {st.duplicates}, lost {st.lost}, resets {st.resets}, bad {st.bad_packets}")
        return 0
    finally:
        srv.close()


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
    r.set_defaults(func=cmd_run)
    b = sub.add_parser("bench", help="benchmark the bench: real-time factors and a per-period breakdown")
    b.add_argument("--seconds", type=float, default=20.0, help="sim seconds of the full-stack run")
    b.add_argument("--fc", default="loopback")
    b.add_argument("--vehicle", help="vehicle parameter file (its [physics] sets the rates)")
    b.add_argument("--realtime", action="store_true",
                   help="wall-clock mode, as with real hardware: period error and round-trip statistics")
    b.set_defaults(func=cmd_bench)
    j = sub.add_parser("sitl-json", help="serve the physics to ArduPilot SITL over its JSON backend (UDP 9002)")
    j.add_argument("--host", default="127.0.0.1")
    j.add_argument("--port", type=int, default=9002)
    j.add_argument("--servo-map", help="SITL output -> actuator map (default fixtures/sitl/servo_map.toml)")
    j.add_argument("--vehicle")
    j.add_argument("--seed", type=int, default=1)
    j.add_argument("--pitch-deg", type=float, default=0.0, help="start pitch on the wheels")
    j.set_defaults(func=cmd_sitl_json)
    t = sub.add_parser("paper-table", help="the paper's results beside a run's measurements, as Markdown")
    t.add_argument("report", help="report.json of a run of the suite")
    t.add_argument("--out", help="write here (default: stdout)")
    t.set_defaults(func=cmd_paper_table)
    args = ap.parse_args(argv)
    from bridges.link import LinkError
    from sim_server.vehicle import ConfigError
    from .bench import FcLinkError
    from .flight_controllers import FcTargetError
    try:
        return args.func(args)
    except (ConfigError, LinkError, FcLinkError, FcTargetError) as exc:
        print(f"hil: {exc}", file=sys.stderr)  # one line, no traceback: the message names what and where
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
