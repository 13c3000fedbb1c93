"""The native timing floors (hil_core, native/src/floor.rs): sane, self-consistent figures and
clear errors. No timing limits: the machines are noisy."""
from __future__ import annotations

import os
import re
import sys
import threading
from pathlib import Path
from typing import Any, Callable

import mujoco
import pytest

import hil_core
from hil.cli.floor import lockstep_floor, realtime_floor
from sim_server.physics import libmujoco_path
from sim_server.physics import DoubleBeePhysics
from sim_server.vehicle import DEFAULT_VEHICLE, load_vehicle


@pytest.fixture(scope="module")
def physics() -> DoubleBeePhysics:
    ph = DoubleBeePhysics(load_vehicle(DEFAULT_VEHICLE))
    ph.place_on_wheels(0.0)
    return ph


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def _raises_within(fn: Callable[[], Any], timeout_s: float = 30.0) -> BaseException:
    """fn's exception; a hang fails the test instead of blocking it (the native call drops the GIL)."""
    box: list[BaseException] = []

    def run() -> None:
        try:
            fn()
        except BaseException as e:  # noqa: BLE001 - handed to the test
            box.append(e)
    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout_s)
    assert not t.is_alive(), f"no error within {timeout_s} s: it hangs"
    assert box, "no error raised"
    return box[0]


def _pid_in(msg: str) -> int:
    m = re.search(r"pid (\d+)", msg)
    assert m, msg
    return int(m.group(1))


def _floor_args(ph: DoubleBeePhysics, data: mujoco.MjData) -> tuple:
    return (str(libmujoco_path()), ph.model._address, data._address, ph.substeps)


def test_lockstep_floor_is_self_consistent_and_leaves_no_peer(physics: DoubleBeePhysics) -> None:
    t0, qpos0 = physics.data.time, physics.data.qpos.copy()
    r = lockstep_floor(physics, periods=200)
    assert r["periods"] == 200 and r["substeps"] == physics.substeps
    assert 0 < r["period_us_min"] <= r["period_us_p50"] <= r["period_us_p99"] <= r["period_us_max"]
    assert r["period_us_min"] <= r["period_us_mean"] <= r["period_us_max"]
    assert 0 < r["physics_us_mean"] <= r["period_us_mean"]  # physics is inside each period
    assert r["link_us_mean"] == pytest.approx(r["period_us_mean"] - r["physics_us_mean"])
    assert r["rtf"] > 0 and r["rtf"] == pytest.approx(200 * physics.control_period_s / r["wall_s"])
    assert r["control_period_s"] == physics.control_period_s
    assert r["mujoco_version"] == mujoco.mj_version()
    assert r["pty"].startswith("/dev/pts/")
    assert _gone(r["peer_pid"]), f"echo peer pid {r['peer_pid']} still there"
    # the floor stepped a copy: the caller's state is untouched
    assert physics.data.time == t0 and (physics.data.qpos == qpos0).all()


def test_the_floor_steps_the_state_it_is_given(physics: DoubleBeePhysics) -> None:
    data = mujoco.MjData(physics.model)
    mujoco.mj_copyData(data, physics.model, physics.data)
    r = hil_core.lockstep_floor(*_floor_args(physics, data), 10, sys.executable, physics.control_period_s)
    assert data.time == pytest.approx(physics.data.time + 10 * physics.substeps * physics.model.opt.timestep)
    assert _gone(r["peer_pid"])


def test_realtime_floor_counts_every_deadline() -> None:
    r = realtime_floor(400.0, 0.5)
    assert r["policy"] in ("SCHED_FIFO", "SCHED_OTHER")
    assert r["policy"] == "SCHED_FIFO" or r["policy_note"]  # a refusal says why
    assert r["deadlines"] >= 200 and r["periods"] + r["skipped"] == r["deadlines"]
    assert r["missed"] == r["late_periods"] + r["skipped"] and r["late_periods"] <= r["periods"]
    assert r["skipped"] == 0 or r["late_periods"] > 0  # skips only follow a late period
    assert 0 <= r["err_p50_ms"] <= r["err_p99_ms"] <= r["err_max_ms"]
    assert 0 <= r["late_1ms"] <= r["periods"] and r["rate_hz"] == 400.0
    assert (r["late_1ms"] > 0) == (r["err_max_ms"] > 1.0)
    assert r["wall_s"] > 0.45


def test_realtime_floor_without_fifo_runs_sched_other() -> None:
    r = realtime_floor(400.0, 0.1, fifo=False)
    assert r["policy"] == "SCHED_OTHER" and r["periods"] >= 1


def test_the_floors_own_cpu_is_its_spin_and_wake_ups() -> None:
    """Spinning the last 1.5 ms to each 2.5 ms deadline costs the loop most of that in CPU a
    period (less only by how late its sleeps end); sleeping all the way costs its wake-ups
    alone (the CPU time of its own thread)."""
    spun = realtime_floor(400.0, 0.25, spin_s=0.0015)
    slept = realtime_floor(400.0, 0.25, spin_s=0.0)
    assert 500.0 < spun["cpu_us_per_period"] < 2500.0
    assert 0.0 < slept["cpu_us_per_period"] < spun["cpu_us_per_period"] - 300.0


def test_realtime_floor_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        hil_core.realtime_floor(0.0, 1.0)
    with pytest.raises(ValueError, match="spin_s"):
        hil_core.realtime_floor(400.0, 1.0, spin_s=0.01)


def test_frame_crc_is_mavlinks_x25() -> None:
    from pymavlink.mavutil import x25crc
    for data in (b"123456789", bytes(range(74)), b""):
        assert hil_core.floor_x25_crc(data) == x25crc(data).crc
    assert hil_core.floor_x25_crc(b"123456789") == 0x6F91  # CRC-16/MCRF4XX check value


def test_a_bad_libmujoco_path_names_the_path(physics: DoubleBeePhysics, tmp_path: Path) -> None:
    bad = tmp_path / "libmujoco.so.nope"
    data = mujoco.MjData(physics.model)
    with pytest.raises(OSError, match=re.escape(str(bad))):
        hil_core.lockstep_floor(str(bad), physics.model._address, data._address, 3, 10, sys.executable, 0.0025)


def test_a_missing_pty_or_python_is_a_clear_error(physics: DoubleBeePhysics, tmp_path: Path) -> None:
    e = _raises_within(lambda: hil_core.floor_echo_peer("/dev/pts/no-such-pty", idle_timeout_s=1.0))
    assert isinstance(e, OSError) and "/dev/pts/no-such-pty" in str(e)
    data = mujoco.MjData(physics.model)
    exe = str(tmp_path / "no-python")
    e = _raises_within(lambda: hil_core.lockstep_floor(*_floor_args(physics, data), 10, exe, 0.0025))
    assert isinstance(e, OSError) and exe in str(e)


def _script(tmp_path: Path, name: str, body: str) -> str:
    p = tmp_path / name
    p.write_text(f"#!/bin/sh\n{body}\n")
    p.chmod(0o755)
    return str(p)


def test_a_peer_that_exits_or_never_answers_is_an_error_not_a_hang(physics: DoubleBeePhysics,
                                                                   tmp_path: Path) -> None:
    data = mujoco.MjData(physics.model)
    args = _floor_args(physics, data)
    # exits at once, with something on stderr
    exe = _script(tmp_path, "dies", "echo 'peer broke' >&2; exit 3")
    e = _raises_within(lambda: hil_core.lockstep_floor(*args, 10, exe, 0.0025))
    assert isinstance(e, RuntimeError) and "exited" in str(e) and "peer broke" in str(e) and exe in str(e)
    assert _gone(_pid_in(str(e)))
    # starts but never opens the pty: the start-up timeout, and the peer is killed
    exe = _script(tmp_path, "sleeps", "exec sleep 30")
    e = _raises_within(lambda: hil_core.lockstep_floor(*args, 10, exe, 0.0025, startup_timeout_s=1.0))
    assert isinstance(e, TimeoutError) and "not ready" in str(e) and "/dev/pts/" in str(e)
    assert _gone(_pid_in(str(e)))
    # answers 5 frames, then falls silent: the reply timeout names the frame and the peer
    exe = _script(tmp_path, "silent", f'exec "{sys.executable}" -c "import sys, hil_core; '
                                      f'hil_core.floor_echo_peer(sys.argv[1], max_replies=5)" "$3"')
    e = _raises_within(lambda: hil_core.lockstep_floor(*args, 50, exe, 0.0025, reply_timeout_s=0.5))
    assert isinstance(e, TimeoutError) and "no reply to frame 5 within 0.5 s" in str(e), str(e)
    assert _gone(_pid_in(str(e)))
