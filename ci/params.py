"""Named parameters of the emulated flight controller, ArduPilot style (NAME = float).

Defaults are tuned on the bench's DoubleBee model. Sign conventions are the paper's
(docs/frames.md); docs/paper-notes.md explains why the pitch-loop gains are negative.
"""
from __future__ import annotations

from dataclasses import dataclass

# name: (default, unit, description)
PARAM_DEFS: dict[str, tuple[float, str, str]] = {
    "AHRS_KP": (1.0, "1/s", "Mahony proportional gain on the accelerometer error"),
    "AHRS_KI": (0.05, "1/s^2", "Mahony integral gain (gyro bias)"),
    "GND_KV": (0.12, "rad/(m/s)", "ground mode: velocity loop gain K_v (pitch set-point per speed error)"),
    "GND_KP": (-12.0, "N m/rad", "ground mode: pitch-error gain K_p (negative in the paper's signs)"),
    "GND_KI": (-1.0, "N m/(rad s)", "ground mode: pitch-error integral gain K_i"),
    "GND_KD": (-1.0, "N m s/rad", "ground mode: pitch-error rate gain K_d"),
    "GND_KS": (0.1, "N m/(rad/s)", "ground mode: steer-rate gain K_gamma"),
    "GND_I_MAX": (0.5, "rad s", "ground mode: integrator clamp on the pitch error"),
    "GND_V_LPF_HZ": (10.0, "Hz", "ground mode: low-pass on the wheel speed estimate"),
    "WHEEL_RADIUS": (0.06, "m", "wheel radius, for odometry"),
    "WHEEL_STALL_TQ": (1.37, "N m", "wheel torque at full duty from standstill; torque -> duty scaling"),
    "SERVO_RANGE": (1.92, "rad", "tilt servo travel at +-1 output"),
}


@dataclass
class ParamStore:
    """The FC's live parameter table."""

    values: dict[str, float]

    @classmethod
    def defaults(cls) -> "ParamStore":
        return cls({name: d[0] for name, d in PARAM_DEFS.items()})

    def set(self, name: str, value: float) -> None:
        if name not in PARAM_DEFS:
            raise KeyError(f"unknown FC parameter {name!r}; known: {', '.join(PARAM_DEFS)}")
        self.values[name] = float(value)

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def apply_overrides(self, items: list[str]) -> None:
        """Apply NAME=VALUE strings from the command line."""
        for item in items:
            name, sep, value = item.partition("=")
            if not sep:
                raise ValueError(f"--param {item!r}: expected NAME=VALUE")
            try:
                self.set(name.strip(), float(value))
            except ValueError:
                raise ValueError(f"--param {item!r}: {value!r} is not a number") from None
