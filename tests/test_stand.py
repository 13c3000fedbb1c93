"""The take-off stand (sim_server/stand.py) on the bench: it holds the robot upright through a
disarmed FC's boot, lets go when the propellers carry most of its weight, is recorded as
events, is shown in report.html and Rerun, and replays."""
import pytest

from hil import Mode
from hil.record.runfile import read_run
from sim_server.stand import StandConfig


def test_stand_holds_until_the_thrust_lifts_it_and_is_recorded(make_bench):
    bench = make_bench()
    bench.stand(0.0, StandConfig(release_thrust_fraction=0.9))
    z0 = bench.plant.ground_truth().position_m[2]
    bench.run_for(1.5)  # the FC boots and calibrates: the stand keeps it upright where it was put
    gt = bench.plant.ground_truth()
    assert bench.on_stand and abs(gt.pitch_rad) < 0.01 and abs(gt.position_m[2] - z0) < 0.005
    v = bench.vehicle
    v.set_mode(Mode.GROUND)
    v.arm()
    v.set_mode(Mode.AERIAL)  # through the transition: the throttle stick raises the thrust
    t0 = bench.time_s
    while bench.on_stand and bench.time_s - t0 < 6.0:
        v.set_sticks(throttle=min(0.8, 0.8 * (bench.time_s - t0) / 3.0))
        bench.step()
    assert not bench.on_stand, "the stand never let go"
    gt = bench.plant.ground_truth()
    weight = 9.81 * bench.physics.model.body_subtreemass[bench.physics.chassis_id]
    assert sum(gt.thrust_n) == pytest.approx(0.9 * weight, rel=0.05)  # let go as the thrust crossed 0.9 weight
    bench.close()
    run = read_run(bench.mcap_path)
    stand = [e for e in run.events if e["event"] == "stand"]
    assert [e["phase"] for e in stand] == ["hold", "release"]
    assert stand[1]["thrust_n"] >= 0.9 * stand[0]["weight_n"]
    assert any("stand phase=release" in line for _, _, _, line in run.log)


def test_the_stand_is_in_the_report_and_the_rerun_view(make_bench, tmp_path, monkeypatch):
    import matplotlib.axes
    from hil.inspect.html_report import plot_run
    from hil.inspect.view import convert
    bench = make_bench()
    bench.stand(0.0)
    bench.run_for(0.2)
    bench.close()
    labels = []
    real = matplotlib.axes.Axes.annotate
    monkeypatch.setattr(matplotlib.axes.Axes, "annotate", lambda ax, text, *a, **k: labels.append(text) or real(ax, text, *a, **k))
    assert plot_run(read_run(bench.mcap_path), "stand").startswith(b"\x89PNG")
    assert "stand: hold" in labels  # the report's plot marks it
    res = convert(bench.mcap_path, tmp_path / "run.rrd")
    assert res["rows"]["/log/stand"] == 1 and (tmp_path / "run.rrd").stat().st_size > 0


@pytest.mark.parametrize("kw, field", [({"release_thrust_fraction": 0.0}, "release_thrust_fraction"),
                                       ({"catch_thrust_fraction": 0.95}, "catch_thrust_fraction"),
                                       ({"catch_within_m": -0.1}, "catch_within_m")])
def test_a_bad_stand_config_names_the_field(kw, field):
    with pytest.raises(ValueError, match=f"stand: {field}"):
        StandConfig(**kw)


def test_serve_refuses_stand_options_without_stand():
    from hil.cli.main import main
    with pytest.raises(SystemExit, match="need --stand"):
        main(["serve", "--stand-release", "0.5", "--seconds", "0"])
    with pytest.raises(SystemExit, match="release_thrust_fraction 3.0"):
        main(["serve", "--stand", "--stand-release", "3", "--seconds", "0"])
