"""The plan API: everything a test plan needs, in one place. A plan imports it from `hil`:

    from hil import Mode, MavResult, stand_up_and_arm, time_s, truth

Plans import only `hil`, the standard library and pytest, never `bridges`, `pymavlink`,
`sim_server` or `ci` (issue 13; tests/test_plan_api.py checks every file in test_plans/).
What the wire, the sim or the firmware offer a plan reaches it through here, so a plan reads
the same whatever is behind the bench, and this module is the one place to change if it moves.

- the vehicle's vocabulary: `Mode` (HEARTBEAT.custom_mode), `CopterMode` (ArduCopter's, for
  `--fc ardupilot-sitl`), `MavResult` (COMMAND_ACK.result), `MavCmd` (the COMMAND_LONG ids
  plans send with `vehicle.try_command`);
- the world: `StandConfig`, for `bench.stand(pitch_rad, config)` (sim_server/stand.py);
- faults, for `bench.inject(fault, at_s=None, for_s=None)` and `bench.end_fault(fault)`
  (hil/bench/faults.py): `SensorFault`, `ActuatorFault`, `CanNodeFault`, `CanBusFault`,
  `FcRestart`, `LinkFault` (with `LinkFaults`, what a link fault applies);
- the bench's clock and the world's truth: `time_s`, `period_s`, `truth`, `pitch_deg`;
- the pilot: `stand_up_and_arm`, `GYRO_CAL_S`, `AltitudePilot`, `roll_pitch_deg`, `attitude_deg`,
  `arm_when_ready` (another firmware's pre-arm checks);
- ArduCopter's flights and its DroneCAN bus as it reports it: `ardupilot_take_off`,
  `ardupilot_hold`, `ardupilot_land`, `ardupilot_stream` (its telemetry rates),
  `ardupilot_log_nodes` (the nodes its own log names), and what the bench's CAN nodes last
  sent, to hold against it: `can_sensors`, `can_fix`, `esc_rpm` (hil/plans/ardupilot_flights.py);
- PX4's flights, the same over SITL and HITL: `px4_hover_from_stand` (`px4_take_off`,
  `px4_hold`, `px4_land`), `px4_prearm_ok`
  (hil/plans/px4_flights.py);
- signal measures on sim-time traces: `settle_time_s`, `rms`, `hf_rms`, `overshoot`, `window`,
  `step_response` (hil/plans/analysis.py).
"""
from __future__ import annotations

import enum
import math
from typing import TYPE_CHECKING

from bridges.faults import LinkFaults
from bridges.mavlink_hil import CopterMode, Mode, Px4Mode

from sim_server.stand import StandConfig

from hil.plans.analysis import hf_rms, overshoot, rms, settle_time_s, step_response, window
from hil.bench.faults import ActuatorFault, CanBusFault, CanNodeFault, FcRestart, LinkFault, SensorFault
from hil.plans.ardupilot_flights import (ardupilot_hold, ardupilot_land, ardupilot_log_nodes, ardupilot_stream,
                                         ardupilot_take_off, can_fix, can_node_names, can_sensors, esc_rpm)
from hil.plans.px4_flights import px4_hold, px4_hover_from_stand, px4_land, px4_prearm_ok, px4_take_off
from hil.plans.pilot import GYRO_CAL_S, AltitudePilot, arm_when_ready, attitude_deg, roll_pitch_deg, stand_up_and_arm

if TYPE_CHECKING:
    from sim_server.physics import GroundTruth

    from hil.bench.bench import Bench

__all__ = [
    "Mode", "CopterMode", "Px4Mode", "MavResult", "MavCmd", "LinkFaults", "StandConfig",
    "SensorFault", "ActuatorFault", "CanNodeFault", "CanBusFault", "FcRestart", "LinkFault",
    "time_s", "period_s", "truth", "pitch_deg",
    "stand_up_and_arm", "GYRO_CAL_S", "AltitudePilot", "roll_pitch_deg", "attitude_deg", "arm_when_ready",
    "px4_hover_from_stand", "px4_prearm_ok", "px4_take_off", "px4_hold", "px4_land",
    "ardupilot_take_off", "ardupilot_hold", "ardupilot_land", "ardupilot_stream", "ardupilot_log_nodes",
    "can_sensors", "can_fix", "can_node_names", "esc_rpm",
    "settle_time_s", "rms", "hf_rms", "overshoot", "window", "step_response",
]


class MavResult(enum.IntEnum):
    """COMMAND_ACK.result, what `vehicle.try_command` and `vehicle.try_set_mode` return
    (MAVLink's MAV_RESULT_*; the values are the dialect's, checked by tests/test_plan_api.py)."""
    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    COMMAND_LONG_ONLY = 7
    COMMAND_INT_ONLY = 8


class MavCmd(enum.IntEnum):
    """COMMAND_LONG ids a plan sends itself with `vehicle.try_command(cmd, *params)`
    (MAVLink's MAV_CMD_*). Modes go through `vehicle.set_mode` / `try_set_mode`."""
    COMPONENT_ARM_DISARM = 400   # param1: 1 arm, 0 disarm


def time_s(bench: "Bench") -> float:
    """Sim time now, s: the clock of every wait (`run_for`, `run_until`) and every trace."""
    return bench.time_s


def period_s(bench: "Bench") -> float:
    """One control period, s (one HIL_SENSOR / HIL_ACTUATOR_CONTROLS exchange; 2.5 ms at 400 Hz):
    the bench's and the FC's time resolution, so the grain of every latency limit."""
    return bench.period_s


def truth(bench: "Bench") -> "GroundTruth":
    """The robot's true state now, from the sim (not what the FC believes): `position_m`,
    `velocity_m_s` (world NWU), `quat_wxyz` (body FLU -> world), ... (docs/frames.md)."""
    return bench.plant.ground_truth()


def pitch_deg(bench: "Bench") -> float:
    """The chassis' true pitch now, deg, paper sign (0 upright, -90 lying on its back)."""
    return math.degrees(bench.physics.pitch_rad())
