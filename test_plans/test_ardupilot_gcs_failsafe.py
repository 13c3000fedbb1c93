"""Real ArduCopter's ground-station failsafe on the DoubleBee model (docs/sitl.md). Run with
`--fc ardupilot-sitl`.

Hovering in ALT_HOLD, the link to the ground station goes dark (a blackout of the bench's GCS
link, both ways): no more MANUAL_CONTROL, which ArduCopter counts as the GCS's heartbeat. With
FS_GCS_ENABLE 5 it must switch to LAND once FS_GCS_TIMEOUT has passed, not before, and land
onto the stand, disarmed by its land detector. A failsafe's LAND holds for 4 s before it
descends (ArduCopter's LAND_WITH_DELAY_MS: time for the pilot to take over). The reaction is
measured from the sim's ground truth: the first moment after the cut that the robot descends
faster than 0.25 m/s (LAND's descent is LAND_SPEED, 0.5 m/s), due FS_GCS_TIMEOUT + 4 s after
it. The mode is read back once the link returns.

The sticks are MANUAL_CONTROL, which ArduCopter turns into RC overrides that lapse after
RC_OVERRIDE_TIME (3 s): the throttle would then fall to SITL's own idle RC and the robot sink
before the GCS failsafe is due. A pilot who flies by MAVLink alone sets RC_OVERRIDE_TIME -1
(overrides stand until replaced), so only the GCS failsafe acts here. FS_OPTIONS 0: its
default (16) keeps pilot-flown modes such as ALT_HOLD flying on ("Continuing Pilot Control")
with the overrides cleared, which sinks it on SITL's idle throttle instead of landing it.
"""
import pytest

from hil import CopterMode, LinkFault, LinkFaults, StandConfig, arm_when_ready, time_s, truth

pytestmark = [pytest.mark.hil, pytest.mark.firmware("ardupilot")]

HOVER_M = 1.0
DESCENT_M_S = 0.25
LAND_PAUSE_S = 4.0        # LAND_WITH_DELAY_MS
REACTION_MARGIN_S = 1.5   # its failsafe check runs at 10 Hz; the descent then builds up


def test_ardupilot_gcs_failsafe(bench, vehicle, measure):
    bench.stand(0.0, StandConfig(catch_within_m=0.05))
    arm_when_ready(bench, vehicle, CopterMode.ALT_HOLD)
    vehicle.set_param("FS_GCS_ENABLE", 5)  # 5: LAND
    vehicle.set_param("RC_OVERRIDE_TIME", -1)
    vehicle.set_param("FS_OPTIONS", 0)
    timeout_s = vehicle.get_param("FS_GCS_TIMEOUT")
    vehicle.set_sticks(throttle=0.7)
    bench.run_until(lambda: truth(bench).position_m[2] >= HOVER_M - 0.15, 20.0, "climb to 1 m")
    vehicle.set_sticks(throttle=0.5)
    bench.run_for(3.0)
    assert vehicle.custom_mode == CopterMode.ALT_HOLD

    cut_s = time_s(bench)
    dark_s = timeout_s + 10.0
    bench.inject(LinkFault("gcs", LinkFaults(blackout_from_s=cut_s, blackout_until_s=cut_s + dark_s)))
    reacted = bench.run_until(lambda: truth(bench).velocity_m_s[2] < -DESCENT_M_S, dark_s, "the failsafe's descent")
    due_s = timeout_s + LAND_PAUSE_S
    measure("gcs_failsafe_reaction_s", reacted, "s", low=due_s, high=due_s + REACTION_MARGIN_S)
    bench.run_until(lambda: not vehicle.armed or time_s(bench) > cut_s + dark_s + 1.0, dark_s + 30.0,
                    "the link back, or ArduPilot disarmed")
    bench.run_until(lambda: vehicle.custom_mode == CopterMode.LAND or not vehicle.armed, 30.0, "LAND heard")
    measure("mode_after_failsafe_is_land", 1.0 if vehicle.custom_mode == CopterMode.LAND else 0.0, "1", low=1.0)
    bench.run_until(lambda: not vehicle.armed, 40.0, "ArduPilot disarms after landing")
    crashes = [t for t in vehicle.status_texts if t.startswith("Crash")]
    measure("crash_check_disarms", len(crashes), "count", high=0)
    measure("on_stand_after_landing", 1.0 if bench.on_stand else 0.0, "1", low=1.0)
