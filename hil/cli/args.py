"""Flags several commands share: the live view's (hil/inspect/live.py)."""
from __future__ import annotations

import argparse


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
