"""The ground-station link goes silent while the robot drives in ground mode (a fault on the
bench's side of the GCS link, docs/faults.md). The FC must notice within its documented
FS_GCS_TIMEOUT, stop the wheels and keep balancing, and say so; when the link returns, it
must say that too. Measured from sim ground truth and the FC's own STATUSTEXT."""
import pytest

from hil import LinkFault, LinkFaults, period_s, pitch_deg, stand_up_and_arm, time_s, truth

pytestmark = pytest.mark.hil

BLACKOUT_S = 12.0
STOP_WITHIN_S = 6.0     # the balance loop's speed control is gentle (GND_KV): a few seconds to a stop


def test_faults_gcs_lost(bench, vehicle, measure):
    stand_up_and_arm(bench, vehicle)
    period = period_s(bench)
    vehicle.set_sticks(pitch=0.5)  # 0.5 m/s forward
    bench.run_for(4.0)
    speed = lambda: truth(bench).velocity_m_s[0]
    v0 = speed()
    measure("speed_before_fault_m_s", v0, "m/s", low=0.3)
    timeout_s = vehicle.get_param("FS_GCS_TIMEOUT")
    t0 = time_s(bench)
    bench.inject(LinkFault("gcs", LinkFaults(blackout_from_s=t0, blackout_until_s=t0 + BLACKOUT_S,
                                              directions=("tx",))))
    n = len(vehicle.status_texts)
    reaction = bench.run_until(lambda: any("GCS lost" in t for t in vehicle.status_texts[n:]), timeout_s + 1.0,
                               "the FC's GCS failsafe")  # sim seconds from the blackout's start
    detected = t0 + reaction
    measure("failsafe_after_s", reaction, "s", low=timeout_s, high=timeout_s + 0.1 + 2 * period)
    with bench.trace(lambda b: (speed(), pitch_deg(b))) as tr:
        bench.run_for(t0 + BLACKOUT_S - time_s(bench))
    v6 = abs([v for t, (v, _) in tr if t >= detected + STOP_WITHIN_S][0])
    measure("speed_6s_after_failsafe_m_s", v6, "m/s")
    measure("speed_fraction_6s_after_failsafe", v6 / v0, "1", high=0.25)  # stopping, not driving on
    measure("max_pitch_in_failsafe_deg", max(abs(p) for _, (_, p) in tr), "deg", high=10.0)
    measure("armed_in_failsafe", float(vehicle.armed), "1", low=1.0)
    m = len(vehicle.status_texts)
    bench.run_until(lambda: any("GCS regained" in t for t in vehicle.status_texts[m:]), 1.0, "the FC noticing the GCS back")
    bench.run_for(2.0)
    measure("speed_after_gcs_back_m_s", speed(), "m/s", low=0.3)  # the sticks count again
