"""One control period, read as dm_control's: before the step, the exchange, the physics steps,
after the step. The data goes down to the FC once and comes back up once.

A lockstep period, as PX4 does it:
  1. the bench samples the sensors at sim time t and sends, in one write, any queued GCS
     commands, the auxiliary sensors due (DISTANCE_SENSOR, WHEEL_DISTANCE, ...), and last
     HIL_SENSOR(time_usec=t), which triggers the FC's cycle;
  2. while the FC computes, the bench records the frames sent and the ground truth at t;
  3. the bench waits for HIL_ACTUATOR_CONTROLS(time_usec=t) (and the CAN commands), applies
     them, and steps the physics by one control period.
Every frame in either direction is recorded with log_time = the sim time of its period.
"""
from __future__ import annotations

import time

from hil.bench.faults import FaultInjector
from hil.bench.parts import Parts


class Period:
    """The period over the parts (hil/bench/parts.py), in this order, and what each costs."""

    def __init__(self, parts: Parts, faults: FaultInjector) -> None:
        self.parts, self.faults = parts, faults

    def step(self) -> None:
        p, tm, pc = self.parts, self.parts.timing, time.perf_counter
        physics = p.plant.physics
        c0, t0 = time.thread_time(), pc()
        # before the step: the pacing's deadline, faults due, the FC's life, the sensors
        p.pacing.begin(physics.time_s)
        self.faults.tick()
        fc_up = p.life.tick(physics.time_s, p.clock.now_us)
        t_us = p.clock.now_us
        assert round(physics.time_s * 1e6) == t_us, f"plant time {physics.time_s} s != bench clock {t_us} us"
        s, fresh, send_range = p.sensor_faults.apply(p.plant.sense(t_us))
        t1 = pc()
        self._send(t_us, s, fresh, send_range, fc_up)
        t2 = pc()
        p.tap.period(t_us, s, p.plant, {"hil": p.fc.endpoint, "gcs": p.gcs.endpoint})  # while the FC computes
        tm.record_s += pc() - t2
        # the exchange: the FC's commands of this period, as the pacing paces it
        hil_controls = p.pacing.exchange(t_us, fc_up)
        p.gcs.hear_cycle(fc_up)
        if hil_controls is not None:  # else the FC stepped the plant itself, frame by frame (SITL's JSON)
            controls = p.can.controls(t_us, fc_up, p.pacing.lockstep, hil_controls)
            t3 = pc()
            # the physics steps: actuators (a sagging pack gives less thrust; actuator faults), then
            # one control period of physics (substeps in one call) and the power model over it
            cmd = p.plant.actuate(controls)
            if p.tap.active:  # ACTUATORS_LAYOUT; no row built for a run that records nothing
                p.tap.keep("actuators", t_us * 1000, [t_us * 1e-6, *cmd, *hil_controls[:6]])
            t4 = pc()
            p.tap.keep("power", t_us * 1000, p.plant.step(t_us * 1e-6))
            tm.reply_s += t3 - t2
            tm.apply_s += t4 - t3
            tm.physics_s += pc() - t4
        else:
            tm.reply_s += pc() - t2
        # after the step
        p.clock.tick()
        p.hand.tick()
        tm.cycles += 1
        tm.sensors_s += t1 - t0
        tm.send_s += t2 - t1
        tm.wall_s += pc() - t0
        tm.cpu_s.append(time.thread_time() - c0)
        tm.sim_s += physics.control_period_s

    def _send(self, t_us: int, s: list[float], fresh: frozenset[str], send_range: bool, fc_up: bool) -> None:
        """Everything the FC takes into this cycle, HIL_SENSOR last: the ground station's queue,
        the CAN nodes' statuses (in the FC's socket before HIL_SENSOR is written), and the HIL
        link's frames of this period, from the sensor row `s` as faults left it."""
        p = self.parts
        assert p.gcs.client is not None
        p.gcs.client.on_period(t_us)
        p.can.publish(t_us)
        if p.signing is not None and p.pacing.lockstep:
            for ep in (p.fc.endpoint, p.gcs.endpoint):
                if ep is not None:
                    ep.sync_signing_clock(t_us)
        msgs = p.gcs.flush(fc_up)
        if p.fc.endpoint is None:  # the FC takes its physics another way (the pacing's)
            return
        msgs += p.schedule.messages(t_us, p.clock.cycle, s, fresh, send_range)
        if fc_up:
            p.fc.send(msgs, t_us)
