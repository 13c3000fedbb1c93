"""`hil serve` and `hil sitl-json`: their flags as a ServeConfig (hil/cli/serve.py)."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from sim_server.stand import StandConfig

from hil.cli.args import view_spec
from hil.cli.serve import ServeConfig, serve
from hil.inspect.live import check_viewer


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
