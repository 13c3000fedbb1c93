"""This machine's native timing floors (hil_core, Rust), measured in the benchmark's own run.

- lockstep floor: mj_step x substeps on the bench's MuJoCo model plus a 74/53-byte frame
  round trip over a pty to a separate echo process, no Python in the period;
- real-time floor: an empty loop on absolute CLOCK_MONOTONIC deadlines (sleep, then spin).
"""
from __future__ import annotations

import sys

import mujoco

import hil_core
from sim_server.physics import DoubleBeePhysics, libmujoco_path


def lockstep_floor(physics: DoubleBeePhysics, periods: int = 4000, reply_timeout_s: float = 2.0,
                   spin_s: float = 0.0) -> dict:
    """The lockstep floor on `physics`' model, stepping a copy of its state (its own data is
    left alone). With spin_s, both ends spin that long before they sleep in each wait, as the
    bench's and the FC's lockstep waits do (bridges/link.py LOCKSTEP_SPIN_S), always: no
    backing off on a loaded machine."""
    data = mujoco.MjData(physics.model)
    mujoco.mj_copyData(data, physics.model, physics.data)
    r = hil_core.lockstep_floor(str(libmujoco_path()), physics.model._address, data._address,
                                physics.substeps, periods, sys.executable, physics.control_period_s,
                                reply_timeout_s=reply_timeout_s, spin_s=spin_s)
    if r["mujoco_version"] != mujoco.mj_version():
        raise RuntimeError(f"{libmujoco_path()}: version {r['mujoco_version']}, "
                           f"the mujoco module is {mujoco.mj_version()}")
    return r


def realtime_floor(rate_hz: float, duration_s: float, spin_s: float = 0.0002, fifo: bool = True) -> dict:
    return hil_core.realtime_floor(rate_hz, duration_s, spin_s=spin_s, fifo=fifo)
