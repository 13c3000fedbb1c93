"""`hil campaign`: many plans, seeds and variants at once, on Ray, with statistics.

A campaign file (YAML, docs/campaigns.md) names plans (patterns, as `hil run` takes), seeds
(a list, or `{from: A, to: B}`), the FC target (`fc:`, loopback by default; any lockstep
target, such as px4-sitl) and variants: each a set of vehicle-file overrides (dotted field
names: `vehicle.mass_total_kg`), FC parameters (the emulated FC's PARAM names, or the
firmware's own) and faults (hil.bench.faults.fault_from_spec, injected in every plan). The
campaign runs their product. Each run is a Ray task that runs the ordinary bench (`hil run PLAN
--seed S --vehicle V --fc TARGET:PARAM=V,... --fault JSON`) in a process of its own, in the
worker's own scratch (`$HIL_SCRATCH`, else its temp folder), and returns its record and its
files as bytes: the head writes them into its `--out`, so no file system is shared. A run whose
bench, worker or node died is run again once (the summary's `retried` says which and why); a
run that dies again is still counted, failed. Without an address Ray starts locally, one
worker a core.

Results in DIR: runs/<variant>/<plan>/seed-N/ (each run's report.json, run.mcap, report.html),
record.json per run (what `--resume` skips), campaign.json (per plan and variant: the pass
rate with its Wilson 95 % interval, per measurement n, min, p5, p50, p95, max and the fraction
within limits, the worst seed), campaign.csv (a row per run and measurement) and campaign.html
(hil/campaign/report.py).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, ClassVar

import tomli_w

from sim_server.vehicle import DEFAULT_VEHICLE, read_toml

from hil.campaign.model import Campaign, RunSpec, Variant, vehicle_overrides
from hil.campaign.report import write_results
from hil.targets.registry import fc_spec

ROOT = Path(__file__).resolve().parents[2]
RUN_TIMEOUT_S = 1800.0   # wall time for one plan run: a bench that hangs fails its run, not the campaign
NODE_LOST_TRIES = 3      # attempts a run gets again when its node died (Ray may place one on it before it knows)


# --- one run: a Ray task -------------------------------------------------------------------
class RunDied(RuntimeError):
    """The bench process of a run died (killed, crashed, hung): Ray retries the run once."""


def scratch_root(out: Path) -> Path:
    """Where a worker runs a campaign's runs: its own machine's scratch ($HIL_SCRATCH, else the
    temp folder), each attempt at a run in a folder of its own whose name starts with this path's
    (named after the head's --out, so two campaigns never meet)."""
    tag = hashlib.sha1(str(out.resolve()).encode()).hexdigest()[:12]
    return Path(os.environ.get("HIL_SCRATCH") or tempfile.gettempdir()) / f"hil-campaign-{tag}"


def tidy_scratch(out: Path) -> None:
    """This machine's scratch of the campaign's runs whose worker died before it could remove it
    (a task cancelled or killed with its worker); called once the campaign's tasks are over."""
    root = scratch_root(out)
    for d in root.parent.glob(f"{root.name}-*"):
        shutil.rmtree(d, ignore_errors=True)


def run_one(spec: RunSpec, variant: Variant, fc: str, out: str, artifacts: str | None = None) -> dict:
    """One plan run, the ordinary bench in a process of its own, in this worker's scratch; its
    record and its files as bytes, for the head to write into its --out (no shared file system).
    With `artifacts` (an fsspec URL: a path, s3://, gs://) the files go there instead, and only
    the run's report.json comes back."""
    root = scratch_root(Path(out))
    root.parent.mkdir(parents=True, exist_ok=True)
    # no folder shared between runs, so removing this one leaves nothing behind and races no other
    scratch = Path(tempfile.mkdtemp(prefix=f"{root.name}-{spec.key.replace('/', '-')}-", dir=root.parent))
    try:
        record = _run_bench(spec, variant, fc, scratch)
        files = {str(f.relative_to(scratch)): f.read_bytes() for f in sorted(scratch.rglob("*")) if f.is_file()}
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    result = {"record": record, "files": files, "scratch": str(scratch), "node": _node_id(), "code": str(ROOT)}
    if artifacts:
        base = f"{artifacts.rstrip('/')}/runs/{spec.key}"
        if "report.json" in files:  # as stored it names the store, not this scratch
            files["report.json"] = files["report.json"].decode().replace(
                json.dumps(str(scratch))[1:-1], json.dumps(base)[1:-1]).encode()
        result["artifacts"] = store(base, files)
        result["stored_bytes"] = sum(len(d) for d in files.values())
        result["files"] = {k: v for k, v in files.items() if k == "report.json"}
    return result


def store(base: str, files: dict[str, bytes]) -> str:
    """A run's files under an fsspec URL; the URL."""
    import fsspec  # heavy optional: a campaign with --artifacts only
    fs, root = fsspec.core.url_to_fs(base)
    for name, data in files.items():
        fs.makedirs(f"{root}/{name}".rsplit("/", 1)[0], exist_ok=True)
        with fs.open(f"{root}/{name}", "wb") as f:
            f.write(data)
    return base


def fetch(rec: dict) -> None:
    """A run whose files went to --artifacts, back into the head's folder (a worst run, for its
    report.html), its report.json then naming the head's copies."""
    import fsspec  # heavy optional: a campaign with --artifacts only
    base, run_dir = rec.get("artifacts"), Path(rec["dir"])
    if not base:
        return
    fs, root = fsspec.core.url_to_fs(base)
    for path in fs.find(root):
        local = run_dir / Path(path).relative_to(root)
        local.parent.mkdir(parents=True, exist_ok=True)
        local.write_bytes(fs.cat_file(path))
    report = run_dir / "report.json"
    report.write_text(report.read_text().replace(json.dumps(base)[1:-1], json.dumps(str(run_dir))[1:-1]))


def _node_id() -> str:
    import ray  # heavy optional: only inside a Ray task
    return ray.get_runtime_context().get_node_id()


def _run_bench(spec: RunSpec, variant: Variant, fc: str, out: Path) -> dict:
    vehicle = out / "vehicle.toml"
    vehicle.write_text(tomli_w.dumps(vehicle_overrides(read_toml(DEFAULT_VEHICLE), variant.vehicle, "vehicle")))
    cmd = [sys.executable, "-m", "hil.cli", "run", spec.plan, "--fc", fc_spec(fc, variant.params),
           "--seed", str(spec.seed), "--vehicle", str(vehicle), "--out", str(out),
           "--no-traces"]  # the worst runs get theirs at the end
    for fault in variant.faults:
        cmd += ["--fault", json.dumps(fault)]
    # the bench exits with its worker (a Ray worker is killed with SIGKILL on Ctrl-C): hil.cli sets
    # PR_SET_PDEATHSIG in the new process and turns the SIGTERM into the plan's teardown
    env = dict(os.environ, HIL_EXIT_WITH_PARENT=str(os.getpid()))
    # Ray runs its workers at nice 15, and a bench and its FC at nice 15 crawl behind anything
    # else on the machine (50x slower beside two busy loops, its imports too): the worker goes
    # back to the usual priority before it starts the run, where the machine allows it (root,
    # CAP_SYS_NICE, RLIMIT_NICE), so the run starts there
    try:
        os.setpriority(os.PRIO_PROCESS, 0, 0)
    except PermissionError:
        pass
    t0 = time.monotonic()
    with open(out / "run.log", "wb") as log:
        try:
            done = subprocess.run(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, timeout=RUN_TIMEOUT_S, env=env)
        except subprocess.TimeoutExpired:
            raise RunDied(f"{spec.key}: no result within {RUN_TIMEOUT_S:g} s (wall)") from None
    report = out / "report.json"
    if done.returncode not in (0, 1) or not report.exists():  # 1: a plan failed, reported; else it died
        tail = (out / "run.log").read_text(errors="replace").strip().splitlines()[-1:] or [""]
        raise RunDied(f"{spec.key}: `hil run` exited with {done.returncode}; its log ends: {tail[0][:200]}")
    plans = json.loads(report.read_text())["plans"]
    entry = plans[0] if plans else {"passed": False, "measurements": [], "error": "no plan ran"}
    skipped = entry.get("outcome") == "skipped"
    return {"key": spec.key, "plan": spec.plan_name, "variant": spec.variant, "seed": spec.seed,
            "passed": bool(entry.get("passed")) and not skipped, "skipped": skipped, "error": entry.get("error"),
            "measurements": entry.get("measurements", []), "wall_s": round(time.monotonic() - t0, 2)}


def keep(result: dict, run_dir: Path, transfer_s: float = 0.0) -> dict:
    """A run's result, as it came over Ray, into the head's folder: its files, its report's paths
    made the head's, its record (what `--resume` reads)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    for name, data in result["files"].items():
        path = run_dir / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if name == "report.json":  # it names the worker's scratch; the head's copy names the head's (or the store)
            where = result.get("artifacts") or str(run_dir)
            data = data.decode().replace(json.dumps(result["scratch"])[1:-1], json.dumps(where)[1:-1]).encode()
        path.write_bytes(data)
    plans = json.loads((run_dir / "report.json").read_text())["plans"] if "report.json" in result["files"] else []
    rec = dict(result["record"], dir=str(run_dir), node=result["node"], code=result["code"],
               recording=plans[0].get("artifacts", {}).get("mcap") if plans else None,
               shipped_bytes=sum(len(d) for d in result["files"].values()), transfer_s=round(transfer_s, 4),
               **({"artifacts": result["artifacts"], "stored_bytes": result["stored_bytes"]} if "artifacts" in result else {}))
    (run_dir / "record.json").write_text(json.dumps(rec, indent=1))
    return rec


def died_record(spec: RunSpec, out_dir: Path, why: str) -> dict:
    """A run whose bench died twice: counted, failed."""
    return {"key": spec.key, "plan": spec.plan_name, "variant": spec.variant, "seed": spec.seed, "passed": False,
            "skipped": False, "error": f"died: {why}", "measurements": [], "dir": str(out_dir), "recording": None,
            "wall_s": None}


# --- the campaign on Ray -------------------------------------------------------------------
class ClusterError(ValueError):
    """The Ray cluster could not be joined; one line saying what is missing and where."""


def _join(ray, address: str) -> None:
    """Join a running cluster. The code goes to the workers with the job (runtime_env working_dir:
    this repository as git sees it); each node has the bench's venv and native core installed
    (docs/campaigns.md)."""
    try:
        ray.init(address=address, log_to_driver=False, runtime_env={"working_dir": str(ROOT)})
    except ray.exceptions.AuthenticationError:
        path = os.environ.get("RAY_AUTH_TOKEN_PATH")
        where = (f"RAY_AUTH_TOKEN_PATH={path} ({'found' if Path(path).exists() else 'no such file'})" if path else
                 f"RAY_AUTH_TOKEN_PATH unset, {Path.home() / '.ray' / 'auth_token'} "
                 f"({'found' if (Path.home() / '.ray' / 'auth_token').exists() else 'no such file'})")
        raise ClusterError(f"hil campaign --address {address}: the cluster asks for its token, and this machine has "
                           f"none it accepts ({where}); run `ray get-auth-token` on the head and put it in one of "
                           f"those (docs/campaigns.md)") from None


def _unpin_if_gone(ray, resources: dict[str, float], pending: dict, retried: dict[str, str], submit: Callable) -> None:
    """Runs pinned to nodes that are gone wait for ever (Ray keeps an infeasible task queued):
    once no live node offers the resources, each not yet retried goes anywhere, counted."""
    alive = ray.cluster_resources()
    if all(alive.get(k, 0.0) >= v for k, v in resources.items()):
        return
    why = f"no live node offers {resources} any more (its node died): run where there is room"
    for ref, s in list(pending.items()):
        if s.key not in retried:
            ray.cancel(ref, force=True)
            del pending[ref]
            retried[s.key] = why
            pending[submit(s)] = s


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
                 resume: bool = False, say: Callable[[str], None] = print, tty: bool = False,
                 resources: dict[str, float] | None = None, artifacts: str | None = None) -> dict:
    """Run every run not done yet on Ray, write the results; the summary (campaign.json's).
    `resources`: Ray custom resources each first attempt asks for (a node that offers them);
    `artifacts`: an fsspec URL the runs' files go to instead of the head's folder."""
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
    retried: dict[str, str] = {}   # run key -> why its first attempt died
    if todo:
        if address:
            _join(ray, address)
        else:
            # "local": a Ray of its own, even where `ray start` left a cluster (ray.init would join it)
            ray.init(address="local", num_cpus=workers or os.cpu_count(), include_dashboard=False,
                     log_to_driver=False)
        # SIGTERM (a batch scheduler, kill) stops it as Ctrl-C does; after ray.init, which sets its own
        signal.signal(signal.SIGTERM, _as_ctrl_c)
        # retried here, not by Ray, so the summary can say which were and why
        task = ray.remote(num_cpus=1, max_retries=0)(run_one)
        # the plan by its path in the repository: a worker elsewhere runs its own copy (runtime_env)
        rel = lambda s: dataclasses.replace(s, plan=os.path.relpath(Path(s.plan).resolve(), ROOT))
        submit = lambda s: (task.options(resources=resources) if resources and s.key not in retried else task).remote(
            rel(s), c.variant(s.variant), c.fc, str(out), artifacts)
        pending = {submit(s): s for s in todo}
        try:
            while pending:
                if resources:
                    _unpin_if_gone(ray, resources, pending, retried, submit)
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in ready:
                    s = pending.pop(ref)
                    try:
                        t_get = time.perf_counter()
                        result = ray.get(ref)  # the run's bytes, from its node's object store
                        rec = keep(result, out / "runs" / s.key, time.perf_counter() - t_get)
                    except (RunDied, ray.exceptions.RayError) as exc:  # its bench, its worker or its node died
                        why = str(exc).strip().splitlines()[-1][:300]
                        # a lost node is not the run's doing: tried again until it lands on a live one
                        node_lost = isinstance(exc, ray.exceptions.NodeDiedError) or "node it was running on is dead" in why
                        tries = retried.get(s.key, "").count("; ") + 1 if s.key in retried else 0
                        if s.key not in retried or (node_lost and tries < NODE_LOST_TRIES):
                            retried[s.key] = f"{retried[s.key]}; {why}" if s.key in retried else why
                            pending[submit(s)] = s
                            continue
                        rec = died_record(s, out / "runs" / s.key, why)
                        (out / "runs" / s.key).mkdir(parents=True, exist_ok=True)
                        (out / "runs" / s.key / "record.json").write_text(json.dumps(rec, indent=1))
                    if s.key in retried:
                        rec["retried"] = retried[s.key]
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
            tidy_scratch(out)
    return write_results(c, [records[s.key] for s in specs], out, fetch=fetch)


