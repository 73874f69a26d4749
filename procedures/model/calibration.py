"""Assembling ``calibration.json`` (contract: docs/calibration-json.md; its model, text and schema in
``procedures.model.calibration_json``).

The points come from the point fitter in the shape of the calibration.json point object; this module
adds each point's expanded uncertainty (k = 2) from its σ and the station's systematic budget, judges
the procedure's acceptance limits, builds the temperature model from the non-validation points and
reports its error at the validation points. Nothing here reads the wall clock, so equal inputs give a
byte-identical file.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from drivers.station import Uncertainty
from procedures.coefficients import POINT_FAMILIES, SENSOR_KEYS
from procedures.estimate.segment import StationInfo
from procedures.model.calibration_json import CALIBRATION_FORMAT, Calibration
from procedures.model.tempmodel import (
    FAMILY_SHAPES,
    METHODS,
    TemperatureModel,
    TemperatureModelOptions,
    to_json_array,
)


def systematic_sigma(budget: Uncertainty, family: str) -> float:
    """The station's systematic 1σ added to every (off-diagonal) element of ``family``.

    The fixture's face orthogonality goes on every misalignment element, the table's rate accuracy and
    the time base on every gyro scale factor, the local gravity value on every accelerometer scale
    factor. Asymmetry, nonlinearity and the lever arm carry no systematic term: rate-scale errors are
    common to both directions and all rates.
    """
    return {
        "gyro.bias_dph": budget.gyro_bias_dph,
        "gyro.scale_factor_ppm": math.hypot(budget.gyro_scale_factor_ppm, budget.time_base_ppm),
        "gyro.misalignment_urad": budget.misalignment_urad,
        "accel.bias_ug": budget.accel_bias_ug,
        "accel.scale_factor_ppm": budget.accel_scale_factor_ppm,
        "accel.misalignment_urad": budget.misalignment_urad,
    }.get(family, 0.0)


@dataclass(frozen=True)
class AcceptanceLimit:
    """Limits on one coefficient family, each on every (off-diagonal) element; ``None`` = not judged.

    ``max_abs``: |coefficient| at each point; ``max_expanded_k2``: its expanded uncertainty;
    ``max_validation_error``: the model's RMS error at the validation points.
    """

    max_abs: float | None = None
    max_expanded_k2: float | None = None
    max_validation_error: float | None = None

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if value is not None and not (
                isinstance(value, int | float) and math.isfinite(value) and value > 0
            ):
                raise ValueError(f"acceptance.{item.name}: must be a number > 0 or absent (got {value!r})")


def acceptance_from_mapping(obj: Mapping[str, Any] | None) -> dict[str, AcceptanceLimit]:
    """``{"gyro.bias_dph": {"max_abs": 50, ...}, ...}`` (as a procedure file writes it) to limits."""
    limits: dict[str, AcceptanceLimit] = {}
    for family, limit in (obj or {}).items():
        if family not in POINT_FAMILIES:
            raise ValueError(
                f"acceptance: unknown coefficient {family!r}; allowed: {', '.join(POINT_FAMILIES)}"
            )
        if isinstance(limit, AcceptanceLimit):
            limits[family] = limit
            continue
        unknown = set(limit) - {f.name for f in fields(AcceptanceLimit)}
        if unknown:
            raise ValueError(
                f"acceptance.{family}: unknown limit {sorted(unknown)[0]!r}; "
                "allowed: max_abs, max_expanded_k2, max_validation_error"
            )
        limits[family] = AcceptanceLimit(**limit)
    return limits


def _family_array(container: Mapping[str, Any] | None, family: str) -> np.ndarray | None:
    """A point's (or its σ's) coefficient as floats, NaN for null elements; ``None`` if absent."""
    sensor, key = family.split(".")
    value = ((container or {}).get(sensor) or {}).get(key)
    if value is None:
        return None

    def convert(item: Any) -> Any:
        return (
            [convert(x) for x in item]
            if isinstance(item, list | tuple)
            else (math.nan if item is None else float(item))
        )

    return np.asarray(convert(value), dtype=np.float64)


def _judged_elements(family: str, array: np.ndarray) -> np.ndarray:
    """The elements a limit applies to: all of a vector, the off-diagonal of a misalignment matrix."""
    if array.ndim == 2:
        return array[~np.eye(3, dtype=bool)]
    return array.ravel()


def _max_abs(values: np.ndarray | None, family: str) -> float | None:
    if values is None:
        return None
    elements = _judged_elements(family, values)
    finite = elements[np.isfinite(elements)]
    return float(np.max(np.abs(finite))) if finite.size else None


def _check(value: float | None, limit: float) -> dict[str, Any]:
    return {"value": value, "limit": limit, "pass": value is not None and value <= limit}


def expanded_uncertainty_k2(point: Mapping[str, Any], budget: Uncertainty) -> dict[str, Any]:
    """U = 2·√(σ² + systematic²) per coefficient; null where σ is null; zero on E/M's diagonal."""
    result: dict[str, Any] = {}
    for sensor, keys in SENSOR_KEYS.items():
        per_key: dict[str, Any] = {}
        for key in keys:
            family = f"{sensor}.{key}"
            sigma = _family_array(point.get("sigma"), family)
            if sigma is None:
                per_key[key] = None
                continue
            systematic = np.full(sigma.shape, systematic_sigma(budget, family))
            if sigma.ndim == 2:
                np.fill_diagonal(systematic, 0.0)
            per_key[key] = to_json_array(2.0 * np.sqrt(sigma**2 + systematic**2))
        result[sensor] = per_key
    return result


def _require(point: Mapping[str, Any], where: str, *names: str) -> None:
    for name in names:
        if name not in point:
            raise ValueError(f"{where}: missing field {name!r}")


def _point(
    point: Mapping[str, Any], where: str, budget: Uncertainty, limits: Mapping[str, AcceptanceLimit]
) -> dict[str, Any]:
    _require(point, where, "index", "setpoint_c", "imu_temperature_c", "gyro", "accel", "sigma")
    temperature = float(point["imu_temperature_c"])
    if not math.isfinite(temperature):
        raise ValueError(f"{where}.imu_temperature_c: must be a finite number (got {temperature!r})")
    result = dict(point)
    result["index"] = int(point["index"])
    result["setpoint_c"] = float(point["setpoint_c"])
    result["imu_temperature_c"] = temperature
    result["validation"] = bool(point.get("validation", False))
    result["expanded_uncertainty_k2"] = expanded_uncertainty_k2(point, budget)
    result["unobservable"] = list(point.get("unobservable") or [])
    result["noise"] = point.get("noise")
    quality = dict(point.get("quality") or {})
    checks = dict(quality.get("checks") or {})
    for family, limit in limits.items():
        if limit.max_abs is not None:
            checks[f"acceptance.{family}"] = _check(
                _max_abs(_family_array(point, family), family), limit.max_abs
            )
        if limit.max_expanded_k2 is not None:
            expanded = _family_array(result["expanded_uncertainty_k2"], family)
            checks[f"acceptance.{family}.expanded_k2"] = _check(
                _max_abs(expanded, family), limit.max_expanded_k2
            )
    result["quality"] = {
        "checks": checks,
        "pass": bool(quality.get("pass", True)) and all(bool(c.get("pass")) for c in checks.values()),
    }
    return result


def _model_quality(
    model: TemperatureModel,
    validation_points: Sequence[Mapping[str, Any]],
    limits: Mapping[str, AcceptanceLimit],
) -> dict[str, Any]:
    errors = model.validation_error(validation_points)
    validation_error = {
        family: {
            method: None
            if (e := per_method.get(method)) is None
            else to_json_array(e.reshape(FAMILY_SHAPES[family]))
            for method in METHODS
        }
        for family, per_method in errors.items()
    }
    checks: dict[str, Any] = {}
    for family, limit in limits.items():
        if limit.max_validation_error is None:
            continue
        selected = errors.get(family, {}).get(model.families[family].method)
        value = None if selected is None else _max_abs(selected.reshape(FAMILY_SHAPES[family]), family)
        checks[f"acceptance.{family}.validation_error"] = _check(value, limit.max_validation_error)
    return {
        "validation_points": [int(p["index"]) for p in validation_points],
        "validation_error": validation_error,
        "checks": checks,
        "pass": all(c["pass"] for c in checks.values()),
    }


def _station_json(station: StationInfo | Mapping[str, Any]) -> dict[str, float]:
    if isinstance(station, StationInfo):
        return {
            "latitude_deg": float(station.latitude_deg),
            "height_m": float(station.height_m),
            "gravity_mps2": float(station.gravity_mps2),
        }
    _require(station, "station", "latitude_deg", "height_m", "gravity_mps2")
    return {k: float(station[k]) for k in ("latitude_deg", "height_m", "gravity_mps2")}


def assemble_calibration(
    points: Sequence[Mapping[str, Any]],
    *,
    imu: Mapping[str, Any],
    station: StationInfo | Mapping[str, Any],
    procedure: Mapping[str, Any],
    campaign: Mapping[str, Any],
    software_version: str,
    temperature_model: TemperatureModelOptions | None = None,
    acceptance: Mapping[str, AcceptanceLimit | Mapping[str, Any]] | None = None,
    systematic: Uncertainty | None = None,
    noise: Mapping[str, Any] | None = None,
) -> Calibration:
    """The calibration.json object (docs/calibration-json.md) from the fitter's point objects."""
    budget = systematic or Uncertainty()
    limits = acceptance_from_mapping(acceptance)
    assembled = [_point(p, f"points[{k}]", budget, limits) for k, p in enumerate(points)]
    assembled.sort(key=lambda p: p["index"])
    indices = [p["index"] for p in assembled]
    duplicates = sorted({i for i in indices if indices.count(i) > 1})
    if duplicates:
        raise ValueError(f"points: index {duplicates[0]} appears more than once")
    model = TemperatureModel.fit(assembled, temperature_model)
    _require(campaign, "campaign", "start_ns", "end_ns")
    _require(imu, "imu", "model", "serial")
    _require(procedure, "procedure", "name", "sha256")
    return Calibration.model_validate(
        {
            "format": CALIBRATION_FORMAT,
            "software_version": str(software_version),
            "imu": {"model": str(imu["model"]), "serial": str(imu["serial"])},
            "station": _station_json(station),
            "procedure": {"name": str(procedure["name"]), "sha256": str(procedure["sha256"])},
            "campaign": {"start_ns": int(campaign["start_ns"]), "end_ns": int(campaign["end_ns"])},
            "points": assembled,
            "temperature_model": {
                "extrapolation": model.extrapolation,
                "quality": _model_quality(model, [p for p in assembled if p["validation"]], limits),
                "families": model.families_json(),
            },
            "noise": None if noise is None else dict(noise),
        }
    )
