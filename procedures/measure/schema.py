"""The procedure file: what a campaign measures and how (docs/procedure.md), and its checks.

:func:`load_procedure` validates the file on its own and raises :class:`~drivers.config.ConfigError`
naming the procedure file, line and field; ``procedures.measure.limits`` then checks it against a
station's hardware.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, PrivateAttr, field_validator, model_validator

from drivers.config import (
    ConfigError,
    FieldValueError,
    PathKey,
    StrictModel,
    format_field,
    line_of,
    read_yaml,
    validate_data,
)
from procedures.coefficients import MODELLED_FAMILIES, POINT_FAMILIES, PointFamily

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]
Pose = Literal["+X", "+Y", "+Z", "-X", "-Y", "-Z"]

TemperatureMethod = Literal["pli", "poly1", "poly2", "poly3", "auto"]

BUILTIN_PROCEDURES = ("full_temperature_tripartite", "six_position", "quick", "production")
# The built-in procedures stay at procedures/<name>.yaml, where users and scripts find them.
_PROCEDURE_DIR = Path(__file__).resolve().parents[1]


def builtin_procedure_path(name: str) -> Path:
    """Path of a procedure shipped with fogcal (``BUILTIN_PROCEDURES``)."""
    if name not in BUILTIN_PROCEDURES:
        raise ConfigError(
            name, None, "", f"unknown built-in procedure; built in: {', '.join(BUILTIN_PROCEDURES)}"
        )
    return _PROCEDURE_DIR / f"{name}.yaml"


def _require_distinct(values: Sequence[float], what: str) -> None:
    for i, value in enumerate(values):
        if value in values[:i]:
            raise FieldValueError((i,), f"{what} must be distinct ({value:g} is listed twice)")


SoakMode = Literal["fixed", "adaptive"]


class Soak(StrictModel):
    """A temperature point is soaked when all hold: air near set point, IMU slope small, time floor.

    ``adaptive``: the IMU temperature's predicted approach instead of the slope and the floor
    (``orchestrator/soak.py``, docs/procedure.md), after at least ``adaptive_min_min``.
    """

    mode: SoakMode = "fixed"
    air_tolerance_c: PositiveFloat = 0.5
    slope_c_per_min: PositiveFloat = 0.02
    window_min: PositiveFloat = 10.0
    min_after_setpoint_min: NonNegativeFloat = 60.0
    adaptive_min_min: NonNegativeFloat = 5.0
    bias_fraction: Annotated[float, Field(gt=0, le=1)] = 0.5
    timeout_h: PositiveFloat = 4.0


class Restabilise(StrictModel):
    """After a flip (the chamber was opened): the slope criterion again, for at least ``min_min``."""

    mode: SoakMode = "fixed"
    slope_c_per_min: PositiveFloat = 0.02
    window_min: PositiveFloat = 10.0
    min_min: NonNegativeFloat = 15.0
    adaptive_min_min: NonNegativeFloat = 2.0
    bias_fraction: Annotated[float, Field(gt=0, le=1)] = 0.5
    timeout_h: PositiveFloat = 2.0


class Settle(StrictModel):
    """Settling after the table reports at-rate: max(``revolutions`` turns, ``min_s``)."""

    revolutions: NonNegativeFloat = 1.0
    min_s: NonNegativeFloat = 5.0


class StaticHold(StrictModel):
    azimuths_deg: Annotated[list[Annotated[float, Field(ge=0, lt=360)]], Field(min_length=1)] = Field(
        default_factory=lambda: [0.0, 90.0, 180.0, 270.0]
    )
    duration_s: PositiveFloat = 60.0
    settle_s: NonNegativeFloat = 5.0

    @field_validator("azimuths_deg")
    @classmethod
    def _distinct(cls, value: list[float]) -> list[float]:
        _require_distinct(value, "azimuths")
        return value


class TemperatureModel(StrictModel):
    method: TemperatureMethod = "pli"
    families: dict[PointFamily, TemperatureMethod] = Field(default_factory=dict)
    extrapolation: Literal["clamp", "linear"] = "clamp"
    # constant: one misalignment (the mean over the points) for all temperatures; model: per method.
    misalignment: Literal["constant", "model"] = "model"

    def method_for(self, family: str) -> str:
        """The method used for ``family`` (its override, else the default)."""
        return self.families.get(family, self.method)  # type: ignore[call-overload]


class CoefficientLimit(StrictModel):
    """Every element of the family at every point must satisfy |value| <= ``max_abs``."""

    max_abs: PositiveFloat


class Acceptance(StrictModel):
    """Optional limits; a failed one makes the campaign end with exit code 4."""

    gyro_bias_dph: CoefficientLimit | None = Field(None, alias="gyro.bias_dph")
    gyro_scale_factor_ppm: CoefficientLimit | None = Field(None, alias="gyro.scale_factor_ppm")
    gyro_misalignment_urad: CoefficientLimit | None = Field(None, alias="gyro.misalignment_urad")
    gyro_asymmetry_ppm: CoefficientLimit | None = Field(None, alias="gyro.asymmetry_ppm")
    gyro_nonlinearity_ppm: CoefficientLimit | None = Field(None, alias="gyro.nonlinearity_ppm")
    accel_bias_ug: CoefficientLimit | None = Field(None, alias="accel.bias_ug")
    accel_scale_factor_ppm: CoefficientLimit | None = Field(None, alias="accel.scale_factor_ppm")
    accel_misalignment_urad: CoefficientLimit | None = Field(None, alias="accel.misalignment_urad")
    # Largest allowed |model − measured| at the validation points, per family, in its unit.
    validation_error: dict[PointFamily, PositiveFloat] = Field(default_factory=dict)

    def limit_for(self, family: str) -> CoefficientLimit | None:
        """The coefficient limit of ``family`` (``gyro.bias_dph`` style), if any."""
        if family not in POINT_FAMILIES:
            raise KeyError(family)
        value = getattr(self, family.replace(".", "_"))
        return value if isinstance(value, CoefficientLimit) else None


class Fit(StrictModel):
    """Point-fitter settings."""

    # Optional priors on the bias instability (docs/fitter.md, §2): left out, each point's data give it;
    # set, it is used where the point's data agree with it and reported where they do not.
    gyro_bias_instability_dph: NonNegativeFloat | None = None
    accel_bias_instability_ug: NonNegativeFloat | None = None
    # harmonic: y = c0 + c1·cosθ + c2·sinθ over integer revolutions; angle_weighted: mean weighted by dθ.
    segment_mean: Literal["harmonic", "angle_weighted"] = "harmonic"


class NoiseRecord(StrictModel):
    """A long static record (Allan deviation) at one point, in one pose, table at rest at azimuth 0."""

    point: Annotated[int, Field(ge=0)] | None = None
    temperature_c: float | None = None
    pose: Pose = "+Z"
    duration_min: PositiveFloat = 120.0

    @model_validator(mode="after")
    def _one_point(self) -> NoiseRecord:
        if (self.point is None) == (self.temperature_c is None):
            raise FieldValueError(("point",), "give exactly one of point (index) or temperature_c")
        return self


def _default_rate_poses() -> list[Pose]:
    return ["+X", "+Y", "+Z"]


def _default_position_poses() -> list[Pose]:
    return ["-Z"]


class Procedure(StrictModel):
    """A validated procedure file."""

    name: Annotated[str, Field(min_length=1)]
    description: str = ""
    imu_warmup_min: NonNegativeFloat = 30.0
    temperatures_c: Annotated[list[float], Field(min_length=1)] = Field(
        default_factory=lambda: [-10.0, 5.0, 20.0, 30.0, 40.0]
    )
    validation_points_c: list[float] = Field(default_factory=list)
    repeat_point_c: float | None = None
    ramp_c_per_min: PositiveFloat = 1.0
    ramp_step_s: Annotated[float, Field(gt=0, le=600)] = 60.0
    soak: Soak = Soak()
    restabilise: Restabilise = Restabilise()
    rate_poses: Annotated[list[Pose], Field(min_length=3)] = Field(default_factory=_default_rate_poses)
    position_poses: list[Pose] = Field(default_factory=_default_position_poses)
    static_in_rate_poses: bool = True
    rates_dps: Annotated[list[PositiveFloat], Field(min_length=1)] = Field(
        default_factory=lambda: [10.0, 50.0, 100.0]
    )
    accel_dps2: PositiveFloat = 20.0
    abba: bool = True
    settle: Settle = Settle()
    revolutions: Annotated[int, Field(ge=1)] = 2
    static_hold: StaticHold = StaticHold()
    max_loss_fraction: Annotated[float, Field(ge=0, lt=1)] = 0.001
    max_attempts: Annotated[int, Field(ge=1, le=100)] = 3
    temperature_model: TemperatureModel = TemperatureModel()
    acceptance: Acceptance = Field(default_factory=lambda: Acceptance.model_validate({}))
    fit: Fit = Fit()
    noise_record: NoiseRecord | None = None

    _file: str = PrivateAttr(default="<procedure>")
    _index: dict[PathKey, int] = PrivateAttr(default_factory=dict)

    @field_validator("temperatures_c", "validation_points_c", "rates_dps")
    @classmethod
    def _distinct(cls, value: list[float]) -> list[float]:
        _require_distinct(value, "values")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> Procedure:
        poses = [*self.rate_poses, *self.position_poses]
        for i, pose in enumerate(poses):
            if pose in poses[:i]:
                where = (
                    ("rate_poses", i)
                    if i < len(self.rate_poses)
                    else ("position_poses", i - len(self.rate_poses))
                )
                raise FieldValueError(where, f"pose {pose} is listed twice (rate_poses and position_poses)")
        axes = {pose[1] for pose in self.rate_poses}
        if axes != {"X", "Y", "Z"}:
            missing = ", ".join(sorted({"X", "Y", "Z"} - axes))
            raise FieldValueError(
                ("rate_poses",), f"must put each of X, Y, Z on the table axis (missing {missing})"
            )
        for i, temp_c in enumerate(self.validation_points_c):
            if temp_c in self.temperatures_c:
                raise FieldValueError(
                    ("validation_points_c", i),
                    f"{temp_c:g} is a model temperature; a validation point must not be",
                )
        if self.repeat_point_c is not None and self.repeat_point_c not in self.temperatures_c:
            raise FieldValueError(
                ("repeat_point_c",), "must be one of temperatures_c (it repeats that point)"
            )
        if self.noise_record is not None:
            self._check_noise_record(self.noise_record, poses)
        self._check_polynomial_degrees()
        return self

    def _check_polynomial_degrees(self) -> None:
        # A degree-N polynomial's leave-one-out error needs N + 2 nodes, one per model temperature: the
        # temperature model would refuse it at the campaign's last step, hours after this load.
        model = self.temperature_model
        in_use: list[tuple[PathKey, str]] = [
            (("temperature_model", "families", family), method) for family, method in model.families.items()
        ]
        if any(family not in model.families for family in MODELLED_FAMILIES):
            in_use.insert(0, (("temperature_model", "method"), model.method))
        nodes = len(self.temperatures_c)
        for where, method in in_use:
            if method.startswith("poly") and nodes < int(method.removeprefix("poly")) + 2:
                needed = int(method.removeprefix("poly")) + 2
                raise FieldValueError(
                    where,
                    f"{method} needs at least {needed} temperatures_c for its leave-one-out check "
                    f"(the procedure has {nodes})",
                )

    def _check_noise_record(self, noise: NoiseRecord, poses: Sequence[str]) -> None:
        count = self.point_count
        if noise.point is not None and noise.point >= count:
            raise FieldValueError(
                ("noise_record", "point"), f"must be < {count}, the number of points (got {noise.point})"
            )
        if noise.temperature_c is not None and noise.temperature_c not in self.temperatures_c:
            raise FieldValueError(("noise_record", "temperature_c"), "must be one of temperatures_c")
        if noise.pose not in poses:
            raise FieldValueError(
                ("noise_record", "pose"), f"must be one of the procedure's poses ({', '.join(poses)})"
            )

    @property
    def point_count(self) -> int:
        """Temperature points measured: the model temperatures, the validation points, the repeat."""
        return len(self.temperatures_c) + len(self.validation_points_c) + (self.repeat_point_c is not None)

    @property
    def poses(self) -> list[str]:
        """Every pose of a point, in the order of the first point."""
        return [*self.rate_poses, *self.position_poses]

    @property
    def source_file(self) -> str:
        return self._file

    def line_of(self, field: Sequence[str | int]) -> int | None:
        """Line of ``field`` (or of its nearest parent section) in the file; None if it took its default."""
        parts = tuple(field)
        while parts:
            if parts in self._index:
                return line_of(self._index, parts)
            parts = parts[:-1]
        return None

    def error(self, field: Sequence[str | int], message: str) -> ConfigError:
        """A :class:`ConfigError` about ``field`` of this procedure's file."""
        line = self.line_of(field)
        if line is None:
            message = f"(the default) {message}"
        return ConfigError(self._file, line, format_field(field), message)


def procedure_from_data(data: Any, file: str | Path, index: Mapping[PathKey, int] | None = None) -> Procedure:
    """Validate parsed procedure data (e.g. from a campaign directory's copy)."""
    procedure = validate_data(Procedure, data, file, index)
    procedure._file = str(file)
    procedure._index = dict(index or {})
    return procedure


def load_procedure(path: str | Path) -> Procedure:
    """Read and validate a procedure file; any problem is a one-line :class:`ConfigError`."""
    data, index = read_yaml(path)
    return procedure_from_data(data, path, index)
