"""A scripted pilot for plans: what a person on the sticks would do, with eyes on the robot.

It reads the robot's true altitude (what the pilot sees) and answers with sticks; it never
touches the FC's internals. Hand-written: a PD on altitude is all a hover needs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from typing import TYPE_CHECKING

from bridges.mavlink_hil import Mode

from hil.gcs.vehicle import GroundStation, VehicleCommandError

if TYPE_CHECKING:  # for annotations only
    from sim_server.physics import GroundTruth

    from hil.bench.bench import Bench

GYRO_CAL_S = 1.2  # held still this long after boot, the FC's gyro calibration is done


def stand_up_and_arm(bench: "Bench", vehicle: "GroundStation | None" = None, mode: Mode = Mode.GROUND, *,
                     pitch_deg: float = 0.0, held: bool = True, throttle: float | None = None) -> None:
    """What a person does first: put the robot on its wheels at `pitch_deg` and keep it still
    while the FC calibrates its gyro (GYRO_CAL_S), select the mode, arm, let go.

    held=True: a hand holds it there (any pitch; upright by default) and lets go once armed.
    held=False: it is laid there and rests on its own (lying flat, at +-90 deg), nothing to
    let go. throttle: put the throttle stick there before selecting the mode (decoupled mode
    reads it as the pitch set-point: 0.0 is -90 deg); None leaves the sticks alone.
    vehicle: the plan's `vehicle` (default: the bench's own, the same object)."""
    vehicle = bench.vehicle if vehicle is None else vehicle
    if held:
        bench.hold_at_pitch(math.radians(pitch_deg))
    else:
        bench.place_at_pitch(math.radians(pitch_deg))
    bench.run_for(GYRO_CAL_S)
    if throttle is not None:
        vehicle.set_sticks(throttle=throttle)
    vehicle.set_mode(mode)
    vehicle.arm()
    if held:
        bench.release()


def arm_when_ready(bench: "Bench", vehicle: "GroundStation", mode: int, timeout_s: float = 90.0) -> float:
    """Another firmware's arming, as a pilot does it: wait for its first HEARTBEAT, throttle
    down, select `mode` and try to arm once a second of sim time until its pre-arm checks
    pass (ArduCopter's EKF, gyros and GPS settle in 20-30 s of sim time after boot). Returns
    the sim time at which it armed; TimeoutError with its last STATUSTEXT otherwise."""
    t0 = bench.time_s
    bench.run_until(lambda: getattr(vehicle, "heartbeats", 1) > 0, timeout_s, "the FC's first HEARTBEAT")
    vehicle.set_sticks(throttle=0.0)
    while True:
        try:
            vehicle.set_mode(mode)  # type: ignore[arg-type]
            vehicle.arm()
            return bench.time_s
        except (VehicleCommandError, TimeoutError):
            if bench.time_s - t0 > timeout_s:
                last = vehicle.status_texts[-1] if vehicle.status_texts else "no STATUSTEXT"
                raise TimeoutError(f"not armed within {timeout_s} s of sim time; last: {last}") from None
            bench.run_for(1.0)


@dataclass
class AltitudePilot:
    hover_throttle: float
    kp_per_m: float = 0.3
    kd_per_m_s: float = 0.25

    angle_max_rad: float = 0.52       # the FC's PILOT_ANGLE_MAX: full stick
    drift_gain_rad_per_m_s: float = 0.1

    def throttle(self, truth: GroundTruth, altitude_m: float) -> float:
        z, vz = truth.position_m[2], truth.velocity_m_s[2]
        return max(0.0, min(1.0, self.hover_throttle + self.kp_per_m * (altitude_m - z) - self.kd_per_m_s * vz))

    def stop_drift(self, truth: GroundTruth) -> dict[str, float]:
        """Roll and pitch sticks that null the horizontal drift, as a pilot does before landing.

        Pitch (paper sign, top forward) accelerates +x; roll (left side up) accelerates -y."""
        vx, vy = truth.velocity_m_s[0], truth.velocity_m_s[1]
        k = self.drift_gain_rad_per_m_s / self.angle_max_rad
        clamp = lambda v: max(-0.5, min(0.5, v))
        return {"pitch": clamp(-k * vx), "roll": clamp(k * vy)}


def roll_pitch_deg(truth: GroundTruth) -> tuple[float, float]:
    """Roll about body x and pitch about body y (paper sign), ZYX, from the true quaternion."""
    w, x, y, z = truth.quat_wxyz
    r20 = 2 * (x * z - w * y)
    r21 = 2 * (y * z + w * x)
    r22 = w * w - x * x - y * y + z * z
    return math.degrees(math.atan2(r21, r22)), math.degrees(math.asin(max(-1.0, min(1.0, -r20))))


def attitude_deg(bench: "Bench") -> float:
    """The larger of the true roll and pitch, in degrees: how far from level the robot is."""
    return max(abs(a) for a in roll_pitch_deg(bench.plant.ground_truth()))


def land_on_stand(bench: "Bench", vehicle: GroundStation, mode: int, who: str) -> tuple[float, float]:
    """Switch to the firmware's land mode and wait for its land detector to disarm it (40 s at
    most); the time that took and the largest attitude on the way, degrees."""
    vehicle.set_mode(mode)
    t0 = bench.time_s
    with bench.trace(attitude_deg) as landing:
        bench.run_until(lambda: not vehicle.armed, 40.0, f"{who} disarms after landing")
    return bench.time_s - t0, max(a for _, a in landing)
