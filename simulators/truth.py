"""The simulator truth file (docs/truth.md): the IMU's real error model and the lab's physics.

Every error coefficient is a number or a list of polynomial coefficients in (T − 20 °C), constant term
first, T the IMU's internal temperature. Per-axis values are ``{x, y, z}`` mappings; a single number or
polynomial applies to all three axes; any key may be left out and takes its default. Noise densities are
plain non-negative numbers (temperature independent). Units are in the key names; ``docs/truth.md``
lists every key with its default.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
import yaml
from pydantic import Field, PlainValidator, field_validator, model_validator

from drivers.config import FieldValueError, StrictModel, load_model, parse_yaml, validate_data

REFERENCE_TEMP_C = 20.0

Coefficient = float | tuple[float, ...]


# YAML 1.1 (PyYAML) reads an exponent without a decimal point, such as -4e-4, as a string.
_EXPONENT_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _number(value: Any) -> float | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        return float(value)
    if isinstance(value, str) and _EXPONENT_NUMBER.fullmatch(value.strip()):
        number = float(value)
        return number if math.isfinite(number) else None
    return None


def _parse_coefficient(value: Any) -> Coefficient:
    allowed = "must be a number or a non-empty list of numbers (polynomial in T − 20 °C, constant first)"
    number = _number(value)
    if number is not None:
        return number
    if isinstance(value, list | tuple) and value:
        numbers = [_number(c) for c in value]
        if all(n is not None for n in numbers):
            return tuple(n for n in numbers if n is not None)
    raise ValueError(f"{allowed} (got {value!r})")


def _parse_noise(value: Any) -> float:
    number = _number(value)
    if number is None or not number >= 0:
        raise ValueError(f"must be a number >= 0 (got {value!r})")
    return number


def _parse_vector(size: int, unit: str) -> Any:
    def parse(value: Any) -> tuple[float, ...]:
        if isinstance(value, list | tuple) and len(value) == size:
            numbers = [_number(c) for c in value]
            if all(n is not None for n in numbers):
                return tuple(n for n in numbers if n is not None)
        raise ValueError(f"must be a list of {size} numbers in {unit} (got {value!r})")

    return PlainValidator(parse)


Coef = Annotated[Coefficient, PlainValidator(_parse_coefficient)]
NoiseDensity = Annotated[float, PlainValidator(_parse_noise)]


def evaluate(coefficient: Coefficient, temp_c: float) -> float:
    """The coefficient's value at IMU temperature ``temp_c``."""
    if isinstance(coefficient, float):
        return coefficient
    dt = temp_c - REFERENCE_TEMP_C
    value = 0.0
    for c in reversed(coefficient):
        value = value * dt + c
    return value


def polynomial(coefficient: Coefficient) -> tuple[float, ...]:
    """The coefficient as polynomial coefficients in (T − 20 °C), constant term first."""
    return (coefficient,) if isinstance(coefficient, float) else coefficient


class AxisCoefficients(StrictModel):
    """One coefficient per body axis."""

    x: Coef
    y: Coef
    z: Coef


class Misalignment(StrictModel):
    """Off-diagonal terms; ``xy`` is the response of axis x to an input about (along) axis y."""

    xy: Coef
    xz: Coef
    yx: Coef
    yz: Coef
    zx: Coef
    zy: Coef


class AxisNoise(StrictModel):
    """One noise density per body axis."""

    x: NoiseDensity
    y: NoiseDensity
    z: NoiseDensity


def _valid_for_all(model: type[StrictModel], value: Any) -> bool:
    parse = _parse_noise if model is AxisNoise else _parse_coefficient
    try:
        parse(value)
    except ValueError:
        return False
    return True


def _axis_keys(model: type[StrictModel]) -> tuple[str, ...]:
    return tuple(model.model_fields)


class _AxisSection(StrictModel):
    """A truth section whose per-axis fields accept one value for all axes or a partial mapping."""

    _per_axis: ClassVar[dict[str, tuple[str, ...]]] = {}

    @model_validator(mode="before")
    @classmethod
    def _expand_axes(cls, data: Any) -> Any:
        if not isinstance(data, Mapping):
            return data
        out = dict(data)
        for name, info in cls.model_fields.items():
            model = info.annotation
            if name not in out or not isinstance(model, type) or not issubclass(model, StrictModel):
                continue
            if model not in (AxisCoefficients, Misalignment, AxisNoise):
                continue
            keys = _axis_keys(model)
            value = out[name]
            default = info.get_default(call_default_factory=True)
            merged = default.model_dump() if isinstance(default, StrictModel) else {}
            if isinstance(value, Mapping):
                merged.update(value)
            elif _valid_for_all(model, value):
                merged = dict.fromkeys(keys, value)
            else:
                merged[keys[0]] = value  # one error for the field, not one per axis
            out[name] = merged
        return out


class ImuSection(_AxisSection):
    model: str = "fogcal-sim FOG IMU"
    serial: str = "SIM-0001"
    rate_hz: float = Field(default=200.0, gt=0, le=100_000)
    lever_arm_m: Annotated[tuple[float, float, float], _parse_vector(3, "m [x, y, z]")] = (0.02, -0.01, 0.0)
    output_filter_hz: float | None = Field(default=None, gt=0)

    @field_validator("rate_hz")
    @classmethod
    def _whole_ns_period(cls, rate_hz: float) -> float:
        period_ns = 1e9 / rate_hz
        if abs(period_ns - round(period_ns)) > 1e-3:
            raise ValueError(f"must divide one second into a whole number of nanoseconds (got {rate_hz})")
        return rate_hz

    @field_validator("lever_arm_m")
    @classmethod
    def _small_lever_arm(cls, lever_arm_m: tuple[float, float, float]) -> tuple[float, float, float]:
        if any(abs(v) > 1.0 for v in lever_arm_m):
            raise ValueError(f"each component must be within ±1 m (got {list(lever_arm_m)})")
        return lever_arm_m


class GyroSection(_AxisSection):
    bias_dph: AxisCoefficients = AxisCoefficients(
        x=(1.5, 0.02, -4e-4), y=(0.8, -0.015, 3e-4), z=(-2.0, 0.03, 2e-4)
    )
    scale_factor_ppm: AxisCoefficients = AxisCoefficients(x=(150.0, 1.5), y=(-80.0, 2.0), z=(60.0, -1.2))
    misalignment_urad: Misalignment = Misalignment(
        xy=(120.0, 0.4), xz=-80.0, yx=40.0, yz=(60.0, -0.3), zx=-30.0, zy=90.0
    )
    asymmetry_ppm: AxisCoefficients = AxisCoefficients(x=100.0, y=-60.0, z=80.0)
    nonlinearity_ppm: AxisCoefficients = AxisCoefficients(x=200.0, y=150.0, z=-120.0)
    arw_deg_rthr: AxisNoise = AxisNoise(x=0.02, y=0.02, z=0.02)
    bias_instability_dph: AxisNoise = AxisNoise(x=0.1, y=0.1, z=0.1)
    rate_random_walk_dph_rthr: AxisNoise = AxisNoise(x=0.0, y=0.0, z=0.0)
    thermal_rate_dph_per_cpm: AxisCoefficients = AxisCoefficients(x=0.0, y=0.0, z=0.0)


class AccelSection(_AxisSection):
    bias_ug: AxisCoefficients = AxisCoefficients(x=(120.0, 15.0), y=(-80.0, -12.0), z=(200.0, 20.0, 0.1))
    scale_factor_ppm: AxisCoefficients = AxisCoefficients(x=(250.0, 15.0), y=(-180.0, 12.0), z=(120.0, -20.0))
    misalignment_urad: Misalignment = Misalignment(
        xy=90.0, xz=-110.0, yx=70.0, yz=(50.0, 0.5), zx=-60.0, zy=100.0
    )
    vrw_mps_rthr: AxisNoise = AxisNoise(x=0.02, y=0.02, z=0.02)
    bias_instability_ug: AxisNoise = AxisNoise(x=10.0, y=10.0, z=10.0)


class ThermalSection(StrictModel):
    time_constant_s: float = Field(default=1500.0, gt=0)
    self_heating_c: float = Field(default=6.0, ge=-20, le=50)
    ambient_c: float = Field(default=22.0, ge=-40, le=60)
    air_time_constant_s: float = Field(default=60.0, gt=0)
    off_time_constant_s: float = Field(default=3600.0, gt=0)
    max_ramp_c_per_min: float = Field(default=5.0, gt=0)
    air_noise_c: float = Field(default=0.02, ge=0)
    door_open_mix: float = Field(default=0.3, ge=0, le=1)
    min_setpoint_c: float = -70.0
    max_setpoint_c: float = 180.0

    @model_validator(mode="after")
    def _ordered_limits(self) -> ThermalSection:
        if not self.min_setpoint_c < self.max_setpoint_c:
            raise ValueError(
                "min_setpoint_c must be below max_setpoint_c "
                f"(got {self.min_setpoint_c}, {self.max_setpoint_c})"
            )
        return self


class TableSection(StrictModel):
    tilt_arcsec: Annotated[tuple[float, float], _parse_vector(2, "arcsec [east, north]")] = (20.0, -15.0)
    azimuth_deg: float = Field(default=37.0, ge=-360, le=360)
    rate_error_ppm: float = Field(default=5.0, ge=-10_000, le=10_000)
    max_rate_dps: float = Field(default=1000.0, gt=0)
    max_accel_dps2: float = Field(default=500.0, gt=0)
    fault_decel_dps2: float = Field(default=500.0, gt=0)

    @field_validator("tilt_arcsec")
    @classmethod
    def _small_tilt(cls, tilt_arcsec: tuple[float, float]) -> tuple[float, float]:
        if math.hypot(*tilt_arcsec) > 3600.0:
            raise ValueError(f"tilt must be below 3600 arcsec (got {list(tilt_arcsec)})")
        return tilt_arcsec


class StationSection(StrictModel):
    latitude_deg: float = Field(default=30.5, ge=-90, le=90)
    height_m: float = Field(default=50.0, ge=-500, le=9000)
    gravity_mps2: float | None = Field(default=None, gt=9.7, lt=9.9)


class UnitTruth(StrictModel):
    """One of several units on the fixture: its own IMU, gyro and accelerometer truth."""

    imu: ImuSection = ImuSection()
    gyro: GyroSection = GyroSection()
    accel: AccelSection = AccelSection()


# The fixture carries up to eight units (drivers/station.py MAX_UNITS).
MAX_UNITS = 8


class Truth(StrictModel):
    """The whole truth file."""

    imu: ImuSection = ImuSection()
    gyro: GyroSection = GyroSection()
    accel: AccelSection = AccelSection()
    thermal: ThermalSection = ThermalSection()
    table: TableSection = TableSection()
    station: StationSection = StationSection()
    # Several units on one fixture; then the top-level imu, gyro and accel are theirs, not given here.
    units: Annotated[list[UnitTruth], Field(min_length=1, max_length=MAX_UNITS)] | None = None

    @model_validator(mode="after")
    def _units_or_one_imu(self) -> Truth:
        if self.units is None:
            return self
        given = sorted({"imu", "gyro", "accel"} & self.model_fields_set)
        if given:
            raise ValueError(
                f"with units, each unit has its own imu, gyro and accel: leave out {', '.join(given)}"
            )
        serials = [unit.imu.serial for unit in self.units]
        for i, serial in enumerate(serials):
            if serial in serials[:i]:
                raise FieldValueError(
                    ("units", i, "imu", "serial"), f"{serial!r} is already a unit's: serials must differ"
                )
        return self

    def unit_truths(self) -> list[Truth]:
        """One plain truth per unit (the shared thermal, table and station with the unit's own sections);
        a truth without ``units`` is one unit."""
        if self.units is None:
            return [self]
        return [
            Truth(
                imu=u.imu,
                gyro=u.gyro,
                accel=u.accel,
                thermal=self.thermal,
                table=self.table,
                station=self.station,
            )
            for u in self.units
        ]

    def to_yaml(self) -> str:
        """The truth as YAML that :func:`load_truth` reads back into an equal model."""
        exclude = {"imu", "gyro", "accel"} if self.units is not None else None
        data = self.model_dump(exclude=exclude)
        return yaml.safe_dump(_plain(data), sort_keys=False, default_flow_style=None)


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def default_truth() -> Truth:
    """The built-in truth: a small low-precision FOG IMU in an ordinary lab."""
    return Truth()


# Where units sit on the fixture, from its centre (m, body axes): the default unit's place first, then
# the fixture's other seats, so that each unit of a family has a lever arm of its own.
FIXTURE_PLACES_M: tuple[tuple[float, float, float], ...] = (
    (0.02, -0.01, 0.0),
    (-0.06, 0.05, 0.0),
    (0.05, 0.06, 0.03),
    (-0.05, -0.06, 0.03),
    (0.07, -0.04, -0.03),
    (-0.07, 0.03, -0.03),
    (0.03, 0.07, 0.05),
    (-0.03, -0.07, -0.05),
)
# How far a family's unit strays from the truth it is drawn around: every error coefficient (not the
# noise) scaled by a factor drawn around 1 with this spread.
FAMILY_SPREAD = 0.3
_ERROR_KEYS = {
    "gyro": ("bias_dph", "scale_factor_ppm", "misalignment_urad", "asymmetry_ppm", "nonlinearity_ppm"),
    "accel": ("bias_ug", "scale_factor_ppm", "misalignment_urad"),
}


def truth_family(base: Truth, count: int, seed: int) -> list[Truth]:
    """``count`` unit truths: those ``base`` lists under ``units`` (exactly ``count`` of them), or else
    ``base`` itself first and ``count − 1`` seeded variations of it, each at its own place on the fixture
    with its own serial (``SIM-0002`` …)."""
    if not 1 <= count <= MAX_UNITS:
        raise ValueError(f"units: 1 to {MAX_UNITS} (got {count})")
    if base.units is not None:
        if len(base.units) != count:
            raise ValueError(f"the truth lists {len(base.units)} units, not {count}")
        return base.unit_truths()
    rng = np.random.default_rng([seed, count])
    family = [base]
    for k in range(1, count):
        data = base.model_dump()
        for section, keys in _ERROR_KEYS.items():
            for key in keys:
                for axis, value in data[section][key].items():
                    factor = 1.0 + FAMILY_SPREAD * float(rng.standard_normal())
                    data[section][key][axis] = (
                        value * factor if isinstance(value, float) else [c * factor for c in value]
                    )
        data["imu"]["serial"] = f"SIM-{k + 1:04d}"
        data["imu"]["lever_arm_m"] = FIXTURE_PLACES_M[k]
        family.append(Truth.model_validate(data))
    return family


def load_truth(path: str | Path) -> Truth:
    """Read a truth file; problems raise :class:`drivers.config.ConfigError` (file:line: field: message)."""
    return load_model(Truth, path)


def parse_truth(text: str, *, name: str = "<truth>") -> Truth:
    """Parse truth YAML text (reported as file ``name``)."""
    data, index = parse_yaml(text, name=name)
    return validate_data(Truth, data, name, index)
