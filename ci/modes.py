"""The mode manager's rules as data (docs/wire.md, mode rules), and the small functions that
consult them. Pure: they read the FC's state (`ModeState`) and change nothing; the FC enters
the mode they name (FlightController._enter) and answers the ground station.

- `RULES`: for each mode a ground station may ask for, the modes it may be entered from, the
  guards that refuse it now (in order: the first that refuses names the reason), and the mode
  actually entered (AERIAL is reached through TRANSITION). Staying in the current mode is
  always allowed.
- `ARM_GUARDS`: when arming is refused, and whether only for now (TEMPORARILY_REJECTED).
- `AUTOMATIC`: the changes the FC makes by itself, driven by the transition scale C
  (ground <-> aerial goes through TRANSITION, by the throttle).
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Protocol

from bridges.mavlink_hil import Mode

from .params import ParamStore

AIR_MODES = frozenset({Mode.TRANSITION, Mode.AERIAL})
ANY_MODE = frozenset(Mode)


class ModeState(Protocol):
    """What the rules read (FlightController has all of it)."""
    mode: Mode
    armed: bool
    airborne: bool
    params: ParamStore

    @property
    def wheels_failed(self) -> bool: ...

    @property
    def servo_stuck(self) -> bool: ...

    @property
    def gyro_calibrated(self) -> bool: ...

    @property
    def transition_scale(self) -> float: ...


class Guard(NamedTuple):
    """Refuses when `refuses(state)`; `why` may name the current mode as {cur}."""
    refuses: Callable[[ModeState], bool]
    why: str
    temporary: bool = False   # arming: TEMPORARILY_REJECTED rather than DENIED


class Rule(NamedTuple):
    entered_from: frozenset[Mode]
    guards: tuple[Guard, ...] = ()           # checked before where it is entered from
    not_from: str = ""                       # the reason when entered from elsewhere
    enters: Mode | None = None               # the mode actually entered, if not the one asked for


WHEELS_OK = Guard(lambda s: s.wheels_failed, "a wheel driver has failed")
THROTTLE_IDLE = Guard(lambda s: s.mode in AIR_MODES and s.transition_scale > 0.0, "lower the throttle to idle first")
ARMED = Guard(lambda s: not s.armed, "arm first")
_FROM_GROUND = frozenset({Mode.GROUND, Mode.TRANSITION, Mode.AERIAL})

# the mode asked for -> its rule
RULES: dict[Mode, Rule] = {
    Mode.IDLE: Rule(ANY_MODE),
    Mode.GROUND: Rule(ANY_MODE, (WHEELS_OK, THROTTLE_IDLE)),
    Mode.DECOUPLED: Rule(frozenset({Mode.IDLE, Mode.GROUND}), (WHEELS_OK,), "not from {cur}"),
    Mode.TRANSITION: Rule(_FROM_GROUND, (ARMED,), "only from GROUND"),
    Mode.AERIAL: Rule(_FROM_GROUND, (ARMED,), "only from GROUND", enters=Mode.TRANSITION),
}

# arming: the first guard that refuses names the reason ("Arm: ...")
ARM_GUARDS: tuple[Guard, ...] = (
    Guard(lambda s: s.mode == Mode.IDLE, "select a mode other than IDLE first"),
    Guard(lambda s: s.mode in AIR_MODES, "only in GROUND or DECOUPLED"),
    Guard(lambda s: s.wheels_failed, "a wheel driver has failed"),
    Guard(lambda s: s.servo_stuck, "a tilt servo is stuck"),
    Guard(lambda s: not s.gyro_calibrated, "gyro calibration running, keep still", temporary=True),
)


class Automatic(NamedTuple):
    """In `source`, when `when(state)`: enter `target`; `lifts_off` marks the robot airborne."""
    source: Mode
    when: Callable[[ModeState], bool]
    target: Mode
    lifts_off: bool = False


# checked in order, the first that applies is taken (one change a cycle)
AUTOMATIC: tuple[Automatic, ...] = (
    Automatic(Mode.TRANSITION, lambda s: s.transition_scale >= 1.0, Mode.AERIAL, lifts_off=True),
    Automatic(Mode.AERIAL, lambda s: s.transition_scale < s.params.TRANS_C_EXIT, Mode.TRANSITION),
    Automatic(Mode.TRANSITION, lambda s: s.airborne and s.transition_scale <= 0.0, Mode.GROUND),
)


def refusal(state: ModeState, wanted: Mode) -> str | None:
    """Why `wanted` is refused now, or None."""
    if wanted == state.mode:
        return None
    rule = RULES[wanted]
    for guard in rule.guards:
        if guard.refuses(state):
            return f"{wanted.name}: {guard.why.format(cur=state.mode.name)}"
    if state.mode not in rule.entered_from:
        return f"{wanted.name}: {rule.not_from.format(cur=state.mode.name)}"
    return None


def entered_as(wanted: Mode) -> Mode:
    """The mode entered when `wanted` is accepted."""
    return RULES[wanted].enters or wanted


def arm_refusal(state: ModeState) -> Guard | None:
    """The guard that refuses arming now, or None."""
    for guard in ARM_GUARDS:
        if guard.refuses(state):
            return guard
    return None


def automatic_change(state: ModeState) -> Automatic | None:
    """The change the FC makes by itself this cycle, or None."""
    for change in AUTOMATIC:
        if state.mode == change.source and change.when(state):
            return change
    return None
