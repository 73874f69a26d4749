"""``calibration.json``: its model, its text and its JSON Schema (fields in docs/calibration-json.md).

:class:`Calibration` is the one description of the file. The assembler
(:func:`procedures.model.calibration.assemble_calibration`) returns one, the engine and ``fogcal fit``
write it with :meth:`Calibration.dumps`, and everything that reads the file (``fogcal compensate``,
``fogcal export``, the end of a campaign) goes through :meth:`Calibration.load`, which turns a bad file
into a one-line :class:`~drivers.config.ConfigError`.

Fields are strict: a number is a JSON number (an integer is taken where a float belongs, a string
never), and every key is required, ``null`` where the value is undetermined. Key order is the order
of the fields below, which is the documented order of the file.

``python -m procedures.model.calibration_json [PATH]`` writes the JSON Schema published as
``docs/calibration.schema.json``.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Generic, Literal, TypeVar, get_args

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, RootModel

from drivers.config import ConfigError, PathKey, parse_yaml, validate_data
from procedures.model.tempmodel import Extrapolation, Method

CalibrationFormat = Literal["fogcal-calibration/1"]
CALIBRATION_FORMAT: str = get_args(CalibrationFormat)[0]
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", frozen=True)


class Vector(RootModel[Annotated[list[float | None], Field(min_length=3, max_length=3)]]):
    """[x, y, z]; null for an element that is not determined."""

    model_config = ConfigDict(strict=True, frozen=True)


class Matrix(RootModel[Annotated[list[Vector], Field(min_length=3, max_length=3)]]):
    """[i][j]: the response of axis i to input about axis j; zero diagonal."""

    model_config = ConfigDict(strict=True, frozen=True)


Element = TypeVar("Element", Vector, Matrix)
VectorPart = TypeVar("VectorPart", bound=BaseModel)
MatrixPart = TypeVar("MatrixPart", bound=BaseModel)


class GyroCoefficients(_Strict):
    bias_dph: Vector
    scale_factor_ppm: Vector
    misalignment_urad: Matrix
    asymmetry_ppm: Vector | None
    nonlinearity_ppm: Vector | None


class AccelCoefficients(_Strict):
    bias_ug: Vector
    scale_factor_ppm: Vector
    misalignment_urad: Matrix


class PointSigma(_Strict):
    """The fit's own 1σ (noise only), in the units of the values."""

    gyro: GyroCoefficients
    accel: AccelCoefficients
    lever_arm_m: Vector | None


class ExpandedUncertainty(_Strict):
    """U = 2·√(σ² + s²), s from the station's systematic budget."""

    gyro: GyroCoefficients
    accel: AccelCoefficients


class Check(_Strict):
    value: float | None
    limit: float | None
    passed: bool = Field(alias="pass")


class Quality(_Strict):
    checks: dict[str, Check]
    passed: bool = Field(alias="pass")


NoiseSource = Literal["measured", "prior", "prior_unverified", "measured_prior_rejected", "unmeasured"]


class GyroPointNoise(_Strict):
    """The noise the fit used for the gyros (docs/fitter.md, §2)."""

    arw_deg_rthr: Vector
    bias_instability_dph: Vector
    bias_instability_dph_measured: Vector
    bias_instability_dph_upper: Vector
    bias_instability_dph_prior: float | None
    source: NoiseSource
    axes_pooled: bool


class AccelPointNoise(_Strict):
    """The noise the fit used for the accelerometers."""

    vrw_mps_rthr: Vector
    bias_instability_ug: Vector
    bias_instability_ug_measured: Vector
    bias_instability_ug_upper: Vector
    bias_instability_ug_prior: float | None
    source: NoiseSource
    axes_pooled: bool


class PointNoise(_Strict):
    gyro: GyroPointNoise
    accel: AccelPointNoise


class ThermalRateJson(_Strict):
    """The windows' IMU temperature rates and the gyro thermal-rate coefficient (docs/fitter.md)."""

    window_rates_c_per_min: dict[str, float]
    coefficient_dph_per_cpm: Vector
    sigma_dph_per_cpm: Vector
    applied_dph_per_cpm: Vector
    applied_sigma_dph_per_cpm: Vector
    blocks: int
    prior_dph_per_cpm: float


class Point(_Strict):
    """One temperature point."""

    index: int
    setpoint_c: float
    imu_temperature_c: float
    validation: bool
    gyro: GyroCoefficients
    accel: AccelCoefficients
    lever_arm_m: Vector | None
    sigma: PointSigma
    expanded_uncertainty_k2: ExpandedUncertainty
    unobservable: list[str]
    # Null in a point fitted before the fitter measured its noise.
    noise: PointNoise | None
    quality: Quality
    # Absent in files written before the thermal-rate estimator.
    thermal_rate: ThermalRateJson | None = None


class PerMethod(_Strict, Generic[Element]):
    pli: Element | None
    poly1: Element | None
    poly2: Element | None
    poly3: Element | None
    constant: Element | None


class Polynomials(_Strict, Generic[Element]):
    """Coefficients in x = (T − centre)/scale, constant term first; null for a degree the nodes do not
    allow."""

    poly1: Annotated[list[Element], Field(min_length=2, max_length=2)] | None
    poly2: Annotated[list[Element], Field(min_length=3, max_length=3)] | None
    poly3: Annotated[list[Element], Field(min_length=4, max_length=4)] | None


class FamilyModelJson(_Strict, Generic[Element]):
    """The temperature model of one family: the method compensation uses, and every method's data."""

    method: Method
    nodes_c: Annotated[list[float], Field(min_length=1)]
    values: list[Element]
    temperature_centre_c: float
    temperature_scale_c: float
    polynomials: Polynomials[Element]
    constant: Element
    loo_rms: PerMethod[Element]


class ModelledFamilies(_Strict, Generic[VectorPart, MatrixPart]):
    """One entry per family of procedures.coefficients.MODELLED_FAMILIES."""

    gyro_bias_dph: VectorPart = Field(alias="gyro.bias_dph")
    gyro_scale_factor_ppm: VectorPart = Field(alias="gyro.scale_factor_ppm")
    gyro_misalignment_urad: MatrixPart = Field(alias="gyro.misalignment_urad")
    gyro_asymmetry_ppm: VectorPart = Field(alias="gyro.asymmetry_ppm")
    gyro_nonlinearity_ppm: VectorPart = Field(alias="gyro.nonlinearity_ppm")
    accel_bias_ug: VectorPart = Field(alias="accel.bias_ug")
    accel_scale_factor_ppm: VectorPart = Field(alias="accel.scale_factor_ppm")
    accel_misalignment_urad: MatrixPart = Field(alias="accel.misalignment_urad")


NoValidationPoint = Annotated[dict[str, Any], Field(max_length=0)]


class TemperatureModelQuality(_Strict):
    validation_points: list[int]
    # Per family and method, RMS over the validation points of (model − measured); {} without any.
    validation_error: ModelledFamilies[PerMethod[Vector], PerMethod[Matrix]] | NoValidationPoint
    checks: dict[str, Check]
    passed: bool = Field(alias="pass")


class TemperatureModelJson(_Strict):
    extrapolation: Extrapolation
    quality: TemperatureModelQuality
    families: ModelledFamilies[FamilyModelJson[Vector], FamilyModelJson[Matrix]]


class Noise(_Strict):
    """Allan read-offs of the procedure's long static record."""

    record_s: float
    rate_hz: float
    gyro_arw_deg_rthr: Vector
    gyro_bias_instability_dph: Vector
    gyro_bias_instability_tau_s: Vector
    # null where the record shows no slope +½ region.
    gyro_rate_random_walk_dph_rthr: Vector
    accel_vrw_mps_rthr: Vector
    accel_bias_instability_ug: Vector
    accel_bias_instability_tau_s: Vector


class ImuIdentity(_Strict):
    model: str
    serial: str


class StationLocation(_Strict):
    latitude_deg: float
    height_m: float
    gravity_mps2: float


class ProcedureIdentity(_Strict):
    name: str
    sha256: str


class CampaignSpan(_Strict):
    """ns since the Unix epoch on the campaign clock."""

    start_ns: int
    end_ns: int


class Calibration(_Strict):
    """The result of a fogcal calibration campaign (docs/calibration-json.md)."""

    format: CalibrationFormat
    software_version: str
    imu: ImuIdentity
    station: StationLocation
    procedure: ProcedureIdentity
    campaign: CampaignSpan
    points: list[Point]
    temperature_model: TemperatureModelJson
    noise: Noise | None

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read and validate a calibration.json; any problem is a one-line :class:`ConfigError`."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(path, None, "", "file not found") from None
        except UnicodeDecodeError:
            raise ConfigError(path, None, "", "not UTF-8 text") from None
        except OSError as exc:
            raise ConfigError(path, None, "", f"cannot read ({exc.strerror})") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(path, exc.lineno, "", f"not valid JSON: {exc.msg}") from None
        try:
            return validate_data(cls, data, path)
        except ConfigError:
            # Naming the line costs a second parse: only for a file that is wrong.
            validate_data(cls, data, path, _key_lines(text, str(path)))
            raise

    def dumps(self) -> str:
        """The file's text (:func:`dumps_calibration`)."""
        return dumps_calibration(self.model_dump(by_alias=True))

    def quality_failures(self) -> list[str]:
        """Names of every failed quality check or acceptance limit."""
        failures = [
            f"point {point.index}: {name}"
            for point in self.points
            for name, check in point.quality.checks.items()
            if not check.passed
        ]
        if not self.temperature_model.quality.passed:
            failures.append("temperature model: validation error above its limit")
        return failures


def _key_lines(text: str, name: str) -> dict[PathKey, int]:
    """Line of every key and item of a JSON text (JSON is YAML's flow style); empty if YAML cannot
    read it, and the error then names the field without its line."""
    try:
        return parse_yaml(text, name=name)[1]
    except ConfigError:
        return {}


def json_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of calibration.json, as published in docs/."""
    return {"$schema": JSON_SCHEMA_DIALECT, **Calibration.model_json_schema(by_alias=True)}


def json_schema_text() -> str:
    return json.dumps(json_schema(), indent=2, ensure_ascii=False) + "\n"


# -- the text --------------------------------------------------------------------------------------


def _scalar(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool | np.bool_):
        return "true" if value else "false"
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        number = float(value)
        # repr is the shortest text that reads back to the same double.
        return repr(number) if math.isfinite(number) else "null"
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    raise TypeError(f"calibration.json cannot hold a {type(value).__name__}: {value!r}")


def _is_scalar(value: Any) -> bool:
    return not isinstance(value, Mapping | list | tuple | np.ndarray)


def _write(value: Any, indent: str, out: list[str]) -> None:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, Mapping):
        if not value:
            out.append("{}")
            return
        inner = indent + "  "
        out.append("{\n")
        for k, (key, item) in enumerate(value.items()):
            if not isinstance(key, str):
                raise TypeError(f"calibration.json keys must be strings, got {key!r}")
            out.append(f"{inner}{json.dumps(key, ensure_ascii=False)}: ")
            _write(item, inner, out)
            out.append(",\n" if k < len(value) - 1 else "\n")
        out.append(indent + "}")
    elif isinstance(value, list | tuple):
        flat = all(_is_scalar(v) for v in value)
        matrix = all(isinstance(v, list | tuple) and all(_is_scalar(x) for x in v) for v in value)
        if flat or (matrix and len(value) <= 3):
            out.append(
                json.dumps(_plain(value), allow_nan=False, ensure_ascii=False, separators=(", ", ": "))
            )
            return
        inner = indent + "  "
        out.append("[\n")
        for k, item in enumerate(value):
            out.append(inner)
            _write(item, inner, out)
            out.append(",\n" if k < len(value) - 1 else "\n")
        out.append(indent + "]")
    else:
        out.append(_scalar(value))


def _plain(value: Any) -> Any:
    """Scalars and nested lists as Python values json writes exactly (non-finite floats -> None)."""
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return json.loads(_scalar(value))


def dumps_calibration(obj: Any) -> str:
    """Strict JSON (NaN/Infinity -> null), floats that read back exactly, keys in the object's order,
    short vectors and 3×3 matrices on one line, newline at the end; deterministic. Also writes the
    other JSON files of fogcal's results (the compensation export, the truth at the points)."""
    out: list[str] = []
    _write(obj, "", out)
    out.append("\n")
    return "".join(out)


def main(argv: list[str] | None = None) -> int:
    """Write the JSON Schema to the path given (docs/calibration.schema.json), or to stdout."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) > 1:
        print("usage: python -m procedures.model.calibration_json [PATH]", file=sys.stderr)
        return 2
    if args:
        Path(args[0]).write_text(json_schema_text(), encoding="utf-8", newline="\n")
    else:
        sys.stdout.write(json_schema_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
