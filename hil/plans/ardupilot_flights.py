"""ArduCopter's flights on the DoubleBee bench (`--fc ardupilot-sitl`, with or without
`can=dronecan`), one procedure each, and what ArduPilot reports of its DroneCAN bus: its
telemetry streams, its own log's node list, and what the bench's CAN nodes last sent, to hold
them against each other."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from pymavlink import DFReader
from pymavlink.dialects.v20 import ardupilotmega as apm

from bridges.mavlink_hil import CopterMode
from sim_server.sensors import SensorSample
from sim_server.stand import StandConfig

from hil.plans.pilot import arm_when_ready, attitude_deg, land_on_stand, roll_pitch_deg

if TYPE_CHECKING:
    from sim_server.gps import GpsFix

    from hil.bench.bench import Bench
    from hil.gcs.vehicle import GroundStation

HOVER_M = 1.0
HOLD_S = 15.0
ALTITUDE_LIMIT_M = 0.2
EXCURSION_LIMIT_DEG = 15.0
HOLD_ATTITUDE_LIMIT_DEG = 3.0
SERVO_SPREAD_LIMIT_DEG = 10.0   # a yaw oscillation through the tilts swings them by tens of degrees
CLIMB_STICK = 0.7               # throttle stick above centre: ALT_HOLD climbs
CENTRE_STICK = 0.5              # centred: ALT_HOLD holds the altitude it has
DEG = 57.29577951308232


def ardupilot_take_off(bench: "Bench", vehicle: "GroundStation", measure: Callable) -> None:
    """Armed in ALT_HOLD on the stand, stick up to 1 m, centred, braked."""
    bench.stand(0.0, StandConfig(catch_within_m=0.05))   # upright, held until the thrust lifts it
    measure("armed_after_boot_s", arm_when_ready(bench, vehicle, CopterMode.ALT_HOLD), "s", high=60.0)
    truth = bench.plant.ground_truth
    vehicle.set_sticks(throttle=CLIMB_STICK)
    with bench.trace(attitude_deg) as climb:
        bench.run_until(lambda: truth().position_m[2] >= HOVER_M - 0.15, 20.0, "climb to 1 m")  # it brakes after
    assert not bench.on_stand
    measure("takeoff_max_attitude_deg", max(a for _, a in climb), "deg", high=EXCURSION_LIMIT_DEG)
    vehicle.set_sticks(throttle=CENTRE_STICK)
    bench.run_for(2.0)  # ALT_HOLD brakes the climb and settles


def ardupilot_hold(bench: "Bench", vehicle: "GroundStation", measure: Callable, hold_s: float = HOLD_S,
                   probe: Callable[["Bench"], Any] | None = None) -> list:
    """ALT_HOLD at 1 m for hold_s, measured from the truth; returns [(t, probe(bench))] if given."""
    truth = bench.plant.ground_truth
    row = lambda b: (truth().position_m[2], roll_pitch_deg(truth()), truth().tilt_rad, probe(b) if probe else None)
    hold = bench.run_for(hold_s, row)
    measure("hold_altitude_error_m", max(abs(z - HOVER_M) for _, (z, _, _, _) in hold), "m", high=ALTITUDE_LIMIT_M)
    measure("hold_max_roll_pitch_deg", max(max(abs(a) for a in rp) for _, (_, rp, _, _) in hold), "deg",
            high=HOLD_ATTITUDE_LIMIT_DEG)
    for i, side in enumerate(("left", "right")):
        tilts = [t[i] for _, (_, _, t, _) in hold]
        measure(f"hold_tilt_{side}_spread_deg", (max(tilts) - min(tilts)) * DEG, "deg", high=SERVO_SPREAD_LIMIT_DEG)
    assert vehicle.custom_mode == CopterMode.ALT_HOLD and vehicle.armed
    return [(t, p) for t, (_, _, _, p) in hold]


def ardupilot_land(bench: "Bench", vehicle: "GroundStation", measure: Callable,
                   excursion_limit_deg: float = EXCURSION_LIMIT_DEG) -> None:
    """LAND onto the stand, ended by ArduPilot's land detector disarming it, not its crash check."""
    land_s, worst_deg = land_on_stand(bench, vehicle, CopterMode.LAND, "ArduPilot")
    measure("land_to_disarm_s", land_s, "s", high=30.0)
    measure("landing_max_attitude_deg", worst_deg, "deg", high=excursion_limit_deg)
    crashes = [t for t in vehicle.status_texts if t.startswith("Crash")]
    measure("crash_check_disarms", len(crashes), "count", high=0)
    measure("on_stand_after_landing", 1.0 if bench.on_stand else 0.0, "1", low=1.0)


def ardupilot_stream(vehicle: "GroundStation", rates_hz: dict[str, float]) -> None:
    """Ask ArduPilot for these messages at these rates (MAV_CMD_SET_MESSAGE_INTERVAL): a copter
    streams none by default."""
    for name, hz in rates_hz.items():
        msg_id = getattr(apm, f"MAVLINK_MSG_ID_{name}")
        vehicle.command(apm.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, round(1e6 / hz))


def ardupilot_log_nodes(bench: "Bench") -> dict[int, str]:
    """The DroneCAN nodes ArduPilot's own dataflash log names (its CAND records: each node's
    GetNodeInfo reply as ArduPilot got it), node id -> name. ArduPilot sends no
    UAVCAN_NODE_INFO over MAVLink; its log is where it lists the nodes it found."""
    logs = Path(getattr(bench.target, "workdir", ".")) / "logs"
    nodes: dict[int, str] = {}
    for path in sorted(logs.glob("*.BIN")):
        log = DFReader.DFReader_binary(str(path))
        while (m := log.recv_match(type="CAND")) is not None:
            nodes[int(m.NodeId)] = str(m.Name)
    return nodes


def can_sensors(bench: "Bench") -> SensorSample | None:
    """What the bench's CAN sensor nodes last sent (compass, barometer, rangefinder), None before."""
    nodes = bench.can.nodes
    now = nodes.last_sensors if nodes is not None else None
    return None if now is None else SensorSample.from_row(now.t_us, now.row)


def can_fix(bench: "Bench") -> "GpsFix | None":
    """The fix the bench's GNSS node last sent, None before (or while it is off)."""
    nodes = bench.can.nodes
    return None if nodes is None or nodes.sensors is None else nodes.sensors.last_fix


def can_node_names(bench: "Bench") -> dict[int, str]:
    """The bench's own CAN nodes: node id -> the name each gives in GetNodeInfo."""
    nodes = bench.can.nodes
    return {} if nodes is None else {n.spec.node_id: f"doublebee.{n.spec.name}" for n in nodes.nodes}


def esc_rpm(bench: "Bench") -> tuple[int, int]:
    """The propeller ESC nodes' rpm now (left, right), as their esc.Status says it."""
    nodes = bench.can.nodes
    assert nodes is not None, f"{bench.target.describe()}: no CAN nodes"
    return nodes.esc_rpm(0), nodes.esc_rpm(1)
