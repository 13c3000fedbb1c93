"""The world's hands on the robot, not the FC's: placing it, holding it like a hand, carrying it,
and the take-off stand (sim_server/stand.py). Each is an event in the recording."""
from __future__ import annotations

import math
from typing import Iterator

from sim_server.plant import Plant
from sim_server.stand import Stand, StandConfig

from hil.bench.tap import RecordingTap

Pose = tuple[tuple[float, float, float], tuple[float, float, float, float]]


def quat_zyx(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """w, x, y, z of yaw about z, then pitch about y, then roll about x."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2),
                              math.cos(yaw / 2), math.sin(yaw / 2))
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def euler_zyx(q: tuple[float, ...]) -> tuple[float, float, float]:
    """Roll, pitch, yaw (Z-Y-X) of a quaternion w, x, y, z."""
    w, x, y, z = q
    return (math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)), math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
            math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


class Hand:
    """A hand and a stand for the robot; the bench's facade steps while it carries."""

    def __init__(self, plant: Plant, tap: RecordingTap) -> None:
        self.plant, self.physics, self.tap = plant, plant.physics, tap
        self._stand: Stand | None = None   # a take-off stand, while the robot is on one

    def place(self, pitch_rad: float) -> None:
        self.physics.place_on_wheels(pitch_rad)
        self.tap.event("place", pitch_rad=pitch_rad)

    def hold(self, pitch_rad: float) -> None:
        self._stand = None
        self.physics.place_on_wheels(pitch_rad)
        self.physics.hold(True)
        self.tap.event("hold", pitch_rad=pitch_rad)

    def release(self) -> None:
        self._stand = None
        self.physics.hold(False)
        self.tap.event("release")

    def carry_path(self, roll_rad: float, pitch_rad: float, yaw_rad: float, height_m: float,
                   periods: int) -> Iterator[Pose]:
        """The hand's poses, one a period, from where it is to this attitude and centre height."""
        if not self.physics.held:
            raise ValueError("carry(): the robot must be held (hold_at_pitch) before it is carried")
        (x, y, z0), q0 = self.physics.hand_pose
        start = euler_zyx(q0)
        goal = (roll_rad, pitch_rad, yaw_rad)
        for k in range(1, periods + 1):
            f = k / periods
            r, p, w = (a + (b - a) * f for a, b in zip(start, goal))
            yield (x, y, z0 + (height_m - z0) * f), quat_zyx(r, p, w)

    def stand(self, pitch_rad: float, config: StandConfig) -> None:
        self.physics.place_on_wheels(pitch_rad)
        self._stand = Stand(self.physics, config)
        self._stand.engage()
        self.tap.event("stand", phase="hold", pitch_rad=pitch_rad, weight_n=round(self._stand.weight_n, 3),
                       release_thrust_fraction=config.release_thrust_fraction, catch_within_m=config.catch_within_m,
                       catch_thrust_fraction=config.catch_thrust_fraction)

    @property
    def on_stand(self) -> bool:
        return self._stand is not None and self._stand.holding

    def tick(self) -> None:
        """After each period: the stand lets go or catches the robot."""
        if self._stand is not None:
            changed = self._stand.tick(self.plant.ground_truth())
            if changed is not None:
                self.tap.event("stand", **changed)
