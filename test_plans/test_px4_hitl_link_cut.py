"""Real PX4 in HITL loses its serial link for 2 s in flight, both ways, and gets it back
(`--fc px4-hitl`, docs/hitl.md). What PX4 does is its failsafe's documented rule, read in its
code (src/modules/commander/failsafe/framework.cpp and failsafe.cpp, PX4 main of 2026):
- without HIL_SENSOR the IMU times out and the angular velocity becomes invalid (PX4's
  console: "angular velocity no longer valid (timeout)");
- every flight mode needs the angular velocity (`modeCanRun`), so the failsafe's fall-backs
  (Hold, RTL, Land, Descend) run out and end in Terminate;
- "Terminate never clears" (`getSelectedAction`): PX4 stays terminated, its motors off, with
  the link back, until it reboots; its HEARTBEAT says MAV_STATE_FLIGHT_TERMINATION.
What the bench does: the actuators keep PX4's last command until their own signal-loss failsafe
stops them, 0.5 s after it (hil/bench/streaming.py), as an ESC would; the robot falls.
"""
import pytest

from hil import LinkFault, LinkFaults, px4_take_off, time_s, truth

pytestmark = [pytest.mark.hil, pytest.mark.firmware("px4"), pytest.mark.realtime]

CUT_S = 2.0
SIGNAL_LOSS_S = 0.5          # the bench's actuators stop after this long without a command
FLIGHT_TERMINATION = 8       # MAV_STATE_FLIGHT_TERMINATION, HEARTBEAT.system_status
HEARTBEAT_S = 1.0            # PX4's HEARTBEAT rate: the grain of a state read from it
AFTER_S = 5.0                # how long the plan watches PX4 once the link is back
THRUST_OFF_N = 0.01          # both propellers stopped: the motor model's spin-down leaves ~1e-12 N


def test_px4_hitl_link_cut(bench, vehicle, measure):
    px4_take_off(bench, vehicle, measure)
    bench.run_for(3.0)
    link = bench.pacing
    t_cut = time_s(bench)
    bench.inject(LinkFault("hil", LinkFaults(blackout_from_s=t_cut, blackout_until_s=t_cut + CUT_S)))
    bench.run_until(lambda: link.signal_lost, CUT_S, "the actuators' signal-loss failsafe")
    measure("motors_stopped_after_s", time_s(bench) - t_cut, "s", low=SIGNAL_LOSS_S - 0.1,
            high=SIGNAL_LOSS_S + 0.1)
    bench.run_until(lambda: time_s(bench) >= t_cut + CUT_S, CUT_S + 1.0, "the link back")
    heard = vehicle.heartbeats
    bench.run_until(lambda: vehicle.heartbeats > heard, 2 * HEARTBEAT_S, "PX4's HEARTBEAT after the cut")
    measure("heartbeat_after_cut_s", time_s(bench) - t_cut - CUT_S, "s", high=HEARTBEAT_S + 0.5)
    measure("system_status_after_cut", vehicle.last["HEARTBEAT"].system_status, "", low=FLIGHT_TERMINATION,
            high=FLIGHT_TERMINATION)
    commands = link.commands
    after = bench.run_for(AFTER_S, lambda b: sum(truth(b).thrust_n))
    measure("thrust_after_cut_max_n", max(n for _, n in after), "N", high=THRUST_OFF_N)
    measure("commands_after_cut", link.commands - commands, "")  # this build streams none: its outputs stop
    measure("system_status_5s_later", vehicle.last["HEARTBEAT"].system_status, "", low=FLIGHT_TERMINATION,
            high=FLIGHT_TERMINATION)
