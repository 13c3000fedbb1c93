"""`hil campaign`: plans x seeds x variants on Ray (hil/campaign/), and its summary table."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hil.campaign.model import load_campaign
from hil.campaign.runner import run_campaign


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
