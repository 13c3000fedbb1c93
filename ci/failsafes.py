"""The FC's failsafes (docs/firmware-contract.md, failsafes), and its one way to disarm.

`disarm(reason)` is the only place the FC stops being armed; every path calls it: the pilot's
disarm command, entering IDLE, touching down with a failed wheel driver, a failed CAN node,
and nothing left to fly on (IMU lost, HIL sensors lost). `DISARMS` says, per reason, what the
disarm does besides (whether it ends a failsafe, whether it announces itself with a HEARTBEAT
at once); they differ as the wire has always shown them.

The rest watches the inputs: GCS lost and battery critical (the failsafe pilot flies instead
of the sticks), sensors lost or stuck, a tilt servo stuck, a CAN actuator node failed.
Part of FlightController (a mixin): it reads and changes the FC's state, and says what it does
in the cycle's broadcast.
"""
from __future__ import annotations

import math
from typing import NamedTuple

from pymavlink.dialects.v20 import common as mavlink

from bridges.mavlink_hil import Mode

from .controllers import PilotInput
from .mavlink_api import statustext


class Disarm(NamedTuple):
    only_if_armed: bool   # False: done (and announced) even when already disarmed
    ends_failsafe: bool   # the failsafe state is cleared
    heartbeat: bool       # a HEARTBEAT at once (False: the mode change that disarms sends it)


# why the FC disarms -> how
DISARMS: dict[str, Disarm] = {
    "pilot": Disarm(only_if_armed=False, ends_failsafe=True, heartbeat=True),     # ARM_DISARM 0: always acked by a HEARTBEAT
    "failsafe": Disarm(only_if_armed=True, ends_failsafe=True, heartbeat=True),   # IMU lost, HIL lost: nothing to fly on
    "can node": Disarm(only_if_armed=True, ends_failsafe=False, heartbeat=True),  # an actuator node failed
    "mode": Disarm(only_if_armed=True, ends_failsafe=False, heartbeat=False),     # IDLE, or touchdown without wheels
}


class Failsafes:
    """Mixin of FlightController: the failsafes and disarm()."""

    def disarm(self, reason: str, text: str | None = None) -> bool:
        """Disarm for `reason` (a key of DISARMS), saying `text` (STATUSTEXT, critical) if it
        disarms. Returns whether it did anything."""
        how = DISARMS[reason]
        if how.only_if_armed and not self.armed:
            return False
        if how.ends_failsafe:
            self.failsafe = None  # disarmed: nothing left to protect
        self.armed = False
        if text:
            self._broadcast.append(statustext(text, mavlink.MAV_SEVERITY_CRITICAL))
        if how.heartbeat:
            self._broadcast.append(self.heartbeat())
        return True

    def hil_lost(self) -> None:
        """Real time: the sensor stream stopped. Without sensors there is nothing to fly on."""
        self.disarm("failsafe", "Failsafe: HIL sensors lost, disarming")

    # --- CAN actuator nodes -------------------------------------------------------------------
    @property
    def wheels_failed(self) -> bool:
        """A wheel driver is lost or has reported a fault (until it is heard again or reboots):
        the ground modes and arming are refused."""
        return any(self.can.kind.get(n) == "esc" for n in self.can.failed)

    @property
    def servo_stuck(self) -> bool:
        return bool(self.can.stuck)

    def _servo_stuck(self, node: int, aid: int, model_rad: float, pos_rad: float, t_us: int) -> None:
        """A tilt servo stuck: a bicopter cannot hold pitch and yaw on one servo, so in the air
        the FC levels and lands as in the GCS failsafe; on the ground it only reports."""
        self._broadcast.append(statustext(
            f"Servo {aid} (node {node}) stuck: {math.degrees(pos_rad):.0f} deg, "
            f"want {math.degrees(model_rad):.0f}", mavlink.MAV_SEVERITY_CRITICAL))
        if self.armed and self.mode in (Mode.AERIAL, Mode.TRANSITION) and self.failsafe in (None, "gcs"):
            self._begin_failsafe("servo", t_us, "tilt servo stuck")  # outranks GCS lost, which a GCS would end

    def _actuator_node_failed(self, node: int, why: str) -> None:
        """Failsafe: an actuator node is gone or faulty, so the outputs it carries are not applied.
        Flying (AERIAL, or TRANSITION on the way down), the wheels are not needed: a wheel
        driver's failure refuses the ground modes instead, and touching down disarms.
        Anything else disarms (docs/firmware-contract.md)."""
        if self.can.kind.get(node) == "esc" and self.mode in (Mode.AERIAL, Mode.TRANSITION):
            self._broadcast.append(statustext(f"CAN node {node} {why}: no ground modes",
                                              mavlink.MAV_SEVERITY_CRITICAL))
            return
        # the report is made armed or not; the disarm only when armed
        self._broadcast.append(statustext(f"CAN node {node} {why}: disarming", mavlink.MAV_SEVERITY_CRITICAL))
        self.disarm("can node")

    # --- sensors ------------------------------------------------------------------------------
    def _sensor_update(self, name: str, t_us: int, value: tuple) -> None:
        self._sensor_seen_us[name] = t_us
        same = self._sensor_prev.get(name) == value
        self._sensor_repeats[name] = self._sensor_repeats.get(name, 0) + 1 if same else 0
        self._sensor_prev[name] = value

    def _check_sensors(self, t_us: int) -> None:
        """Unhealthy: not updated for FS_SENS_TIMEOUT, or stuck on one exact value. Reported
        in SYS_STATUS and a STATUSTEXT; a lost IMU disarms (nothing to balance or fly on)."""
        p = self.params
        for name, seen in self._sensor_seen_us.items():
            stale = t_us - seen > p.FS_SENS_TIMEOUT * 1e6
            stuck = self._sensor_repeats.get(name, 0) >= p.FS_STUCK_SAMPLES
            bad = stale or stuck
            if bad and name not in self.unhealthy:
                self.unhealthy.add(name)
                why = "stuck" if stuck else "not updated"
                self._broadcast.append(statustext(f"Sensor lost: {name} ({why})", mavlink.MAV_SEVERITY_CRITICAL
                                                  if name == "imu" else mavlink.MAV_SEVERITY_WARNING))
                if name == "imu":
                    self.disarm("failsafe", "Failsafe: IMU lost, disarming")
            elif not bad and name in self.unhealthy:
                self.unhealthy.discard(name)
                self._broadcast.append(statustext(f"Sensor back: {name}", mavlink.MAV_SEVERITY_INFO))

    # --- GCS lost, battery critical: the failsafe pilot -----------------------------------------
    def _check_failsafes(self, t_us: int) -> None:
        """GCS lost: level and land in the air, stop the wheels and balance on the ground.
        Battery critical: the same, latched. A returning GCS ends the GCS failsafe."""
        p = self.params
        gcs_lost = (p.FS_GCS_ENABLE > 0.5 and self._gcs_heard_us is not None
                    and t_us - self._gcs_heard_us > p.FS_GCS_TIMEOUT * 1e6)
        if self.battery is not None and self.battery[0] < p.BATT_CRT_VOLT:
            self._batt_low_since_us = t_us if self._batt_low_since_us is None else self._batt_low_since_us
        else:
            self._batt_low_since_us = None
        batt = self._batt_low_since_us is not None and t_us - self._batt_low_since_us >= p.BATT_CRT_TIME * 1e6
        if self.failsafe is None and self.armed and (gcs_lost or batt):
            self._begin_failsafe("battery" if batt else "gcs", t_us, "battery critical" if batt else "GCS lost")
        elif self.failsafe == "gcs" and not gcs_lost:
            self.failsafe = None
            self._broadcast.append(statustext("Failsafe cleared: GCS regained", mavlink.MAV_SEVERITY_INFO))

    def _begin_failsafe(self, kind: str, t_us: int, what: str) -> None:
        """Fly the failsafe pilot from now (_failsafe_pilot), from the throttle held, at most hover."""
        self.failsafe = kind
        self._failsafe_since_us = t_us
        self._failsafe_throttle = min(self.sticks["throttle"], self.params.TRANS_T_HOVER)
        self._broadcast.append(statustext(f"Failsafe: {what}", mavlink.MAV_SEVERITY_CRITICAL))

    def _failsafe_pilot(self) -> PilotInput:
        """What the FC flies instead of the sticks in a failsafe."""
        p, m = self.params, self.mode
        if m in (Mode.AERIAL, Mode.TRANSITION):
            elapsed = ((self.last_time_us or 0) - self._failsafe_since_us) * 1e-6
            return PilotInput(throttle=max(0.0, self._failsafe_throttle - p.FS_LAND_RATE * elapsed))
        pilot = PilotInput()
        if m == Mode.DECOUPLED:  # keep the pitch it holds; no driving
            pilot.pitch_setpoint_rad = (2.0 * self.sticks["throttle"] - 1.0) * (math.pi / 2)
        return pilot
