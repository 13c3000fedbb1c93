"""Vehicle parameters, loaded from a TOML file such as fixtures/vehicles/doublebee.toml.

The file is the single source of the vehicle's numbers. Loading checks every field, so a
typo or a wrong type fails with one line naming the file, the field and the reason.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

from .actuators import OutputMap, OutputMapError

DEFAULT_VEHICLE = Path(__file__).resolve().parent.parent / "fixtures" / "vehicles" / "doublebee.toml"


class ConfigError(ValueError):
    """A config, vehicle or scenario file is wrong; the message names file, field and reason."""

    def __init__(self, path: str | Path, field_name: str, reason: str) -> None:
        self.path, self.field_name, self.reason = str(path), field_name, reason
        super().__init__(f"{path}: {field_name}: {reason}")


@dataclass(frozen=True)
class VehicleInfo:
    name: str
    mass_total_kg: float
    size_m: tuple[float, float, float]


@dataclass(frozen=True)
class ChassisParams:
    half_extent_m: tuple[float, float, float]
    cg_offset_z_m: float


@dataclass(frozen=True)
class WheelParams:
    radius_m: float
    width_m: float
    mass_kg: float
    axle_y_m: float
    axle_z_m: float
    friction: float


@dataclass(frozen=True)
class WheelMotorParams:
    gear_ratio: float
    voltage_max_v: float
    resistance_ohm: float
    kt_nm_per_a: float
    ke_v_s_per_rad: float
    current_max_a: float
    encoder_counts_per_rev: int

    @property
    def stall_torque_nm(self) -> float:
        """Wheel-side torque at the current limit."""
        return self.kt_nm_per_a * self.current_max_a * self.gear_ratio


@dataclass(frozen=True)
class ServoParams:
    torque_max_nm: float
    rate_max_rad_s: float
    range_rad: float
    kp_nm_per_rad: float
    kd_nm_s_per_rad: float


@dataclass(frozen=True)
class PropellerParams:
    pod_mass_kg: float
    pod_y_m: float
    pod_z_m: float
    thrust_site_z_m: float
    diameter_m: float
    thrust_max_n: float
    motor_time_constant_s: float
    yaw_torque_per_thrust_m: float
    spin: tuple[int, int]


@dataclass(frozen=True)
class ImuParams:
    site_m: tuple[float, float, float]
    gyro_noise_rad_s: float
    gyro_bias_rad_s: float
    accel_noise_m_s2: float
    accel_bias_m_s2: float


@dataclass(frozen=True)
class MagParams:
    field_ned_gauss: tuple[float, float, float]
    noise_gauss: float
    bias_gauss: float


@dataclass(frozen=True)
class BaroParams:
    sea_level_hpa: float
    temperature_c: float
    noise_hpa: float
    bias_hpa: float


@dataclass(frozen=True)
class RangefinderParams:
    site_m: tuple[float, float, float]
    min_m: float
    max_m: float
    noise_m: float
    bias_m: float
    rate_hz: float


@dataclass(frozen=True)
class GpsParams:
    home_lat_deg: float       # where the world's origin is on Earth (WGS-84)
    home_lon_deg: float
    home_alt_m: float         # above mean sea level
    rate_hz: float
    noise_m: float            # std of the position error, each horizontal axis
    noise_alt_m: float        # std of the position error, vertical
    noise_correlation_s: float  # the error's correlation time: a receiver's error wanders, it is not white
    vel_noise_m_s: float      # per-fix std, each axis
    satellites: int


@dataclass(frozen=True)
class EncoderParams:
    scale_bias: float
    rate_hz: float


@dataclass(frozen=True)
class SensorParams:
    seed_offset: int
    imu: ImuParams
    mag: MagParams
    baro: BaroParams
    rangefinder: RangefinderParams
    wheel_encoders: EncoderParams
    gps: GpsParams


@dataclass(frozen=True)
class CanParams:
    bitrate: int
    status_rate_hz: float
    tilt_left_node: int
    tilt_right_node: int
    wheel_left_node: int
    wheel_right_node: int
    command_timeout_s: float     # a node that hears no command for this long zeroes its output (wheels)


@dataclass(frozen=True)
class PowerParams:
    thrust_coefficient: float
    power_coefficient: float
    air_density_kg_m3: float
    motor_efficiency: float
    esc_efficiency: float
    thrust_reference_voltage_v: float
    wheel_gearbox_efficiency: float
    wheel_no_load_current_a: float
    wheel_driver_idle_w: float
    servo_idle_w: float
    servo_efficiency: float
    avionics_w: float


@dataclass(frozen=True)
class BatteryParams:
    cells: int
    capacity_mah: float
    internal_resistance_ohm: float
    soc_initial: float
    ocv_soc: tuple[float, ...]
    ocv_cell_v: tuple[float, ...]
    voltage_critical_v: float


@dataclass(frozen=True)
class PhysicsParams:
    timestep_s: float
    control_rate_hz: float
    ground_friction: float

    @property
    def substeps(self) -> int:
        """Physics steps per control period; load() has checked it is a whole number."""
        return round(1.0 / (self.control_rate_hz * self.timestep_s))


@dataclass(frozen=True)
class VehicleParams:
    vehicle: VehicleInfo
    chassis: ChassisParams
    wheels: WheelParams
    wheel_motor: WheelMotorParams
    servo: ServoParams
    propeller: PropellerParams
    sensors: SensorParams
    can: CanParams
    power: PowerParams
    battery: BatteryParams
    physics: PhysicsParams
    outputs: OutputMap      # which FC output drives which actuator (sim_server/actuators.py)
    source: str = field(default="<memory>", compare=False)

    @property
    def chassis_mass_kg(self) -> float:
        return self.vehicle.mass_total_kg - 2 * self.wheels.mass_kg - 2 * self.propeller.pod_mass_kg


def _convert(path: Path, name: str, tp: typing.Any, value: typing.Any) -> typing.Any:
    """Convert one TOML value to the annotated type, or raise ConfigError naming it."""
    if tp is OutputMap:
        return _output_map(path, name, value)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(path, name, f"expected a table, got {type(value).__name__}")
        return _build(path, name, tp, value)
    origin = typing.get_origin(tp)
    if origin is tuple and typing.get_args(tp)[1:] == (Ellipsis,):  # a table of any length
        if not isinstance(value, list) or len(value) < 2:
            raise ConfigError(path, name, f"expected a list of at least 2 numbers, got {value!r}")
        return tuple(_convert(path, f"{name}[{i}]", typing.get_args(tp)[0], v) for i, v in enumerate(value))
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list) or len(value) != len(args):
            raise ConfigError(path, name, f"expected a list of {len(args)} numbers, got {value!r}")
        return tuple(_convert(path, f"{name}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(path, name, f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(path, name, f"expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(path, name, f"expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(path, name, f"expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported field type {tp!r}")  # a bug in this module, not in the file


def _build(path: Path, prefix: str, cls: type, table: dict) -> typing.Any:
    hints = typing.get_type_hints(cls)
    fields = [f for f in dataclasses.fields(cls) if f.init and f.name != "source"]
    known = {f.name for f in fields}
    for key in table:
        if key not in known:
            raise ConfigError(path, f"{prefix}{key}", f"unknown field (expected one of {sorted(known)})")
    kwargs = {}
    for f in fields:
        name = f"{prefix}{f.name}"
        if f.name not in table:
            raise ConfigError(path, name, "missing")
        kwargs[f.name] = _convert(path, name + ("." if dataclasses.is_dataclass(hints[f.name]) else ""),
                                  hints[f.name], table[f.name])
    return cls(**kwargs)


def _check(path: Path, p: VehicleParams) -> None:
    """Physical sanity checks that a type check cannot catch."""
    positive = {
        "physics.timestep_s": p.physics.timestep_s, "physics.control_rate_hz": p.physics.control_rate_hz,
        "sensors.rangefinder.rate_hz": p.sensors.rangefinder.rate_hz,
        "sensors.wheel_encoders.rate_hz": p.sensors.wheel_encoders.rate_hz,
        "sensors.gps.rate_hz": p.sensors.gps.rate_hz,
        "sensors.gps.noise_correlation_s": p.sensors.gps.noise_correlation_s,
        "propeller.diameter_m": p.propeller.diameter_m, "propeller.thrust_max_n": p.propeller.thrust_max_n,
        "wheel_motor.gear_ratio": p.wheel_motor.gear_ratio, "wheel_motor.kt_nm_per_a": p.wheel_motor.kt_nm_per_a,
        "wheel_motor.resistance_ohm": p.wheel_motor.resistance_ohm, "wheels.radius_m": p.wheels.radius_m,
        "power.thrust_coefficient": p.power.thrust_coefficient, "power.power_coefficient": p.power.power_coefficient,
        "power.air_density_kg_m3": p.power.air_density_kg_m3,
        "power.thrust_reference_voltage_v": p.power.thrust_reference_voltage_v,
        "battery.cells": p.battery.cells, "battery.capacity_mah": p.battery.capacity_mah,
        "battery.internal_resistance_ohm": p.battery.internal_resistance_ohm,
        "vehicle.mass_total_kg": p.vehicle.mass_total_kg, "can.command_timeout_s": p.can.command_timeout_s,
    }
    for name, value in positive.items():
        if not value > 0:
            raise ConfigError(path, name, f"must be > 0, got {value!r}")
    ids = [p.can.tilt_left_node, p.can.tilt_right_node, p.can.wheel_left_node, p.can.wheel_right_node]
    for name, nid in zip(("tilt_left_node", "tilt_right_node", "wheel_left_node", "wheel_right_node"), ids):
        if not 1 <= nid <= 125:
            raise ConfigError(path, f"can.{name}", f"node id {nid} outside 1..125")
    if len(set(ids)) != len(ids):
        raise ConfigError(path, "can", f"node ids {ids} are not distinct")
    if p.chassis_mass_kg <= 0:
        raise ConfigError(path, "vehicle.mass_total_kg", "smaller than wheels plus propeller pods")
    ratio = 1.0 / (p.physics.control_rate_hz * p.physics.timestep_s)
    if p.physics.timestep_s > 0.001 + 1e-12:
        raise ConfigError(path, "physics.timestep_s", f"{p.physics.timestep_s} s is coarser than 1 kHz")
    if abs(ratio - round(ratio)) > 1e-6 * ratio or round(ratio) < 1:
        raise ConfigError(path, "physics.control_rate_hz",
                          f"control period {1 / p.physics.control_rate_hz} s is not a whole multiple "
                          f"of the physics step {p.physics.timestep_s} s (ratio {ratio:.6g})")
    b = p.battery
    if len(b.ocv_soc) != len(b.ocv_cell_v):
        raise ConfigError(path, "battery.ocv_cell_v", f"{len(b.ocv_cell_v)} voltages for {len(b.ocv_soc)} SOC points")
    if list(b.ocv_soc) != sorted(b.ocv_soc) or b.ocv_soc[0] != 0.0 or b.ocv_soc[-1] != 1.0:
        raise ConfigError(path, "battery.ocv_soc", "must rise from 0.0 to 1.0")
    if not 0.0 <= b.soc_initial <= 1.0:
        raise ConfigError(path, "battery.soc_initial", f"{b.soc_initial} outside 0..1")
    for name in ("motor_efficiency", "esc_efficiency", "wheel_gearbox_efficiency", "servo_efficiency"):
        eff = getattr(p.power, name)
        if not 0.0 < eff <= 1.0:
            raise ConfigError(path, f"power.{name}", f"{eff} outside (0, 1]")
    if not -90.0 <= p.sensors.gps.home_lat_deg <= 90.0:
        raise ConfigError(path, "sensors.gps.home_lat_deg", f"{p.sensors.gps.home_lat_deg} outside -90..90")
    if not -180.0 <= p.sensors.gps.home_lon_deg <= 180.0:
        raise ConfigError(path, "sensors.gps.home_lon_deg", f"{p.sensors.gps.home_lon_deg} outside -180..180")
    for sname in ("rangefinder", "wheel_encoders", "gps"):
        rate = getattr(p.sensors, sname).rate_hz
        div = p.physics.control_rate_hz / rate  # rate > 0: checked above
        if abs(div - round(div)) > 1e-9 or round(div) < 1:
            raise ConfigError(path, f"sensors.{sname}.rate_hz",
                              f"{rate} Hz does not divide the control rate {p.physics.control_rate_hz} Hz")


def _output_map(path: Path, name: str, value: typing.Any) -> OutputMap:
    if not isinstance(value, dict):
        raise ConfigError(path, name, f"expected a table, got {type(value).__name__}")
    try:
        return OutputMap.from_table(value)
    except OutputMapError as exc:
        raise ConfigError(path, f"{name}{exc.field}", exc.reason) from None


def load_outputs(path: str | Path) -> OutputMap:
    """An output map of its own file (its `[outputs]` table): a firmware's output order, such as
    fixtures/px4/*.toml or ArduPilot SITL's servo outputs, fixtures/sitl/servo_map.toml."""
    path = Path(path)
    raw = read_toml(path)
    extra = set(raw) - {"outputs"}
    if extra:
        raise ConfigError(path, sorted(extra)[0], "unknown table (expected [outputs])")
    if "outputs" not in raw:
        raise ConfigError(path, "outputs", "missing")
    return _output_map(path, "outputs.", raw["outputs"])


def read_toml(path: str | Path) -> dict:
    """A TOML file's tables, unchecked; a missing file or bad syntax is a ConfigError naming it."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(path, "<file>", "not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "<syntax>", str(exc)) from None


def load_vehicle(path: str | Path = DEFAULT_VEHICLE) -> VehicleParams:
    """Load and check a vehicle file."""
    return vehicle_from_table(read_toml(path), Path(path))


def vehicle_from_table(raw: dict, path: Path) -> VehicleParams:
    """Check a vehicle file's tables (`path` names them in errors) and build its parameters."""
    params = _build(path, "", VehicleParams, raw)
    params = dataclasses.replace(params, source=str(path))
    _check(path, params)
    # snap the step to period / substeps, so the period is an exact multiple in floating point too
    ph = params.physics
    snapped = 1.0 / (ph.control_rate_hz * ph.substeps)
    return dataclasses.replace(params, physics=dataclasses.replace(ph, timestep_s=snapped))


def with_control_rate(params: VehicleParams, rate_hz: float) -> VehicleParams:
    """The same vehicle at another control rate (a firmware's HIL sensor rate: PX4 HITL's 250 Hz),
    its physics step no coarser than the file's: whole substeps of the new period."""
    ph = params.physics
    if not rate_hz > 0 or (1e6 / rate_hz) % 1 > 1e-9:
        raise ConfigError(Path(params.source), "physics.control_rate_hz",
                          f"{rate_hz} Hz: its period is not a whole number of microseconds")
    substeps = math.ceil(1.0 / (rate_hz * ph.timestep_s) - 1e-9)
    return dataclasses.replace(params, physics=dataclasses.replace(ph, control_rate_hz=float(rate_hz),
                                                                   timestep_s=1.0 / (rate_hz * substeps)))
