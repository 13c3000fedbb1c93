"""Named parameters of the emulated flight controller, ArduPilot style (NAME = float).

Defaults are tuned on the bench's DoubleBee model. Sign conventions are the paper's
(docs/frames.md); docs/paper-notes.md explains why the pitch-loop gains are negative.

`ParamStore` is the one definition: a typed attribute per parameter under its ArduPilot
name, with its default, unit and description, so the FC's cycle reads `p.GND_KP` (a slot,
checked by type checkers) rather than a string key. The GCS's PARAM_SET goes through `set`,
which knows the names.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields


def _param(default: float, unit: str, doc: str) -> float:
    return field(default=default, metadata={"unit": unit, "doc": doc})  # type: ignore[return-value]


@dataclass(slots=True)
class ParamStore:
    """The FC's live parameter table."""

    AHRS_KP: float = _param(1.0, '1/s', 'Mahony proportional gain on the accelerometer error')
    AHRS_KI: float = _param(0.05, '1/s^2', 'Mahony integral gain (gyro bias)')
    AHRS_KP_AIR: float = _param(0.02, '1/s',
                           'Mahony P gain off the ground: in hover the accelerometer sees thrust, not gravity')
    GND_KV: float = _param(0.12, 'rad/(m/s)',
                           'ground mode: velocity loop gain K_v (pitch set-point per speed error)')
    GND_KP: float = _param(-12.0, 'N m/rad',
                           "ground mode: pitch-error gain K_p (negative in the paper's signs)")
    GND_KI: float = _param(-1.0, 'N m/(rad s)', 'ground mode: pitch-error integral gain K_i')
    GND_KD: float = _param(-1.0, 'N m s/rad', 'ground mode: pitch-error rate gain K_d')
    GND_KS: float = _param(0.1, 'N m/(rad/s)', 'ground mode: steer-rate gain K_gamma')
    GND_I_MAX: float = _param(0.5, 'rad s', 'ground mode: integrator clamp on the pitch error')
    GND_V_LPF_HZ: float = _param(5.0, 'Hz', 'ground mode: low-pass on the wheel speed estimate and its derivative')
    GND_D_LPF_HZ: float = _param(20.0, 'Hz', 'ground mode: low-pass on the D term, as a D-term filter (0: none)')
    AIR_ANG_RLL: float = _param(6.0, '1/s', 'aerial: attitude P gain K_R, roll')
    AIR_ANG_PIT: float = _param(6.0, '1/s', 'aerial: attitude P gain K_R, pitch')
    AIR_ANG_YAW: float = _param(3.0, '1/s', 'aerial: attitude P gain K_R, yaw')
    AIR_RLL_P: float = _param(0.2, '1/(rad/s)', 'aerial: roll-rate P (output: differential throttle)')
    AIR_RLL_I: float = _param(0.1, '1/rad', 'aerial: roll-rate I')
    AIR_RLL_D: float = _param(0.005, 's', 'aerial: roll-rate D')
    AIR_PIT_P: float = _param(0.15, 'rad/(rad/s)', 'aerial: pitch-rate P (output: common tilt)')
    AIR_PIT_I: float = _param(0.1, 'rad/rad', 'aerial: pitch-rate I')
    AIR_PIT_D: float = _param(0.003, 'rad s/rad', 'aerial: pitch-rate D')
    AIR_YAW_P: float = _param(0.12, 'rad/(rad/s)', 'aerial: yaw-rate P (output: differential tilt)')
    AIR_YAW_I: float = _param(0.05, 'rad/rad', 'aerial: yaw-rate I')
    AIR_YAW_D: float = _param(0.0, 'rad s/rad', 'aerial: yaw-rate D')
    AIR_I_MAX: float = _param(0.3, 'rad s', 'aerial: rate integrator clamp')
    TRANS_T_IDLE: float = _param(0.1, '1', 'transition: throttle at idle, C = 0 at or below')
    TRANS_T_HOVER: float = _param(0.74, '1', 'transition: hover throttle, C = 1 at or above')
    TRANS_C_EXIT: float = _param(0.8, '1',
                           'aerial -> transition (landing) when C falls below this; hysteresis against chatter at hover')
    DEC_KP: float = _param(2.0, '1/s', 'decoupled: pitch P, theta_dot_d = K_p (theta_d - theta)')
    DEC_T_HOLD: float = _param(0.42, '1', 'decoupled: T_hold, throttle that lifts the robot from lying flat')
    DEC_T_P: float = _param(0.5, '1/(rad/s)', 'decoupled: thrust PID on T_e, P')
    DEC_T_I: float = _param(0.3, '1/rad', 'decoupled: thrust PID, I')
    DEC_T_D: float = _param(0.0, 's', 'decoupled: thrust PID, D')
    DEC_S_P: float = _param(0.3, 'rad/(rad/s)', 'decoupled: tilt bias PID on the rate error, P')
    DEC_S_I: float = _param(0.0, 'rad/rad', 'decoupled: tilt bias PID, I')
    DEC_S_D: float = _param(0.0, 'rad s/rad', 'decoupled: tilt bias PID, D')
    DEC_T_WFF: float = _param(0.08, '1/(N m)',
                           "decoupled: throttle fed forward per N m of the wheels' commanded torque, over |sin theta|")
    DEC_I_MAX: float = _param(1.0, 'rad', 'decoupled: integrator clamp')
    DEC_KV: float = _param(0.6, 'N m/(m/s)', 'decoupled: open-loop wheel torque per commanded speed K_v')
    DEC_KS: float = _param(0.1, 'N m/(rad/s)',
                           'decoupled: open-loop wheel torque per commanded steer rate K_s')
    DEC_TE_RULE: float = _param(0.0, 'enum',
                           'decoupled: thrust-error sign rule, 0 = physical (default), 1 = as printed in the paper')
    PILOT_SPEED_MAX: float = _param(1.0, 'm/s', 'full stick forward speed, ground and decoupled')
    PILOT_STEER_MAX: float = _param(1.5, 'rad/s', 'full stick steer rate, ground and decoupled')
    PILOT_ANGLE_MAX: float = _param(0.52, 'rad', 'aerial: full stick roll or pitch angle (30 deg)')
    PILOT_YAW_RATE: float = _param(1.0, 'rad/s', 'aerial: full stick yaw rate')
    CAN_NODE: float = _param(10.0, 'id', "the FC's DroneCAN node id (ArduPilot CAN_D1_UC_NODE default)")
    CAN_SRV_RT: float = _param(200.0, 'Hz',
                           'actuator.ArrayCommand rate to the tilt servos (ArduPilot CAN_D1_UC_SRV_RT, 1-200)')
    CAN_ESC_RT: float = _param(400.0, 'Hz',
                           'esc.RawCommand rate to the wheel drivers (the loop rate, as ArduPilot sends ESCs)')
    CAN_NODE_TIMEOUT: float = _param(2.0, 's',
                           'a CAN node silent this long is reported lost and the FC disarms')
    WHEEL_RADIUS: float = _param(0.06, 'm', 'wheel radius, for odometry')
    WHEEL_STALL_TQ: float = _param(1.37, 'N m',
                           'wheel torque at full duty from standstill; torque -> duty scaling')
    SERVO_RANGE: float = _param(1.92, 'rad', 'tilt servo travel at +-1 output')
    SRV_RATE_MAX: float = _param(6.5, 'rad/s',
                           "tilt servo slew rate, for the servo monitor's model of where it should be")
    SRV_MON_ERR: float = _param(0.08, 'rad',
                           'servo monitor: reported angle this far from the modelled one ...')
    SRV_MON_TIME: float = _param(0.25, 's',
                           '... for this long (HIL time) and the servo is stuck; 0 turns the monitor off')
    FS_GCS_ENABLE: float = _param(1.0, 'bool',
                           'failsafe on losing the GCS link (no message from a ground station for FS_GCS_TIMEOUT)')
    FS_GCS_TIMEOUT: float = _param(3.0, 's', 'GCS silence (HIL time) that starts the GCS failsafe')
    FS_LAND_RATE: float = _param(0.03, '1/s',
                           'failsafe in the air: level, and lower the throttle at this rate until on the wheels')
    FS_HIL_TIMEOUT: float = _param(0.5, 's',
                           'real time: no HIL_SENSOR this long (wall time) and the FC disarms')
    FS_SENS_TIMEOUT: float = _param(0.5, 's',
                           'a sensor not updated this long (HIL time) is reported unhealthy; the IMU disarms')
    FS_STUCK_SAMPLES: float = _param(40.0, 'count',
                           'a sensor repeating its exact value this many updates is stuck (noise never does)')
    BATT_CRT_VOLT: float = _param(19.8, 'V',
                           'battery critical below this pack voltage (3.3 V a cell on 6S) for BATT_CRT_TIME')
    BATT_CRT_TIME: float = _param(2.0, 's', 'how long the pack must stay below BATT_CRT_VOLT')
    MOT_BAT_VOLT_MAX: float = _param(24.6, 'V',
                           'thrust voltage compensation: the pack voltage the gains were tuned at (full 6S under '
                           'hover load); the throttle is scaled by it over the filtered pack voltage (0: off)')
    MOT_BAT_VOLT_MIN: float = _param(19.8, 'V', 'thrust voltage compensation: the lowest voltage it compensates for')

    @classmethod
    def defaults(cls) -> "ParamStore":
        return cls()

    @property
    def values(self) -> dict[str, float]:
        """Every parameter by name, in definition order."""
        return {name: getattr(self, name) for name in PARAM_DEFS}

    def set(self, name: str, value: float) -> None:
        if name not in PARAM_DEFS:
            raise KeyError(f"unknown FC parameter {name!r}; known: {', '.join(PARAM_DEFS)}")
        setattr(self, name, float(value))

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


# name: (default, unit, description), for the GCS parameter protocol and the docs
PARAM_DEFS: dict[str, tuple[float, str, str]] = {
    f.name: (f.default, f.metadata["unit"], f.metadata["doc"]) for f in fields(ParamStore)}
