"""The sim's side of the actuator interface: the normalised controls the plant takes.

An ESC, a servo and a motor driver turn a -1..1 or 0..1 signal into thrust, angle and voltage;
that arithmetic runs natively each period (sim_server/plant.py `Plant.actuate`, native/src/
plant.rs). The plant knows no wire: which HIL_ACTUATOR_CONTROLS channel (or SITL
output) carries which control is data: the vehicle file's `[outputs]` or a target's own map
(an `OutputMap`, below; docs/wire.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

@dataclass(frozen=True)
class PlantControls:
    """What the actuators are asked for, (left, right) each, in the drivers' own units:
    `throttle` 0..1 of the ESC, `tilt_units` -1..1 of the servo's range, `wheel_duty` -1..1 of
    the wheel driver's voltage. Out-of-range values are taken as given; `Plant.actuate`
    saturates them, as the drivers do."""
    throttle: tuple[float, float] = (0.0, 0.0)
    tilt_units: tuple[float, float] = (0.0, 0.0)
    wheel_duty: tuple[float, float] = (0.0, 0.0)


ACTUATORS = ("thrust_left", "thrust_right", "tilt_left", "tilt_right", "wheel_left", "wheel_right")
UNIT_RANGE = {"thrust": (0.0, 1.0), "tilt": (-1.0, 1.0), "wheel": (-1.0, 1.0)}  # PlantControls' units


class OutputMapError(ValueError):
    """A wrong output map; `field` names the entry (the loader adds the file)."""

    def __init__(self, field: str, reason: str) -> None:
        self.field, self.reason = field, reason
        super().__init__(f"{field}: {reason}")


@dataclass(frozen=True)
class Output:
    """One FC output wired to one actuator: `index` in the FC's output array (0-based:
    HIL_ACTUATOR_CONTROLS.controls[i], or SITL's SERVO(i+1)); `range` the output's values at the
    two ends of the actuator's unit range (thrust 0..1, tilt and wheel -1..1); `sign` -1 when the
    actuator is mounted reversed."""
    actuator: str
    index: int
    range: tuple[float, float]
    sign: int = 1

    def __post_init__(self) -> None:
        # once, not each period: the unit range, and the output's value per unit and at 0
        lo, hi = UNIT_RANGE[self.actuator.split("_")[0]]
        per_unit = (self.range[1] - self.range[0]) / (hi - lo)
        object.__setattr__(self, "_lo_hi", (lo, hi))
        object.__setattr__(self, "_per_unit", per_unit)
        object.__setattr__(self, "_zero", self.range[0] - lo * per_unit)

    def unit(self, value: float) -> float:
        """The output's value -> the actuator's control, saturated at its unit range. Taken as
        (value - zero) / per_unit, so an identity map gives the value back exactly."""
        lo, hi = self._lo_hi
        return self.sign * min(hi, max(lo, (value - self._zero) / self._per_unit))


@dataclass(frozen=True)
class OutputMap:
    """Which FC output drives which actuator, and how its value maps: the vehicle's wiring, as
    data. An actuator with no output rests (no thrust, servo centred, wheel unpowered). An output
    at `undriven` (SITL's 0 us) is not driven, and its actuator rests too."""
    outputs: tuple[Output, ...]
    undriven: float | None = None

    @classmethod
    def from_table(cls, table: dict[str, Any]) -> "OutputMap":
        """From a TOML table: `actuator = {index = N, range = [LOW, HIGH], sign = 1}` for each
        actuator wired, and `undriven = V` if the outputs have a not-driven value."""
        undriven = table.get("undriven")
        if undriven is not None and (isinstance(undriven, bool) or not isinstance(undriven, (int, float))):
            raise OutputMapError("undriven", f"expected a number, got {undriven!r}")
        outs: list[Output] = []
        for name, entry in table.items():
            if name == "undriven":
                continue
            if name not in ACTUATORS:
                raise OutputMapError(name, f"unknown actuator (expected one of {list(ACTUATORS)} or undriven)")
            if not isinstance(entry, dict):
                raise OutputMapError(name, f"expected a table {{index = N, range = [LOW, HIGH]}}, got {entry!r}")
            extra = set(entry) - {"index", "range", "sign"}
            if extra:
                raise OutputMapError(f"{name}.{sorted(extra)[0]}", "unknown field (expected index, range, sign)")
            index, rng, sign = entry.get("index"), entry.get("range"), entry.get("sign", 1)
            if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < 32:
                raise OutputMapError(f"{name}.index", f"expected an output number 0..31, got {index!r}")
            if (not isinstance(rng, list) or len(rng) != 2
                    or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in rng)
                    or rng[0] == rng[1]):
                raise OutputMapError(f"{name}.range", f"expected two different numbers [LOW, HIGH], got {rng!r}")
            if sign not in (1, -1) or isinstance(sign, bool):
                raise OutputMapError(f"{name}.sign", f"expected 1 or -1, got {sign!r}")
            if sign == -1 and name.startswith("thrust"):
                raise OutputMapError(f"{name}.sign", "a propeller's throttle cannot be reversed (0..1)")
            outs.append(Output(name, index, (float(rng[0]), float(rng[1])), sign))
        used: dict[int, str] = {}
        for o in outs:
            if o.index in used:
                raise OutputMapError(f"{o.actuator}.index", f"output {o.index} already drives {used[o.index]}")
            used[o.index] = o.actuator
        return cls(tuple(outs), None if undriven is None else float(undriven))

    def controls(self, values: Sequence[float]) -> dict[str, float]:
        """Each wired actuator's control in its unit range, from the FC's output values."""
        out: dict[str, float] = {}
        for o in self.outputs:
            v = values[o.index] if o.index < len(values) else self.undriven
            if v is None or v == self.undriven or not math.isfinite(v):  # NaN would saturate to full throw
                continue
            out[o.actuator] = o.unit(v)
        return out

    def plant_controls(self, values: Sequence[float]) -> PlantControls:
        """The FC's output values -> the plant's controls."""
        c = self.controls(values)
        g = lambda a: c.get(a, 0.0)
        return PlantControls(throttle=(g("thrust_left"), g("thrust_right")),
                             tilt_units=(g("tilt_left"), g("tilt_right")),
                             wheel_duty=(g("wheel_left"), g("wheel_right")))

    def index_of(self, actuator: str) -> int | None:
        """The output that drives this actuator, if any."""
        return next((o.index for o in self.outputs if o.actuator == actuator), None)
