"""The PX4 SITL target (hil/targets/px4.py) against the real binary: the bench listens, PX4 connects
and says HEARTBEAT, the sim runs free until PX4's first HIL_ACTUATOR_CONTROLS and is lockstep
from then on with every reply matched (IMU_INTEG_RATE set to the control rate), and PX4's own
estimate, read from its ground-station port, agrees with the truth, held upright or at 30 deg
of pitch from boot. The carried sweep is the plan test_plans/test_px4_estimator_agrees.py."""
import math
import re

import pytest
from pymavlink.dialects.v20 import common as mavlink

from hil import roll_pitch_deg, truth
from hil.targets.base import FcTargetError
from hil.targets.px4 import Px4SitlFc, find_px4

HSQ = mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
PX4_DIR, LOOKED = find_px4()
needs_px4 = pytest.mark.skipif(PX4_DIR is None, reason="PX4 SITL not found; looked at: " + "; ".join(LOOKED))


def test_missing_px4_names_the_three_places_looked(tmp_path, monkeypatch):
    import hil.targets.px4
    monkeypatch.setenv("PX4_SITL_DIR", str(tmp_path / "env"))
    monkeypatch.setattr(hil.targets.px4, "SHARED_DIR", tmp_path / "shared")
    target = Px4SitlFc(str(tmp_path / "given"), tmp_path)
    why = target.unavailable()
    assert why is not None and all(p in why for p in ("--fc " + str(tmp_path / "given"),
                                                      "$PX4_SITL_DIR " + str(tmp_path / "env"),
                                                      "shared " + str(tmp_path / "shared")))
    with pytest.raises(FcTargetError, match="PX4 SITL not found"):
        target.open()


@needs_px4
@pytest.mark.parametrize("pitch_deg", [0.0, 30.0])
def test_real_px4_runs_in_lockstep_and_its_estimate_agrees_with_the_truth(make_bench, pitch_deg):
    bench = make_bench(fc="px4-sitl")
    # held still from the first period: PX4 boots while the sim runs free, for as long as its
    # boot takes in wall time, and an estimator that starts during a motion starts wrong
    bench.hold_at_pitch(math.radians(pitch_deg))
    pacing = bench.pacing
    bench.run_until(lambda: pacing.replying, 60.0, "PX4's first HIL_ACTUATOR_CONTROLS")
    assert pacing.free_periods > 0  # PX4 answered only once its outputs existed, in wall time
    rx = bench.fc.endpoint.stats.frames_rx
    bench.run_for(8.0)
    # lockstep: a reply every period (IMU_INTEG_RATE 400), each matched to its HIL_SENSOR
    assert bench.fc.endpoint.stats.frames_rx - rx >= 8.0 * 400
    v = bench.vehicle
    assert v.heartbeats > 0 and not math.isnan(v.attitude.roll_rad)  # its GCS port heard the bench
    r, p = roll_pitch_deg(truth(bench))
    assert abs(math.degrees(v.attitude.roll_rad) - r) < 1.0     # aviation roll = the truth's roll
    assert abs(-math.degrees(v.attitude.pitch_rad) - p) < 1.0   # aviation pitch = minus the truth's
    # PX4 asked for HIL_STATE_QUATERNION at 200 Hz on connect, and logs it as its ground truth
    assert bench.schedule.streams[HSQ][0] == 5000
    gt = bench.target.shell("listener", "vehicle_attitude_groundtruth")
    q = [float(x) for x in re.search(r"q: \[([^]]+)\]", gt).group(1).split(",")]
    w, x, y, z = q  # body FRD -> NED
    px4_roll = math.degrees(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
    px4_pitch = math.degrees(math.asin(2 * (w * y - z * x)))
    assert abs(px4_roll - r) < 0.1 and abs(-px4_pitch - p) < 0.1  # the same frames as its estimate


def test_a_relative_out_folder_does_not_move_the_firmwares_paths():
    from pathlib import Path
    from hil.targets.ardupilot import ArduPilotSitlFc
    # the firmware starts with its scratch folder as cwd: paths relative to ours would miss
    assert Px4SitlFc("", Path("runs/px4/plan")).workdir.is_absolute()
    assert ArduPilotSitlFc("", Path("runs/ardupilot/plan")).workdir.is_absolute()


@needs_px4
def test_real_px4_in_real_time_boots_free_then_answers_within_its_window(make_bench):
    """Real time over TCP: PX4's unanswered boot is neither a stall nor stale commands
    (FreeStartRealtimePacing); once it answers, its replies are matched within the PX4 target's
    reply window. How many land inside the window is a figure: `hil bench --realtime --fc px4-sitl`."""
    from hil.bench.realtime import FreeStartRealtimePacing
    bench = make_bench(fc="px4-sitl", realtime=True, stall_timeout_s=1.0)
    pacing = bench.pacing
    assert isinstance(pacing, FreeStartRealtimePacing) and pacing.reply_window_s == bench.target.reply_window_s
    bench.hold_at_pitch(0.0)
    bench.run_until(lambda: pacing.replies > 0, 60.0, "PX4's first HIL_ACTUATOR_CONTROLS")
    assert pacing.stale_commands == 0  # its boot counted as free periods instead
    bench.run_for(2.0)
    assert pacing.replies >= 400 and len(pacing.rtt_s) >= 400  # matched to their HIL_SENSOR by time_usec


@needs_px4
def test_hil_bench_with_px4_prints_its_lockstep_figures_with_every_reply_matched():
    import subprocess
    import sys
    from pathlib import Path
    r = subprocess.run([sys.executable, "-m", "hil.cli", "bench", "--fc", "px4-sitl", "--seconds", "3"],
                       cwd=Path(__file__).resolve().parent.parent, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    fields = dict(kv.split("=") for kv in r.stdout.strip().splitlines()[-1].split())
    assert list(fields) == ["rtf_full", "replies_matched", "unmatched", "rtf_floor", "floor_ratio"]
    matched, periods = (int(x) for x in fields["replies_matched"].split("/"))
    assert matched == periods == 3 * 400 and fields["unmatched"] == "0"


def test_px4_airframe_options_and_parameter_files_are_checked_in_one_line(tmp_path):
    from hil.targets.px4 import DEFAULT_AIRFRAME, FIXTURES, load_params
    t = Px4SitlFc("", tmp_path)
    assert t.airframe == DEFAULT_AIRFRAME == "doublebee_bicopter"
    assert t.params["CA_AIRFRAME"] == "8" and t.output_map == FIXTURES / "doublebee_bicopter_outputs.toml"
    assert Px4SitlFc(",airframe=none_iris", tmp_path).params == {}
    with pytest.raises(FcTargetError, match="airframe 'hexa': no .*hexa_outputs.toml .known: doublebee_bicopter, none_iris"):
        Px4SitlFc(",airframe=hexa", tmp_path)
    with pytest.raises(FcTargetError, match=r"unknown option 'speed=2' \(px4-sitl\[:DIR\]\[,airframe=NAME\]"):
        Px4SitlFc(",speed=2", tmp_path)
    # PX4 parameters over the airframe's (a campaign's variant), as PX4_PARAM_NAME at boot
    t = Px4SitlFc(",MPC_XY_P=0.8,COM_DISARM_PRFLT=5", tmp_path)
    assert t.params["MPC_XY_P"] == "0.8" and t.params["COM_DISARM_PRFLT"] == "5" and t.params["CA_AIRFRAME"] == "8"
    with pytest.raises(FcTargetError, match=r"MPC_XY_P=fast: not a number"):
        Px4SitlFc(",MPC_XY_P=fast", tmp_path)
    bad = tmp_path / "bad.params"
    bad.write_text("# ok\nCA_AIRFRAME 8\nMC_ROLL_P fast\n")
    with pytest.raises(FcTargetError, match=r"bad.params:3: MC_ROLL_P: value 'fast' is not a number"):
        load_params(bad)
    bad.write_text("CA_AIRFRAME = 8\n")
    with pytest.raises(FcTargetError, match=r"bad.params:1: expected `NAME VALUE`"):
        load_params(bad)


@needs_px4
def test_the_ground_station_sets_and_reads_px4s_integer_parameters_bytewise(make_bench):
    """PX4 packs integer parameters' bytes into PARAM_VALUE's float (MAVLink's bytewise
    encoding): read as 3000000 us, not 4e-39; written back in its own type. Both were set on the
    target spec (`px4-sitl:NAME=VALUE`, as a campaign's variant sets them), over the airframe's."""
    bench = make_bench(fc="px4-sitl:EKF2_NOAID_TOUT=3000000,COM_DISARM_PRFLT=6.5")
    bench.hold_at_pitch(0.0)
    v = bench.vehicle
    bench.run_until(lambda: v.heartbeats > 0, 60.0, "PX4's HEARTBEAT")
    assert v.get_param("EKF2_NOAID_TOUT") == 3_000_000 and v.param_types["EKF2_NOAID_TOUT"] == mavlink.MAV_PARAM_TYPE_INT32
    assert v.get_param("COM_DISARM_PRFLT") == 6.5 and v.get_param("CA_AIRFRAME") == 8  # and the airframe's
    v.set_param("EKF2_NOAID_TOUT", 4_000_000)
    assert v.get_param("EKF2_NOAID_TOUT") == 4_000_000
    v.set_param("COM_DISARM_PRFLT", 7.5)  # a float parameter stays a float
    assert v.get_param("COM_DISARM_PRFLT") == 7.5
