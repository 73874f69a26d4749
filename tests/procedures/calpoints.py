"""Synthetic calibration.json points for the temperature-model, compensation, export and assembly tests."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from procedures.coefficients import MODELLED_FAMILIES
from procedures.model.tempmodel import FAMILY_SHAPES

Truth = Callable[[str, float], np.ndarray]


def truth_coefficients(family: str) -> np.ndarray:
    """The per-element cubic of ``smooth_truth``: coefficients in (T − 20 °C), constant first."""
    shape = FAMILY_SHAPES[family]
    rng = np.random.default_rng(MODELLED_FAMILIES.index(family))
    scale = {
        "bias_dph": 3.0,
        "scale_factor_ppm": 300.0,
        "misalignment_urad": 400.0,
        "asymmetry_ppm": 100.0,
        "nonlinearity_ppm": 200.0,
        "bias_ug": 200.0,
    }
    size = scale[family.split(".")[1]]
    return np.array([rng.normal(0.0, size * f, shape) for f in (1.0, 0.02, 4e-4, 1e-5)])


def smooth_truth(family: str, temp_c: float) -> np.ndarray:
    """A smooth, non-trivial truth per family: cubic in (T - 20) with per-element coefficients."""
    c0, c1, c2, c3 = truth_coefficients(family)
    x = temp_c - 20.0
    value = c0 + c1 * x + c2 * x**2 + c3 * x**3
    if value.ndim == 2:
        np.fill_diagonal(value, 0.0)
    return value


def make_point(
    index: int,
    setpoint_c: float,
    imu_temperature_c: float,
    truth: Truth = smooth_truth,
    *,
    validation: bool = False,
    sigma_scale: float = 1.0,
) -> dict[str, Any]:
    """A point object as the fitter writes it (docs/calibration-json.md), coefficients from ``truth``."""

    def value(family: str) -> Any:
        return truth(family, imu_temperature_c).tolist()

    def sigma(family: str) -> Any:
        shape = FAMILY_SHAPES[family]
        array = np.full(shape, sigma_scale)
        if len(shape) == 2:
            np.fill_diagonal(array, 0.0)
        return array.tolist()

    return {
        "index": index,
        "setpoint_c": setpoint_c,
        "imu_temperature_c": imu_temperature_c,
        "validation": validation,
        "gyro": {
            "bias_dph": value("gyro.bias_dph"),
            "scale_factor_ppm": value("gyro.scale_factor_ppm"),
            "misalignment_urad": value("gyro.misalignment_urad"),
            "asymmetry_ppm": value("gyro.asymmetry_ppm"),
            "nonlinearity_ppm": value("gyro.nonlinearity_ppm"),
        },
        "accel": {
            "bias_ug": value("accel.bias_ug"),
            "scale_factor_ppm": value("accel.scale_factor_ppm"),
            "misalignment_urad": value("accel.misalignment_urad"),
        },
        "lever_arm_m": None,
        "sigma": {
            "gyro": {
                "bias_dph": sigma("gyro.bias_dph"),
                "scale_factor_ppm": sigma("gyro.scale_factor_ppm"),
                "misalignment_urad": sigma("gyro.misalignment_urad"),
                "asymmetry_ppm": sigma("gyro.asymmetry_ppm"),
                "nonlinearity_ppm": sigma("gyro.nonlinearity_ppm"),
            },
            "accel": {
                "bias_ug": sigma("accel.bias_ug"),
                "scale_factor_ppm": sigma("accel.scale_factor_ppm"),
                "misalignment_urad": sigma("accel.misalignment_urad"),
            },
            "lever_arm_m": [1e-4, 1e-4, 1e-4],
        },
        "unobservable": [],
        "quality": {"checks": {"residual_rms": {"value": 1.0, "limit": 3.0, "pass": True}}, "pass": True},
    }


SETPOINTS_C = (-10.0, 5.0, 20.0, 30.0, 40.0)
# Self-heating: the IMU sits a few degrees above the chamber.
SELF_HEATING_C = 5.5


def campaign_points(
    truth: Truth = smooth_truth, *, validation_c: float | None = 12.5
) -> list[dict[str, Any]]:
    """The default campaign's five points (plus a validation point), in measurement order."""
    points = [make_point(k, t, t + SELF_HEATING_C, truth) for k, t in enumerate(SETPOINTS_C)]
    if validation_c is not None:
        points.append(
            make_point(len(points), validation_c, validation_c + SELF_HEATING_C, truth, validation=True)
        )
    return points
