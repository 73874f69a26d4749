"""What the procedure and station files say about the calibration: model choice, limits, budget.

One place that turns the validated files into the calibration assembler's options, used by the engine
at the end of a campaign and by ``fogcal fit`` when it refits a directory (which applies the directory's
procedure and station when they exist, and the defaults otherwise).
"""

from __future__ import annotations

from typing import Any

from drivers.station import Station, Uncertainty
from procedures.coefficients import POINT_FAMILIES
from procedures.estimate.fit import FitOptions
from procedures.estimate.windows import WindowSettings
from procedures.measure.schema import Procedure
from procedures.model.tempmodel import TemperatureModelOptions


def temperature_model_options(procedure: Procedure | None) -> TemperatureModelOptions:
    if procedure is None:
        return TemperatureModelOptions()
    tm = procedure.temperature_model
    return TemperatureModelOptions(
        extrapolation=tm.extrapolation,
        default_method=tm.method,
        methods={str(family): str(method) for family, method in tm.families.items()},
        misalignment=tm.misalignment,
    )


def acceptance_limits(procedure: Procedure | None) -> dict[str, dict[str, float]]:
    """``{family: {"max_abs": …, "max_validation_error": …}}`` from the procedure's acceptance section."""
    if procedure is None:
        return {}
    acceptance = procedure.acceptance
    limits: dict[str, dict[str, float]] = {}
    for family in POINT_FAMILIES:
        limit = acceptance.limit_for(family)
        if limit is not None:
            limits.setdefault(family, {})["max_abs"] = limit.max_abs
    for family, value in acceptance.validation_error.items():
        limits.setdefault(family, {})["max_validation_error"] = value
    return limits


def systematic_budget(station: Station | None) -> Uncertainty:
    return Uncertainty() if station is None else station.uncertainty


def fit_options(procedure: Procedure | None) -> FitOptions:
    if procedure is None:
        return FitOptions()
    f = procedure.fit
    return FitOptions(
        gyro_bias_instability_dph=f.gyro_bias_instability_dph,
        accel_bias_instability_ug=f.accel_bias_instability_ug,
        windows=WindowSettings(
            method=f.segment_mean,
            settle_revolutions=procedure.settle.revolutions,
            settle_min_s=procedure.settle.min_s,
            static_settle_s=procedure.static_hold.settle_s,
        ),
    )


def assembler_kwargs(procedure: Procedure | None, station: Station | None) -> dict[str, Any]:
    return {
        "temperature_model": temperature_model_options(procedure),
        "acceptance": acceptance_limits(procedure),
        "systematic": systematic_budget(station),
    }
