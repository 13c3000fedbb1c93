"""`hil campaign`: many plans, seeds and variants at once, on Ray, with statistics.

A campaign file (YAML, docs/campaigns.md) names plans (patterns, as `hil run` takes), seeds
(a list, or `{from: A, to: B}`), the FC target (`fc:`, loopback by default; any lockstep
target, such as px4-sitl) and variants: each a set of vehicle-file overrides (dotted field
names: `vehicle.mass_total_kg`), FC parameters (the emulated FC's PARAM names, or the
firmware's own) and faults (hil.bench.faults.fault_from_spec, injected in every plan). The
campaign runs their product. Each run is a Ray task that runs the ordinary bench (`hil run PLAN
--seed S --vehicle V --fc TARGET:PARAM=V,... --fault JSON`) in a process of its own and
returns its report record; Ray retries a run whose bench died (killed, crashed) once, and a
run that dies again is still counted, failed. Without an address Ray starts locally, one
worker a core.

Results in DIR: runs/<variant>/<plan>/seed-N/ (each run's report.json, run.mcap, report.html),
record.json per run (what `--resume` skips), campaign.json (per plan and variant: the pass
rate with its Wilson 95 % interval, per measurement n, min, p5, p50, p95, max and the fraction
within limits, the worst seed), campaign.csv (a row per run and measurement) and campaign.html
(hil/campaign/report.py).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, ClassVar

import tomli_w

from sim_server.vehicle import DEFAULT_VEHICLE, read_vehicle_table

from hil.campaign.model import Campaign, RunSpec, Variant, vehicle_overrides
from hil.campaign.report import write_results
from hil.targets.registry import fc_spec

ROOT = Path(__file__).resolve().parents[2]
RUN_TIMEOUT_S = 1800.0   # wall time for one plan run: a bench that hangs fails its run, not the campaign


# --- one run: a Ray task -------------------------------------------------------------------
class RunDied(RuntimeError):
    """The bench process of a run died (killed, crashed, hung): Ray retries the run once."""


def run_one(spec: RunSpec, variant: Variant, fc: str, out_dir: str) -> dict:
    """One plan run, the ordinary bench in a process of its own, into out_dir; its record."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    vehicle = out / "vehicle.toml"
    vehicle.write_text(tomli_w.dumps(vehicle_overrides(read_vehicle_table(DEFAULT_VEHICLE), variant.vehicle, "vehicle")))
    cmd = [sys.executable, "-m", "hil.cli", "run", spec.plan, "--fc", fc_spec(fc, variant.params),
           "--seed", str(spec.seed), "--vehicle", str(vehicle), "--out", str(out),
           "--no-traces"]  # the worst runs get theirs at the end
    for fault in variant.faults:
        cmd += ["--fault", json.dumps(fault)]
    for stale in ("report.json", "record.json"):  # an earlier attempt's (a retry, --resume) is not this one's
        (out / stale).unlink(missing_ok=True)
    # the bench exits with its worker (a Ray worker is killed with SIGKILL on Ctrl-C): hil.cli sets
    # PR_SET_PDEATHSIG in the new process and turns the SIGTERM into the plan's teardown
    env = dict(os.environ, HIL_EXIT_WITH_PARENT=str(os.getpid()))
    t0 = time.monotonic()
    with open(out / "run.log", "wb") as log:
        try:
            done = subprocess.run(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, timeout=RUN_TIMEOUT_S, env=env)
        except subprocess.TimeoutExpired:
            raise RunDied(f"{spec.key}: no result within {RUN_TIMEOUT_S:g} s (wall)") from None
    report = out / "report.json"
    if done.returncode not in (0, 1) or not report.exists():  # 1: a plan failed, reported; else it died
        raise RunDied(f"{spec.key}: `hil run` exited with {done.returncode} (log: {out / 'run.log'})")
    plans = json.loads(report.read_text())["plans"]
    entry = plans[0] if plans else {"passed": False, "measurements": [], "error": "no plan ran"}
    skipped = entry.get("outcome") == "skipped"
    record = {"key": spec.key, "plan": spec.plan_name, "variant": spec.variant, "seed": spec.seed,
              "passed": bool(entry.get("passed")) and not skipped, "skipped": skipped, "error": entry.get("error"),
              "measurements": entry.get("measurements", []), "dir": str(out),
              "recording": entry.get("artifacts", {}).get("mcap"), "wall_s": round(time.monotonic() - t0, 2)}
    (out / "record.json").write_text(json.dumps(record, indent=1))
    return record


def died_record(spec: RunSpec, out_dir: Path, why: str) -> dict:
    """A run whose bench died twice: counted, failed."""
    return {"key": spec.key, "plan": spec.plan_name, "variant": spec.variant, "seed": spec.seed, "passed": False,
            "skipped": False, "error": f"died: {why}", "measurements": [], "dir": str(out_dir), "recording": None,
            "wall_s": None}


# --- the campaign on Ray -------------------------------------------------------------------
def _as_ctrl_c(signum: int, frame: object) -> None:
    raise KeyboardInterrupt
@dataclass
class Progress:
    """The progress line on a terminal: a bar, runs done and running, the pass rate so far, ETA."""
    total: int
    done: int = 0
    passed: int = 0
    t0: float = field(default_factory=time.monotonic)
    done_before: int = 0   # kept from an earlier start (--resume): not in this start's rate
    WIDTH: ClassVar[int] = 24

    def line(self, running: int) -> str:
        el = time.monotonic() - self.t0
        now = self.done - self.done_before
        eta = f"{el / now * (self.total - self.done):.0f} s" if now else "-"
        rate = f"{self.passed / self.done:.0%}" if self.done else "-"
        full = round(self.WIDTH * self.done / self.total) if self.total else self.WIDTH
        bar = "#" * full + "-" * (self.WIDTH - full)
        return f"campaign [{bar}] {self.done}/{self.total} done, {running} running, pass rate {rate}, ETA {eta}"


def run_campaign(c: Campaign, out: Path, address: str | None = None, workers: int | None = None,
                 resume: bool = False, say: Callable[[str], None] = print, tty: bool = False) -> dict:
    """Run every run not done yet on Ray, write the results; the summary (campaign.json's)."""
    import ray  # heavy optional: Ray, loaded by a campaign only
    out = out.resolve()
    specs = c.runs()
    records: dict[str, dict] = {}
    if resume:
        for s in specs:
            rec = out / "runs" / s.key / "record.json"
            if rec.exists():
                records[s.key] = json.loads(rec.read_text())
    todo = [s for s in specs if s.key not in records]
    say(f"campaign {c.name}: {len(specs)} runs ({len(c.plans)} plans x {len(c.seeds)} seeds x "
        f"{len(c.variants)} variants), {len(records)} done before, {len(todo)} to run")
    prog = Progress(len(specs), done=len(records), passed=sum(r["passed"] for r in records.values()),
                    done_before=len(records))
    if todo:
        if address:
            ray.init(address=address, log_to_driver=False)  # each worker has the bench installed (docs/campaigns.md)
        else:
            # "local": a Ray of its own, even where `ray start` left a cluster (ray.init would join it)
            ray.init(address="local", num_cpus=workers or os.cpu_count(), include_dashboard=False,
                     log_to_driver=False)
        # SIGTERM (a batch scheduler, kill) stops it as Ctrl-C does; after ray.init, which sets its own
        signal.signal(signal.SIGTERM, _as_ctrl_c)
        task = ray.remote(num_cpus=1, max_retries=1, retry_exceptions=[RunDied])(run_one)
        pending = {task.remote(s, c.variant(s.variant), c.fc, str(out / "runs" / s.key)): s for s in todo}
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in ready:
                    s = pending.pop(ref)
                    try:
                        rec = ray.get(ref)
                    except (RunDied, ray.exceptions.RayError) as exc:  # died again after its retry
                        rec = died_record(s, out / "runs" / s.key, str(exc).splitlines()[-1][:300])
                        (out / "runs" / s.key).mkdir(parents=True, exist_ok=True)
                        (out / "runs" / s.key / "record.json").write_text(json.dumps(rec, indent=1))
                    records[s.key] = rec
                    prog.done += 1
                    prog.passed += rec["passed"]
                    if not tty:
                        say(f"  {s.key}: {'PASS' if rec['passed'] else 'FAIL'}")
                if tty:
                    print("\r" + prog.line(len(pending)), end="", file=sys.stderr, flush=True)
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)  # its bench gets SIGTERM from the dying worker (_die_with_parent)
            say(f"\ncampaign: stopped; {prog.done} runs kept in {out}/runs (go on: hil campaign "
                f"{c.source} --resume {out})")
            raise
        finally:
            if tty:
                print(file=sys.stderr)
            ray.shutdown()
    return write_results(c, [records[s.key] for s in specs], out)


