"""DoubleBee HIL bench. `from hil import ...` is the plan API (hil/plans/plan.py): what test
plans import, and all they import besides the standard library and pytest.

`import hil` stays cheap (every `hil.*` module passes through here): the plan API's names are
loaded from hil.plans.plan on first use (PEP 562), not when the package is imported.
"""
TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (type checkers read it as such)

# the same list as hil.plans.plan.__all__ (tests/test_plan_api.py checks it)
__all__ = [
    "Mode", "CopterMode", "Px4Mode", "MavResult", "MavCmd", "LinkFaults", "StandConfig",
    "SensorFault", "ActuatorFault", "CanNodeFault", "CanBusFault", "FcRestart", "LinkFault",
    "time_s", "period_s", "truth", "pitch_deg",
    "stand_up_and_arm", "GYRO_CAL_S", "AltitudePilot", "roll_pitch_deg", "attitude_deg", "arm_when_ready",
    "px4_hover_from_stand", "px4_prearm_ok", "px4_take_off", "px4_hold", "px4_land",
    "ardupilot_take_off", "ardupilot_hold", "ardupilot_land", "ardupilot_stream", "ardupilot_log_nodes",
    "can_sensors", "can_fix", "can_node_names", "esc_rpm",
    "settle_time_s", "rms", "hf_rms", "overshoot", "window", "step_response",
]


def __getattr__(name: str) -> object:
    if name in __all__:
        # heavy optional: the plan API loads pymavlink and the fault layer; `import hil.record` need not
        from hil.plans import plan
        value = getattr(plan, name)
        globals()[name] = value  # once: later look-ups are plain attributes
        return value
    raise AttributeError(f"module 'hil' has no attribute {name!r}")


def __dir__() -> list:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # for type checkers and editors: the same names, eagerly
    from hil.plans.plan import (GYRO_CAL_S, ActuatorFault, AltitudePilot, CanBusFault, CanNodeFault, CopterMode,
                                FcRestart, LinkFault, LinkFaults, MavCmd, MavResult, Mode, Px4Mode, SensorFault,
                                px4_hold, px4_hover_from_stand, px4_land, px4_prearm_ok,
                                px4_take_off,
                                StandConfig, arm_when_ready, attitude_deg, hf_rms, overshoot, period_s, pitch_deg, rms,
                                roll_pitch_deg, settle_time_s, stand_up_and_arm, step_response, time_s, truth, window)
