"""`hil run`: a thin front end over the pytest plugin (hil/plans/pytest_plugin.py)."""
from __future__ import annotations

import argparse
import ctypes
import os
import signal
from pathlib import Path

import pytest

from hil.cli.args import view_spec
from hil.inspect.live import check_viewer
from hil.plans.files import PLAN_DIR, PROJECT_PLANS, resolve_plans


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
