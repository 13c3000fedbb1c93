"""`hil campaign` (hil/campaign/runner.py): campaign files checked in one line, a small campaign through
local Ray whose aggregates are recomputed here from each run's own report.json, --resume, a run
whose bench is killed (kill -9) run again while the campaign finishes, a cluster joined with its
token (and refused without), the runs' files to a store, and two Ray nodes on this machine with
no shared scratch, the second killed mid-campaign."""
import csv
import json
import os
import pty
import re
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hil.campaign.model import CampaignError, load_campaign, quantile, wilson
from hil.campaign.cluster import LocalCluster, Node, can_unshare_mounts
from hil.campaign.runner import ROOT, run_campaign, scratch_root
from hil.campaign.report import write_results
from hil.record.runfile import read_run

SMALL = """
name: small
plans: [mode_switch_rules, faults_can_node_lost]
seeds: {from: 1, to: 2}  # 8 runs; the campaign test below narrows it to its first plan (4 runs)
variants:
  nominal: {}
  heavy_soft:
    vehicle: {vehicle.mass_total_kg: 3.058, battery.soc_initial: 0.5}
    params: {GND_KV: 0.1}
min_pass_rate: 0.5
"""


HIL = Path(sys.executable).with_name("hil")


def _on_a_terminal(cmd: list[str], timeout_s: float = 600.0) -> str:
    """Run cmd with its stdout and stderr on a pseudo-terminal; all it wrote."""
    master, slave = pty.openpty()
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, cwd=ROOT)
    os.close(slave)
    chunks, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([master], [], [], 1.0)
        if ready:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: the other side closed
                break
            if not data:
                break
            chunks.append(data)
        elif proc.poll() is not None:
            break
    os.close(master)
    assert proc.wait(timeout=60) == 0, b"".join(chunks).decode(errors="replace")[-2000:]
    return b"".join(chunks).decode(errors="replace")


def _file(tmp_path: Path, text: str, name: str = "c.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("body, field, why", [
    ("plans: [ground_recovery]\nseeds: [1]\nvariants: {a: {}}\nworkers: 3\n", "workers", "unknown field"),
    ("seeds: [1]\nvariants: {a: {}}\n", "plans", "missing"),
    ("plans: [no_such_plan]\nseeds: [1]\nvariants: {a: {}}\n", "plans", "no plan 'no_such_plan'"),
    ("plans: [ground_recovery]\nseeds: [1.5]\nvariants: {a: {}}\n", "seeds", "expected a list of integers"),
    ("plans: [ground_recovery]\nseeds: {from: 4, to: 2}\nvariants: {a: {}}\n", "seeds", "empty range"),
    ("plans: [ground_recovery]\nseeds: [1]\nvariants: {a: {gains: {}}}\n", "variants.a.gains", "unknown field"),
    ("plans: [ground_recovery]\nseeds: [1]\nvariants: {a: {vehicle: {vehicle.mass_kg: 3}}}\n",
     "variants.a.vehicle.vehicle.mass_kg", "no field 'vehicle.mass_kg'"),
    ("plans: [ground_recovery]\nseeds: [1]\nvariants: {a: {vehicle: {battery.soc_initial: 1.5}}}\n",
     "variants.a.vehicle: battery.soc_initial", "1.5 outside 0..1"),
    ("plans: [ground_recovery]\nseeds: [1]\nvariants: {a: {params: {GND_KX: 1}}}\n", "variants.a.params.GND_KX",
     "unknown FC parameter"),
    ("plans: [ground_recovery]\nseeds: [1]\nvariants: {a: {}}\nmin_pass_rate: 2\n", "min_pass_rate", "in 0..1"),
    ("plans: [ground_recovery\n", "<syntax>", ""),
    ("plans: [ground_recovery]\nseeds: [1]\nvariants: {a: {faults: [{fault: sensor, sensor: imu, kind: nois}]}}\n",
     "variants.a.faults[0]", "kind: unknown 'nois'"),
    ("plans: [ground_recovery]\nseeds: [1]\nvariants: {a: {faults: [{fault: link, link: gcs, drop: 2}]}}\n",
     "variants.a.faults[0]", "drop is a probability in 0..1"),
    ("plans: [ground_recovery]\nseeds: [1]\nvariants: {a: {faults: [{fault: fc, at_s: 2, down: 1}]}}\n",
     "variants.a.faults[0]", "unknown field 'down'"),
    ("plans: [ground_recovery]\nseeds: [1]\nfc: nosuch\nvariants: {a: {}}\n", "fc", "unknown flight controller"),
    ("plans: [ground_recovery]\nseeds: [1]\nfc: loopback:realtime\nvariants: {a: {}}\n", "fc", "wall clock"),
    ("plans: [px4_gps_lost]\nseeds: [1]\nfc: px4-sitl\nvariants: {a: {params: {mpc_xy_p: 1}}}\n",
     "variants.a.params.mpc_xy_p", "not a firmware parameter name"),
])
def test_a_bad_campaign_file_fails_at_once_naming_the_file_and_the_field(tmp_path, body, field, why):
    p = _file(tmp_path, body)
    with pytest.raises(CampaignError) as exc:
        load_campaign(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: {field}: ") and why in msg and "\n" not in msg, msg


def test_plans_and_seeds_on_the_command_line_narrow_a_campaign(tmp_path):
    c = load_campaign(_file(tmp_path, SMALL), plans="mode_switch_rules", seeds="2-3")
    assert [Path(p).name for p in c.plans] == ["test_mode_switch_rules.py"] and c.seeds == (2, 3)
    assert len(c.runs()) == 1 * 2 * 2
    with pytest.raises(ValueError, match="expected A-B"):
        load_campaign(_file(tmp_path, SMALL), seeds="two")
    both = load_campaign(_file(tmp_path, SMALL), plans="faults_can_node_lost, mode_switch_rules")  # a comma list
    assert sorted(Path(p).name for p in both.plans) == ["test_faults_can_node_lost.py", "test_mode_switch_rules.py"]


def test_wilson_interval_and_quantiles():
    lo, hi = wilson(3, 3)
    assert lo == pytest.approx(0.4385, abs=1e-4) and hi == 1.0
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson(16, 32)
    assert lo == pytest.approx(0.3359, abs=1e-3) and hi == pytest.approx(0.6641, abs=1e-3)
    xs = [3.0, 1.0, 4.0, 1.5, 9.0, 2.6]
    for q in (0.05, 0.5, 0.95):
        assert quantile(xs, q) == pytest.approx(float(np.quantile(xs, q)))


def test_a_pass_rate_below_the_campaigns_floor_is_reported(tmp_path):
    c = load_campaign(_file(tmp_path, SMALL))
    m = lambda v: [{"name": "x", "value": v, "unit": "s", "low": None, "high": 2.0, "passed": v <= 2.0}]
    recs = [{"key": f"nominal/ground/seed-{s}", "plan": "ground", "variant": "nominal", "seed": s,
             "passed": v <= 2.0, "skipped": False, "measurements": m(v), "dir": str(tmp_path / str(s)),
             "recording": None} for s, v in ((1, 1.0), (2, 2.5), (3, 2.4))]
    summary = write_results(c, recs, tmp_path / "out")
    g = summary["groups"][0]
    assert g["pass_rate"] == pytest.approx(1 / 3) and summary["below_min_pass_rate"] == ["ground/nominal"]
    assert g["worst"]["seed"] == 2  # failed, and the furthest past its limit
    assert "below min_pass_rate: ground/nominal" in (tmp_path / "out" / "campaign.html").read_text()


def _reports(out: Path) -> dict[str, dict]:
    """Each run's own report.json, by run key."""
    found = {}
    for rep in out.glob("runs/*/*/seed-*/report.json"):
        v, p, s = rep.parent.relative_to(out / "runs").parts
        found[f"{v}/{p}/{s}"] = json.loads(rep.read_text())["plans"][0]
    return found


def _kill_one_bench(out: Path, seed: int, killed: list[int], finished: threading.Event) -> None:
    """kill -9 of the first bench of this seed to start, mid-run (however long the machine takes
    to get there: no wall-time limit, only the campaign's end)."""
    while not killed and not finished.is_set():
        ps = subprocess.run(["pgrep", "-f", f"hil.cli run .* --seed {seed} .*{scratch_root(out)}"], capture_output=True,
                            text=True)
        pids = [int(p) for p in ps.stdout.split()]
        if pids:
            time.sleep(1.0)  # in its plan by now
            os.kill(pids[0], signal.SIGKILL)
            killed.append(pids[0])
        time.sleep(0.05)


def test_a_small_campaign_through_local_ray_matches_each_runs_report_survives_a_kill_and_resumes(tmp_path):
    c = load_campaign(_file(tmp_path, SMALL), plans="mode_switch_rules")
    out = tmp_path / "out"
    killed: list[int] = []
    finished = threading.Event()
    killer = threading.Thread(target=_kill_one_bench, args=(out, 2, killed, finished), daemon=True)
    killer.start()
    try:  # from the command line on a terminal (a pty): the progress bar, then the table
        text = _on_a_terminal([str(HIL), "campaign", str(c.source), "--plans", "mode_switch_rules", "--out", str(out),
                               "--workers", "2"])
    finally:
        finished.set()
        killer.join()
    summary = json.loads((out / "campaign.json").read_text())
    assert "0 done before, 4 to run" in text
    bars = re.findall(r"\rcampaign \[([#-]{24})\] (\d+)/4 done, (\d) running, pass rate (\d+)%, ETA (\d+ s|-)", text)
    assert bars and bars[-1][:4] == ("#" * 24, "4", "0", "100"), text[-2000:]
    assert re.search(r"mode_switch_rules\s+heavy_soft\s+2/2", text)
    # the killed run was run again and ran whole: no run is counted as died, and the summary says which
    assert killed, "no bench of seed 2 was seen to kill"
    records = [json.loads(p.read_text()) for p in out.glob("runs/*/*/seed-*/record.json")]
    assert len(records) == 4 and not any(str(r.get("error") or "").startswith("died") for r in records)
    [(key, why)] = summary["retried"].items()
    assert key.endswith("seed-2") and "exited with -9" in why, summary["retried"]
    # every run's files came over Ray into --out, its report naming them there
    assert all(Path(r["recording"]).exists() and Path(r["recording"]).is_relative_to(out) for r in records)
    assert all(r["shipped_bytes"] > 100_000 for r in records)
    root = scratch_root(out)  # every run's scratch removed, the killed run's too: nothing left in /tmp
    assert not list(root.parent.glob(f"{root.name}*"))
    reports = _reports(out)
    assert len(reports) == 1 * 2 * 2 == summary["runs"]
    assert summary["passed"] == 4, [r.get("error") for r in reports.values() if not r["passed"]][:2]
    for g in summary["groups"]:
        mine = {k: r for k, r in reports.items() if k.startswith(f"{g['variant']}/{g['plan']}/")}
        assert g["runs"] == len(mine) == 2 and g["passed"] == sum(r["passed"] for r in mine.values())
        for m in g["measurements"]:
            vals = [x["value"] for r in mine.values() for x in r["measurements"] if x["name"] == m["name"]]
            assert m["n"] == len(vals) == 2
            assert (m["min"], m["max"]) == (min(vals), max(vals)) and m["p50"] == pytest.approx(float(np.median(vals)))
            assert m["within"] == sum(x["passed"] for r in mine.values() for x in r["measurements"]
                                      if x["name"] == m["name"]) / 2
    # the variant ran on its own vehicle file and FC parameters
    run = out / "runs" / "heavy_soft" / "mode_switch_rules" / "seed-1"
    assert "mass_total_kg = 3.058" in (run / "vehicle.toml").read_text()
    meta = json.loads((run / "report.json").read_text())["meta"]
    assert meta["fc"] == "loopback:GND_KV=0.1" and meta["vehicle"] == str(run / "vehicle.toml")
    with open(out / "campaign.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == sum(len(r["measurements"]) for r in reports.values())
    page = (out / "campaign.html").read_text()
    assert "mode_switch_rules" in page and "heavy_soft" in page and "hil view" in page and "<svg" in page

    # --resume with nothing left to run starts no Ray and rewrites the results from the records kept
    # (a resume that runs what is missing is the two-node test's)
    said: list[str] = []
    first = (out / "campaign.json").read_text()
    run_campaign(c, out, workers=2, resume=True, say=said.append)
    assert "4 done before, 0 to run" in said[0] and (out / "campaign.json").read_text() == first


@pytest.fixture
def two_nodes(tmp_path):
    """A head and a second node (one CPU each: one Ray worker a job on each, each worker a second
    of CPU to start), the second with a custom resource its runs are pinned to and its run scratch
    a tmpfs the head cannot see (hil/campaign/cluster.py)."""
    if not can_unshare_mounts():
        pytest.skip("`unshare -m` is refused here: no private scratch for the second node")
    scratch = tmp_path / "second-scratch"
    with LocalCluster(tmp_path / "cluster", [Node(cpus=1), Node(cpus=1, resources='{"second": 1}',
                                                                 private_scratch=scratch)]) as cluster:
        yield {"cluster": cluster, "address": cluster.address, "env": cluster.env, "scratch": scratch}


def _records(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in out.glob("runs/*/*/seed-*/record.json")]


def _a_client_without_the_token_is_refused_in_one_line(tmp_path: Path, address: str) -> None:
    c = _file(tmp_path, "plans: [ground_recovery]\nseeds: [1]\nvariants: {nominal: {}}\n", "no-token.yaml")
    home = tmp_path / "another-machine"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")} | {"HOME": str(home)}
    done = subprocess.run([str(HIL), "campaign", str(c), "--out", str(tmp_path / "no-token"), "--address", address],
                          cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 2, done.stdout[-1000:] + done.stderr[-1000:]
    [line] = [x for x in done.stderr.splitlines() if x.startswith("hil:")]
    assert "asks for its token" in line and "ray get-auth-token" in line
    assert f"{home}/.ray/auth_token (no such file)" in line and "RAY_AUTH_TOKEN_PATH unset" in line


def _a_fault_variant_reaches_every_run_and_its_report(tmp_path: Path, address: str, env: dict[str, str]) -> None:
    """Joined to a running cluster (`--address`), a variant's faults go to each of its runs (`hil run
    --fault`), are recorded, and move the measurement they should: extra gyro noise makes the
    balancing wheels buzz past their limit."""
    c = load_campaign(_file(tmp_path, """
plans: [ground_recovery]
seeds: [1]
variants:
  nominal: {}
  noisy_gyro:
    faults: [{fault: sensor, sensor: imu, kind: noise, value: 0.05, at_s: 3}]
""", "faults.yaml"))
    out = tmp_path / "faults"
    done = subprocess.run([str(HIL), "campaign", str(c.source), "--out", str(out), "--address", address], cwd=ROOT,
                          capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    port = address.rpartition(":")[2]  # not a Ray of its own (Ray names the node by its own address)
    assert re.search(rf"Connecting to existing Ray cluster at address: [\d.]+:{port}\b", done.stderr), done.stderr
    summary = json.loads((out / "campaign.json").read_text())
    by = {g["variant"]: {m["name"]: m for m in g["measurements"]} for g in summary["groups"]}
    buzz = "wheel_torque_buzz_rms_nm"
    assert by["nominal"][buzz]["within"] == 1.0 and by["noisy_gyro"][buzz]["within"] == 0.0
    assert by["noisy_gyro"][buzz]["p50"] > 3 * by["nominal"][buzz]["p50"]
    report = json.loads((out / "runs" / "noisy_gyro" / "ground_recovery" / "seed-1" / "report.json").read_text())
    assert report["meta"]["faults"] == [{"fault": "sensor", "sensor": "imu", "kind": "noise", "value": 0.05, "at_s": 3}]
    run = read_run(report["plans"][0]["artifacts"]["mcap"])
    started = [e for e in run.events if e.get("event") == "fault" and e.get("phase") == "start"]
    assert [(e["sensor"], e["kind"], round(e["time_s"], 3)) for e in started] == [("imu", "noise", 3.0)]
    assert "fault {" in (out / "campaign.html").read_text()


def test_a_campaign_across_two_nodes_needs_no_shared_scratch_and_survives_losing_one(tmp_path, two_nodes):
    """One cluster for three things, since a Ray cluster takes about 10 s to start: a client without
    its token is refused; a fault variant reaches its runs; then the two-node campaign."""
    _a_client_without_the_token_is_refused_in_one_line(tmp_path, two_nodes["address"])
    _a_fault_variant_reaches_every_run_and_its_report(tmp_path, two_nodes["address"], two_nodes["env"])
    c = _file(tmp_path, """
name: two_nodes
plans: [mode_switch_rules, faults_can_node_lost]
seeds: [1, 2, 3]
variants:
  nominal: {}
  heavy: {vehicle: {vehicle.mass_total_kg: 3.058}}
""")
    out = tmp_path / "out"
    cmd = [str(HIL), "campaign", str(c), "--out", str(out), "--address", two_nodes["address"]]
    env = two_nodes["env"]
    log = open(tmp_path / "campaign.log", "w")  # Ray says a lot: a pipe nobody reads would block it
    campaign = subprocess.Popen([*cmd, "--resources", '{"second": 1}'], cwd=ROOT, env=env, stdout=log,
                                stderr=subprocess.STDOUT, text=True)
    # the second node's raylet killed once two of its runs are in; Ctrl-C once six are
    killed = interrupted = False
    deadline = time.monotonic() + 600.0
    while campaign.poll() is None and time.monotonic() < deadline:
        n = len(_records(out))
        if n >= 2 and not killed:
            killed = bool(two_nodes["cluster"].kill_node(1))
        if n >= 6 and killed and not interrupted:
            campaign.send_signal(signal.SIGINT)
            interrupted = True
        time.sleep(0.2)
    campaign.wait(timeout=120)
    log.close()
    said = (tmp_path / "campaign.log").read_text()
    assert killed and interrupted and campaign.returncode == 130, said[-3000:]
    first = {r["key"]: r for r in _records(out)}
    assert 6 <= len(first) < 12, said[-2000:]
    done = subprocess.run([*cmd[:3], "--resume", str(out), "--address", two_nodes["address"]], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    records = _records(out)
    summary = json.loads((out / "campaign.json").read_text())
    assert len(records) == summary["runs"] == 12 and summary["passed"] == 12, [r.get("error") for r in records]
    assert all(first[k] == r for r in records if (k := r["key"]) in first)  # kept, not run twice
    # the runs on the second node were retried on the head, and the summary says why
    second = {r["node"] for r in first.values() if not r.get("retried")}
    retried = summary["retried"]
    assert retried and all(r["node"] not in second for r in records if r["key"] in retried), retried
    assert all("died" in why or "node" in why.lower() or "worker" in why.lower() for why in retried.values()), retried
    # every file in the head's folder, shipped over Ray: the second node's scratch was not even visible
    assert not any(two_nodes["scratch"].iterdir())
    root = scratch_root(out)  # and the head's own, the runs its killed and cancelled workers left too, tidied
    assert not list(root.parent.glob(f"{root.name}*"))
    for r in records:
        assert Path(r["recording"]).exists() and Path(r["recording"]).is_relative_to(out) and r["shipped_bytes"] > 0
        assert Path(r["code"]) != ROOT  # the code came with the job (runtime_env working_dir)
    worst = summary["groups"][0]["worst"]
    assert "<img" in next(Path(worst["dir"]).rglob("report.html")).read_text()


def test_a_campaigns_files_can_go_to_a_store_and_the_worst_run_is_fetched_for_its_report(tmp_path):
    """`--artifacts URL` (fsspec): the runs' files go there, the head's folder keeps the records
    and the links, and the worst run's files come back for its report.html."""
    c = load_campaign(_file(tmp_path, "plans: [mode_switch_rules]\nseeds: [1]\nvariants: {nominal: {}}\n"))
    out, store = tmp_path / "out", tmp_path / "store"
    summary = run_campaign(c, out, workers=1, say=lambda s: None, artifacts=str(store))
    assert summary["passed"] == 1
    [rec] = _records(out)
    stored = sorted(str(p.relative_to(store)) for p in store.rglob("*") if p.is_file())
    assert "runs/nominal/mode_switch_rules/seed-1/mode_switch_rules/run.mcap" in stored
    assert rec["artifacts"] == f"{store}/runs/nominal/mode_switch_rules/seed-1" and rec["stored_bytes"] > 100_000
    assert rec["shipped_bytes"] < 20_000  # over Ray: the report only
    run_dir = Path(rec["dir"])  # the worst (the only) run, fetched back: its report.html has its plot
    assert (run_dir / "mode_switch_rules" / "run.mcap").exists()
    assert "<img" in (run_dir / "mode_switch_rules" / "report.html").read_text()
