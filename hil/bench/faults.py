"""One fault injector, one fault protocol: every fault the bench can inject goes through here.

A fault is a small dataclass: where it acts (`target`), its parameters, and three steps the
injector calls at sim times on the period's parts (hil/bench/parts.py): `start(parts)`,
`tick(parts)` at each period start while it is active, and `end(parts)`, which undoes it.
`check(parts)` runs first, at injection, and refuses a bad fault with one line naming it,
before anything has changed.

    fault = bench.inject(SensorFault("imu", "noise", 0.02))          # now, until ended
    bench.inject(CanNodeFault("wheel_left", "silent"), at_s=5.0)      # at 5 s of sim time
    bench.inject(LinkFault("gcs", LinkFaults(drop=0.5)), for_s=2.0)  # now, for 2 s
    bench.end_fault(fault)

Every start and every end is recorded alike: on /hil/faults (`time_s`, `target`, `phase`
start or end, and the fault's fields) and as a `fault` event (the log, report.html, hil view).
Where each kind acts and what the FC should do about it: docs/faults.md.
"""
from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from bridges.faults import FaultyLink, LinkFaults
from sim_server.faults import KINDS, SENSORS

from hil.bench.errors import FcLinkError

if TYPE_CHECKING:  # for annotations: the plan API's faults load no MuJoCo
    from hil.bench.parts import Parts


class Fault(ABC):
    target: ClassVar[str]

    def validate(self) -> None:
        """Refuse a fault whose own fields are wrong: ValueError naming the fault and why (no
        bench needed: a campaign file's faults are checked on loading)."""

    def check(self, parts: Parts) -> None:
        """Refuse a fault this bench cannot take: ValueError naming the fault and why."""
        self.validate()

    @abstractmethod
    def start(self, parts: Parts) -> None: ...

    def tick(self, parts: Parts) -> None:
        """At each period start while active; most faults act through the layer they set."""

    def end(self, parts: Parts) -> None:
        raise ValueError(f"{self}: cannot be ended; it ends by itself")

    def fields(self) -> dict[str, Any]:
        return {k: _plain(v) for k, v in dataclasses.asdict(self).items()}


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return list(v)
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def _one_of(what: str, value: str, allowed: tuple[str, ...] | list[str]) -> None:
    if value not in allowed:
        raise ValueError(f"{what}: unknown {value!r} (one of {', '.join(allowed)})")


@dataclass
class SensorFault(Fault):
    """`imu`, `mag`, `baro`, `range` or `gps`: `off`, `stuck`, extra `noise` of std `value`, a
    `bias` of `value` (SI units of the sensor; the GPS's in metres); applied in the sim from the
    next sensor sample (the GPS's from its next fix; `off` sends none: GPS-denied), on the HIL
    link and on the CAN sensor nodes alike (devices/sensor_nodes.py)."""
    target: ClassVar[str] = "sensor"
    sensor: str
    kind: str
    value: float = 0.0

    def validate(self) -> None:
        _one_of("sensor fault: sensor", self.sensor, SENSORS)
        _one_of("sensor fault: kind", self.kind, KINDS)
        if not math.isfinite(self.value):
            raise ValueError(f"sensor fault {self.sensor} {self.kind}: value must be finite, got {self.value!r}")

    NODE_KINDS: ClassVar[dict[str, str]] = {"mag": "compass", "baro": "baro", "range": "rangefinder", "gps": "gnss"}

    def check(self, parts: Parts) -> None:
        self.validate()
        nodes = parts.can.nodes
        on_can = nodes is not None and any(n.spec.kind == self.NODE_KINDS.get(self.sensor) for n in nodes.nodes)
        if parts.fc.endpoint is None and not on_can:
            raise ValueError(f"sensor fault {self.sensor} {self.kind}: the sensor models' faults act on the HIL "
                             f"link's sensors and the CAN sensor nodes, and {parts.target.describe()} has neither "
                             f"for {self.sensor}")

    def start(self, parts: Parts) -> None:
        parts.sensor_faults.set(self.sensor, self.kind, self.value)

    def end(self, parts: Parts) -> None:
        parts.sensor_faults.set(self.sensor, None)


@dataclass
class ActuatorFault(Fault):
    """A propeller motor's thrust times a factor; a tilt servo stuck where it is."""
    target: ClassVar[str] = "actuator"
    thrust_scale: tuple[float, float] = (1.0, 1.0)
    servo_stuck: tuple[bool, bool] = (False, False)

    def validate(self) -> None:
        if len(self.thrust_scale) != 2 or not all(0.0 <= k <= 2.0 for k in self.thrust_scale):
            raise ValueError(f"actuator fault: thrust_scale must be two factors in 0..2, got {self.thrust_scale!r}")
        if len(self.servo_stuck) != 2:
            raise ValueError(f"actuator fault: servo_stuck must be two flags, got {self.servo_stuck!r}")

    def start(self, parts: Parts) -> None:
        parts.plant.set_actuator_faults((float(self.thrust_scale[0]), float(self.thrust_scale[1])),
                                        (bool(self.servo_stuck[0]), bool(self.servo_stuck[1])))

    def end(self, parts: Parts) -> None:
        parts.plant.set_actuator_faults()


@dataclass
class CanNodeFault(Fault):
    """An emulated CAN node (tilt_left, tilt_right, wheel_left, wheel_right) `reset`s (silent and
    inert for down_s, then back with its uptime from zero), goes `silent` for good, or reports
    an `error` (health ERROR, error_count rising) and drives nothing (devices/can_nodes.py)."""
    target: ClassVar[str] = "can"
    KINDS: ClassVar[tuple[str, ...]] = ("reset", "silent", "error")
    node: str
    kind: str
    down_s: float = 0.2

    def validate(self) -> None:
        _one_of("CAN fault: kind", self.kind, self.KINDS)
        if not self.down_s > 0:
            raise ValueError(f"CAN fault {self.node} {self.kind}: down_s must be > 0, got {self.down_s!r}")

    def check(self, parts: Parts) -> None:
        if parts.can.nodes is None:
            raise ValueError(f"CAN fault {self.node} {self.kind}: no CAN bus on {parts.target.describe()}")
        self.validate()
        _one_of("CAN fault: node", self.node, [n.spec.name for n in parts.can.nodes.nodes])

    def start(self, parts: Parts) -> None:
        nodes = parts.can.nodes
        assert nodes is not None
        if self.kind == "reset":
            nodes.reset(self.node, parts.clock.now_us, self.down_s)
        elif self.kind == "silent":
            nodes.silence(self.node)
        else:
            nodes.fail(self.node)


@dataclass
class CanBusFault(Fault):
    """The CAN bus itself: `error_frames` puts `count` error frames on it (everyone sees them);
    `bus_off` is what a run of errors does to the bench nodes' side: 32 error frames, then
    down_s with those nodes off the bus. Error frames need the loopback hub (a real bus needs a
    hardware disruptor; SITL's multicast bus has none): there `bus_off` is the nodes' side alone."""
    target: ClassVar[str] = "can_bus"
    KINDS: ClassVar[tuple[str, ...]] = ("error_frames", "bus_off")
    BUS_OFF_ERRORS: ClassVar[int] = 32  # a transmitter's error counter climbs by 8 per error: past 255 after 32
    kind: str
    count: int = 1
    down_s: float = 0.1
    on_hub: bool = field(default=True, init=False, repr=False)  # error frames really put on the bus

    def validate(self) -> None:
        _one_of("CAN bus fault: kind", self.kind, self.KINDS)
        if not 0 < self.count <= 1000 or not self.down_s > 0:
            raise ValueError(f"CAN bus fault {self.kind}: count must be 1..1000 and down_s > 0")

    def check(self, parts: Parts) -> None:
        if parts.can.nodes is None:
            raise ValueError(f"CAN bus fault {self.kind}: no CAN bus on {parts.target.describe()}")
        self.validate()
        if parts.can.hub is None and self.kind == "error_frames":
            raise ValueError(f"CAN error frames need the bench's own CAN hub (loopback); {parts.target.describe()} "
                             f"has a real bus (error frames on a real bus need a hardware disruptor)")
        self.on_hub = parts.can.hub is not None

    def fields(self) -> dict[str, Any]:  # as recorded: the error frames actually put on the bus
        return {"kind": self.kind, "error_frames": self.errors if self.on_hub else 0,
                "down_s": self.down_s if self.kind == "bus_off" else 0.0}

    @property
    def errors(self) -> int:
        return self.BUS_OFF_ERRORS if self.kind == "bus_off" else self.count

    def start(self, parts: Parts) -> None:
        if parts.can.hub is not None:
            try:
                parts.can.hub.error_frames(self.errors)
            except (OSError, RuntimeError) as exc:  # the hub was stopped
                raise FcLinkError(f"CAN bus fault {self.kind!r}: {exc}") from exc
        if self.kind == "bus_off":
            assert parts.can.nodes is not None
            parts.can.nodes.bus_off(parts.clock.now_us, self.down_s)


@dataclass
class FcRestart(Fault):
    """The FC process is killed now and started again down_s of sim time later on the same
    links, as after a watchdog reset or a brown-out (hil/bench/life.py: what the bench does meanwhile)."""
    target: ClassVar[str] = "fc"
    down_s: float = 1.0
    kind: str = field(default="restart", init=False)

    def validate(self) -> None:
        if not self.down_s > 0:
            raise ValueError(f"FC restart: down_s must be > 0, got {self.down_s!r}")

    def start(self, parts: Parts) -> None:
        parts.life.kill(parts.plant.physics.time_s, self.down_s)


@dataclass
class LinkFault(Fault):
    """Faults between the bench and the FC on the `hil` or `gcs` link (bridges/faults.py);
    times inside `faults` are sim times."""
    target: ClassVar[str] = "link"
    link: str
    faults: LinkFaults = field(default_factory=LinkFaults)

    def validate(self) -> None:
        _one_of("link fault: link", self.link, ("hil", "gcs"))
        for name in ("drop", "corrupt", "duplicate", "reorder"):
            if not 0.0 <= getattr(self.faults, name) <= 1.0:
                raise ValueError(f"link fault {self.link}: {name} is a probability in 0..1, got "
                                 f"{getattr(self.faults, name)!r}")

    def check(self, parts: Parts) -> None:
        self.validate()
        if {"hil": parts.fc.endpoint, "gcs": parts.gcs.endpoint}[self.link] is None:
            raise ValueError(f"no {self.link!r} link to inject a fault into ({parts.target.describe()})")

    def fields(self) -> dict[str, Any]:
        return {"link": self.link, **{k: _plain(v) for k, v in vars(self.faults).items()}}

    def start(self, parts: Parts) -> None:
        self._faulty(parts).faults = self.faults

    def end(self, parts: Parts) -> None:
        self._faulty(parts).faults = LinkFaults()

    def _faulty(self, parts: Parts) -> FaultyLink:
        ep = parts.fc.endpoint if self.link == "hil" else parts.gcs.endpoint
        assert ep is not None
        if not isinstance(ep.link, FaultyLink):
            ep.link = FaultyLink(ep.link, seed=parts.config.seed)
        parts.fc.faulty[self.link] = ep.link
        return ep.link


FAULTS: dict[str, type[Fault]] = {cls.target: cls for cls in (SensorFault, ActuatorFault, CanNodeFault,
                                                               CanBusFault, FcRestart, LinkFault)}


@dataclass(frozen=True)
class PlannedFault:
    """A fault with when it starts and for how long (sim time), as a campaign's variant or
    `hil run --fault` gives it to every plan it runs."""
    fault: Fault
    at_s: float | None = None
    for_s: float | None = None


def fault_from_spec(spec: dict[str, Any]) -> PlannedFault:
    """{fault: sensor|actuator|can|can_bus|fc|link, at_s, for_s, and the fault's own fields}
    (a link fault's are LinkFaults'), checked as far as it can be without a bench; ValueError
    naming the field."""
    if not isinstance(spec, dict) or "fault" not in spec:
        raise ValueError(f"fault: expected a mapping with `fault: {'|'.join(FAULTS)}`, got {spec!r}")
    body = {k: tuple(v) if isinstance(v, list) else v for k, v in spec.items()}
    kind, at_s, for_s = body.pop("fault"), body.pop("at_s", None), body.pop("for_s", None)
    if kind not in FAULTS:
        raise ValueError(f"fault: unknown {kind!r} (one of {', '.join(FAULTS)})")
    for name, t in (("at_s", at_s), ("for_s", for_s)):
        if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not t >= 0):
            raise ValueError(f"{kind} fault: {name} must be a time >= 0 s, got {t!r}")
    cls = FAULTS[kind]
    names = {f.name for f in dataclasses.fields(LinkFaults if cls is LinkFault else cls) if f.init} - {"faults"}
    if cls is LinkFault:
        names.add("link")
    for key in body:
        if key not in names:
            raise ValueError(f"{kind} fault: unknown field {key!r} (fields: at_s, for_s, {', '.join(sorted(names))})")
    try:
        if cls is LinkFault:
            link = body.pop("link", None)
            fault: Fault = LinkFault(link, LinkFaults(**body))  # type: ignore[arg-type]
        else:
            fault = cls(**body)
    except TypeError as exc:  # a required field missing
        raise ValueError(f"{kind} fault: {exc}") from None
    fault.validate()
    return PlannedFault(fault, None if at_s is None else float(at_s), None if for_s is None else float(for_s))


class FaultInjector:
    """Starts, ticks and ends the bench's faults at sim times, and records each alike."""

    def __init__(self, parts: Parts) -> None:
        self.parts = parts
        self.active: list[Fault] = []
        self._due: list[tuple[float, int, str, Fault]] = []  # (sim time, order, "start"/"end", fault)
        self._order = 0

    def inject(self, fault: Fault, at_s: float | None = None, for_s: float | None = None) -> Fault:
        fault.check(self.parts)
        now = self.parts.plant.physics.time_s
        if at_s is not None and at_s < now - 1e-9:
            raise ValueError(f"{fault}: at_s={at_s} is in the past (sim time is {now:.4f} s)")
        if for_s is not None and not for_s > 0:
            raise ValueError(f"{fault}: for_s must be > 0, got {for_s!r}")
        begin = now if at_s is None else at_s
        if at_s is None:
            self._start(fault)
        else:
            self._schedule(at_s, "start", fault)
        if for_s is not None:
            self._schedule(begin + for_s, "end", fault)
        return fault

    def end(self, fault: Fault) -> None:
        if fault not in self.active:
            raise ValueError(f"{fault}: not active")
        fault.end(self.parts)
        self.active.remove(fault)
        self._record(fault, "end")

    def tick(self) -> None:
        """At each period start: what is due, then every active fault's tick."""
        now = self.parts.plant.physics.time_s
        while self._due and self._due[0][0] <= now + 1e-9:
            _, _, phase, fault = self._due.pop(0)
            if phase == "start":
                self._start(fault)
            elif fault in self.active:
                self.end(fault)
        for f in self.active:
            f.tick(self.parts)

    def _schedule(self, t_s: float, phase: str, fault: Fault) -> None:
        self._order += 1
        self._due.append((t_s, self._order, phase, fault))
        self._due.sort(key=lambda d: (d[0], d[1]))

    def _start(self, fault: Fault) -> None:
        fault.start(self.parts)
        if type(fault).end is not Fault.end:  # one that can be ended stays active until then
            for other in [f for f in self.active if _same_place(f, fault)]:
                self.active.remove(other)  # a new fault in the same place replaces the old one
            self.active.append(fault)
        self._record(fault, "start")

    def _record(self, fault: Fault, phase: str) -> None:
        self.parts.tap.fault(fault.target, phase=phase, **fault.fields())


def _same_place(a: Fault, b: Fault) -> bool:
    """Two faults that set the same thing: the later replaces the earlier."""
    if type(a) is not type(b):
        return False
    if isinstance(a, SensorFault):
        return a.sensor == b.sensor  # type: ignore[attr-defined]
    if isinstance(a, LinkFault):
        return a.link == b.link  # type: ignore[attr-defined]
    return True
