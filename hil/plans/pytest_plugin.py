"""pytest plugin of the bench (in the manner of labgrid's): options, fixtures, marker, report.

Plans ask for `bench`, `vehicle` and `measure`; `--fc` decides what flight controller they
meet. Measurements go into one PlanRecord per plan, which fails the test when a measurement
is out of limits and feeds both OUT/report.json and the JUnit XML.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Callable, Iterator

import pytest
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from bridges.signing import SigningConfig, SigningError
from sim_server.vehicle import DEFAULT_VEHICLE, ConfigError, load_vehicle

from hil.bench.bench import Bench, BenchConfig
from hil.targets.base import FcTargetError
from hil.targets.registry import check_target_spec, fc_spec, make_target
from hil.bench.faults import PlannedFault, fault_from_spec
from hil.inspect.html_report import write_html_report, write_traces
from hil.record.results import Measurement, PlanRecord, write_junit, write_report

RECORDS = pytest.StashKey[list]()
RECORD_ATTR = "hil_plan_record"  # a report attribute: xdist serialises the report's __dict__
ITEM_RECORD = pytest.StashKey[PlanRecord]()


def pytest_addoption(parser: pytest.Parser) -> None:
    g = parser.getgroup("hil", "DoubleBee HIL bench")
    g.addoption("--fc", default="loopback", help="flight controller target (default: loopback, the emulated FC)")
    g.addoption("--out", default="runs/pytest", help="output folder: OUT/<plan>/run.mcap and OUT/report.json")
    g.addoption("--seed", type=int, default=1, help="seed of sensor noise and biases (default 1)")
    g.addoption("--vehicle", default=str(DEFAULT_VEHICLE), help="vehicle parameter file")
    g.addoption("--real-can-node", action="append", default=[], metavar="NAME",
                help="a CAN actuator node that is real hardware (not emulated; its measured angle drives the sim): "
                     "tilt_left or tilt_right; repeatable")
    g.addoption("--gcs-client", default=None, choices=("pymavlink", "mavsdk"),
                help="ground-station client of every plan (default: what the plan's gcs_client marker asks, "
                     "else pymavlink)")
    g.addoption("--signing-key", default=None, help="MAVLink 2 signing key file for the HIL and GCS links "
                                                    "(64 hex digits or a passphrase)")
    g.addoption("--fault", action="append", default=[], metavar="JSON",
                help='a fault in every plan, as a campaign variant gives it: {"fault": "sensor", "sensor": "gps", '
                     '"kind": "noise", "value": 2.0, "at_s": 5, "for_s": 10} (docs/faults.md); repeatable')
    g.addoption("--live-view", default=None, metavar="SPEC",
                help="stream each plan to a Rerun viewer as it flies: spawn, grpc:URL or serve:[HOST:]PORT "
                     "(hil run --view, --view-url, --view-serve)")
    g.addoption("--no-traces", action="store_true",
                help="no traces plot in report.html (each costs about a second; a campaign plots its worst runs)")


PROGRESS = pytest.StashKey[object]()


def pytest_collection_finish(session: pytest.Session) -> None:
    """A rich progress line over the plans, on a terminal only: CI logs stay plain."""
    plans = [i for i in session.items if i.get_closest_marker("hil")]
    if not plans or not sys.stderr.isatty() or session.config.getoption("collectonly"):
        return
    progress = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} plans"),
                        TimeElapsedColumn(), console=Console(stderr=True), transient=True)
    progress.add_task("HIL plans", total=len(plans))
    progress.start()
    session.config.stash[PROGRESS] = progress


@pytest.hookimpl(trylast=True)
def pytest_runtest_teardown(item: pytest.Item) -> None:
    progress = item.config.stash.get(PROGRESS, None)
    if progress is not None and item.get_closest_marker("hil"):
        progress.update(progress.task_ids[0], advance=1, description=f"HIL plans: {plan_name(item)} done")


def pytest_unconfigure(config: pytest.Config) -> None:
    progress = config.stash.get(PROGRESS, None)
    if progress is not None:
        progress.stop()


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "hil: a HIL test plan; it runs against the --fc flight controller")
    config.addinivalue_line("markers", "gcs_client(name): the plan's ground station: pymavlink or mavsdk")
    config.addinivalue_line("markers", "firmware(name): the firmware whose modes the plan flies: doublebee "
                                       "(default: the emulated FC, a DoubleBee Cube) or ardupilot (--fc ardupilot-sitl)")
    config.addinivalue_line("markers", "fc_options(NAME=VALUE, ...): options the plan adds to the --fc target "
                                       "(px4-hitl's baud=115200)")
    config.addinivalue_line("markers", "realtime: a plan for a flight controller on the wall clock (PX4 HITL, a "
                                       "Cube on serial); skipped on a lockstep target")
    config.stash[RECORDS] = []
    config.pluginmanager.register(_RecordCollector(config.stash[RECORDS]), "hil-record-collector")
    # wrong options fail once, in one line, before any plan runs
    try:
        load_vehicle(config.getoption("--vehicle"))
        check_target_spec(config.getoption("--fc"))
        if config.getoption("--signing-key"):
            SigningConfig.from_key_file(config.getoption("--signing-key"))
        for text in config.getoption("--fault"):  # each plan gets its own (the fixture), checked once here
            planned_fault(text)
    except (ConfigError, FcTargetError, SigningError, ValueError) as exc:
        raise pytest.UsageError(str(exc)) from None


def planned_fault(text: str) -> PlannedFault:
    """One `--fault JSON`; ValueError naming it."""
    try:
        return fault_from_spec(json.loads(text))
    except (ValueError, TypeError) as exc:  # json.JSONDecodeError is a ValueError
        raise ValueError(f"--fault {text}: {exc}") from None


def plan_name(item: pytest.Item) -> str:
    stem = Path(str(item.fspath)).stem
    stem = stem[5:] if stem.startswith("test_") else stem
    func = getattr(item, "originalname", item.name)
    return stem if func == f"test_{stem}" else f"{stem}::{item.name}"


@pytest.fixture
def plan_record(request: pytest.FixtureRequest) -> PlanRecord:
    rec = PlanRecord(name=plan_name(request.node))
    request.node.stash[ITEM_RECORD] = rec
    return rec


@pytest.fixture
def measure(request: pytest.FixtureRequest, plan_record: PlanRecord,
            record_property: Callable) -> Callable[..., Measurement]:
    """measure(name, value, unit, low=None, high=None): record a measurement with its limits.

    It goes into the plan's record (report.json, JUnit) and, at the sim time it was taken,
    into the run's recording as a `measurement` event (shown by hil view)."""
    bench = request.getfixturevalue("bench") if "bench" in request.fixturenames else None

    def _measure(name: str, value: float, unit: str, low: float | None = None,
                 high: float | None = None) -> Measurement:
        m = Measurement(name, float(value), unit, low, high)
        plan_record.measurements.append(m)
        record_property(name, json.dumps(m.to_json()))
        if bench is not None:
            bench.event("measurement", **m.to_json())
        return m
    return _measure


@pytest.fixture
def bench(request: pytest.FixtureRequest, plan_record: PlanRecord) -> Iterator[Bench]:
    opt = request.config.getoption
    out_dir = Path(opt("--out")) / plan_record.name.replace("::", "__")
    marker = request.node.get_closest_marker("gcs_client")
    client = opt("--gcs-client") or (marker.args[0] if marker else "pymavlink")
    key = opt("--signing-key")
    wanted = request.node.get_closest_marker("firmware")
    wanted_fw = wanted.args[0] if wanted else "doublebee"
    target = make_target(opt("--fc"), out_dir)
    if target.firmware != wanted_fw:
        pytest.skip(f"a plan for {wanted_fw} firmware; --fc {opt('--fc')} runs {target.firmware}")
    if request.node.get_closest_marker("realtime") and target.lockstep:
        pytest.skip(f"a plan for a flight controller in real time (--fc px4-hitl, or a Cube on serial); "
                    f"--fc {opt('--fc')} runs in lockstep")
    options = request.node.get_closest_marker("fc_options")  # the target's own options, once it is the plan's
    fc = fc_spec(opt("--fc"), options.kwargs if options else {})
    if options:
        target = make_target(fc, out_dir)
    why = target.unavailable()
    if why:
        pytest.skip(why)
    b = Bench(BenchConfig(out_dir=out_dir, fc=fc, seed=opt("--seed"), vehicle_path=Path(opt("--vehicle")),
                          real_can_nodes=tuple(opt("--real-can-node")), gcs_client=client, plan=plan_record.name,
                          signing_key=Path(key) if key else None, view=opt("--live-view")))
    plan_record.artifacts["gcs_client"] = client
    wall0 = time.perf_counter()
    b.start()
    try:
        for planned in map(planned_fault, opt("--fault")):  # a campaign's fault variant: in every plan alike
            at_s = planned.at_s if planned.at_s is not None and planned.at_s > b.physics.time_s else None
            b.inject(planned.fault, at_s=at_s, for_s=planned.for_s)
        yield b
    finally:
        b.close()
        plan_record.sim_time_s = b.physics.time_s
        plan_record.wall_time_s = time.perf_counter() - wall0
        plan_record.artifacts["mcap"] = str(b.mcap_path)
        if opt("--no-traces"):
            plan_record.artifacts["no_traces"] = "1"
        elif b.mcap_path.exists():
            try:
                plan_record.artifacts["traces"] = str(write_traces(b.mcap_path, plan_record.name))
            except Exception as exc:  # a plot is a convenience: the report says why it has none
                plan_record.artifacts["traces_error"] = f"{type(exc).__name__}: {exc}"


@pytest.fixture
def vehicle(bench: Bench):
    return bench.vehicle


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Iterator[None]:
    outcome = yield
    rep = outcome.get_result()
    rec = item.stash.get(ITEM_RECORD, None)
    if rec is None:
        return
    if rep.when == "call":
        failed = rec.failed_measurements()
        if rep.passed and failed:
            rep.outcome = "failed"
            rep.longrepr = "measurements out of limits:\n" + "\n".join("  " + m.describe() for m in failed)
        rec.outcome = "skipped" if rep.skipped else rep.outcome
        if rep.failed:
            rec.error = call.excinfo.exconly() if call.excinfo else str(rep.longrepr)
    elif rep.failed:  # setup or teardown
        rec.outcome = "error"
        rec.error = rec.error or (call.excinfo.exconly() if call.excinfo else str(rep.longrepr))
    elif rep.skipped:  # in setup: the target cannot run this plan (another firmware, not installed)
        rec.outcome = "skipped"
        rec.error = rep.longrepr[2] if isinstance(rep.longrepr, tuple) else str(rep.longrepr)  # "Skipped: why"
    if rep.when == "teardown":
        # the finished record rides on the last report, which pytest-xdist carries from its
        # worker to the controller: one path to the report whether plans run in parallel or not
        setattr(rep, RECORD_ATTR, json.dumps(rec.to_json()))


class _RecordCollector:
    """Takes each plan's record off its teardown report, in this process or (pytest-xdist) the
    controller, which is given every worker's reports."""

    def __init__(self, records: list[PlanRecord]) -> None:
        self.records = records

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        record = getattr(report, RECORD_ATTR, None)
        if record is not None:
            self.records.append(PlanRecord.from_json(json.loads(record)))


def _records(config: pytest.Config) -> list[PlanRecord]:
    """The plan records to report, by name; none in an xdist worker (its controller reports)."""
    if hasattr(config, "workerinput"):
        return []
    return sorted(config.stash.get(RECORDS, []), key=lambda r: r.name)


def pytest_sessionfinish(session: pytest.Session) -> None:
    records = _records(session.config)
    if records:
        opt = session.config.getoption
        out = Path(opt("--out"))
        meta = {"fc": opt("--fc"), "seed": opt("--seed"), "vehicle": opt("--vehicle")}
        if opt("--fault"):
            meta["faults"] = [json.loads(f) for f in opt("--fault")]
        write_report(out / "report.json", records, meta)
        write_html_report(out / "report.json")  # and one per plan folder, beside its run.mcap
        for rec in records:
            mcap = rec.artifacts.get("mcap")
            if mcap:
                write_junit(Path(mcap).with_name("junit.xml"), [rec])


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    records = _records(config)
    if not records:
        return
    terminalreporter.section("HIL measurements")
    for rec in records:
        verdict = "SKIPPED" if rec.outcome == "skipped" else "PASS" if rec.passed else "FAIL"
        terminalreporter.write_line(f"{rec.name}: {verdict}")
        for m in rec.measurements:
            terminalreporter.write_line("  " + m.describe())
    terminalreporter.write_line(f"report: {Path(config.getoption('--out')) / 'report.json'}")
