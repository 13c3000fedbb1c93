"""A take-off stand: it holds the robot where it was placed until the propellers lift it.

Upright on its two wheels DoubleBee is unstable, and a flight controller that is not yet
balancing it (ArduCopter's BiCopter frame never does) lets it fall over before it can arm. A
real team flies it from a stand or a hand. The stand holds the chassis (the physics' hand weld)
until the propellers' thrust reaches `release_thrust_fraction` of the robot's weight, then lets
go. With `catch_within_m` set it catches the robot again where it is, as a stand's cradle does,
when its centre of mass comes down to within that height of where it stood, while the thrust
is under `catch_thrust_fraction` of its weight (a landing onto the stand).

Physics terms only: thrust is the propellers' true thrust (the motors' lag included), not any
wire's command, so the stand works the same under every flight controller.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # for annotations only: a plan that imports StandConfig loads no MuJoCo
    from .physics import DoubleBeePhysics, GroundTruth


@dataclass(frozen=True)
class StandConfig:
    release_thrust_fraction: float = 0.9   # let go when total thrust >= this x weight
    catch_within_m: float | None = None    # catch again this close (m) above the CG height it stood at
    catch_thrust_fraction: float = 0.8     # ... while total thrust < this x weight (below the release: no chatter)

    def __post_init__(self) -> None:
        if not 0.0 < self.release_thrust_fraction <= 2.0:
            raise ValueError(f"stand: release_thrust_fraction {self.release_thrust_fraction} is not in (0, 2]")
        if not 0.0 <= self.catch_thrust_fraction < self.release_thrust_fraction:
            raise ValueError(f"stand: catch_thrust_fraction {self.catch_thrust_fraction} must be in "
                             f"[0, release_thrust_fraction {self.release_thrust_fraction})")
        if self.catch_within_m is not None and not self.catch_within_m > 0.0:
            raise ValueError(f"stand: catch_within_m {self.catch_within_m} m must be > 0")


class Stand:
    """Holds the robot until thrust lifts it, and catches it again if so configured."""

    def __init__(self, physics: "DoubleBeePhysics", config: StandConfig = StandConfig()) -> None:
        self.physics = physics
        self.config = config
        m = physics.model
        self.weight_n = float(m.body_subtreemass[physics.chassis_id] * -m.opt.gravity[2])
        self.holding = False
        self.stood_at_m: float | None = None  # the CG height where it was first held
        self._has_flown = False  # caught only after a release: never before the first lift-off

    def engage(self) -> None:
        """Hold the robot where it is now."""
        self.physics.hold(True)
        self.holding = True
        if self.stood_at_m is None:
            self.stood_at_m = float(self.physics.data.xpos[self.physics.chassis_id][2])

    def tick(self, gt: "GroundTruth") -> dict | None:
        """After a physics step: when the stand lets go or catches, the event's fields
        (phase "release" or "catch", the thrust and the height then); else None."""
        phase = self._phase(gt)
        if phase is None:
            return None
        return {"phase": phase, "thrust_n": round(sum(gt.thrust_n), 3), "height_m": round(gt.position_m[2], 4)}

    def _phase(self, gt: "GroundTruth") -> str | None:
        thrust_n = gt.thrust_n[0] + gt.thrust_n[1]
        c = self.config
        if self.holding:
            if thrust_n >= c.release_thrust_fraction * self.weight_n:
                self.physics.hold(False)
                self.holding, self._has_flown = False, True
                return "release"
            return None
        assert self.stood_at_m is not None
        if (c.catch_within_m is not None and self._has_flown and gt.position_m[2] < self.stood_at_m + c.catch_within_m
                and thrust_n < c.catch_thrust_fraction * self.weight_n):
            self.engage()
            return "catch"
        return None
