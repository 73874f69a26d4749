"""The fitter against the simulated world: recovery within 4σ, exactness without noise, honest σ."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from procedures.coefficients import POINT_FAMILIES
from procedures.estimate.fit import FitOptions
from procedures.estimate.windows import MeanMethod, WindowSettings
from simulators.scenario import ScenarioPlan
from simulators.truth import parse_truth
from tests.procedures.conftest import HONEST_OPTIONS, SeedFit, fit_seed, full_truth

FAMILIES = tuple((family.split(".")[0], family.split(".")[1]) for family in POINT_FAMILIES)


def _off_diagonal(values: np.ndarray) -> np.ndarray:
    return values[~np.eye(3, dtype=bool)] if values.ndim == 2 else values


def _family(point: dict[str, Any], truth: dict[str, Any], group: str, key: str) -> tuple[np.ndarray, ...]:
    estimate = _off_diagonal(np.array(point[group][key], dtype=float))
    sigma = _off_diagonal(np.array(point["sigma"][group][key], dtype=float))
    true = _off_diagonal(np.array(truth[group][key], dtype=float))
    return estimate, sigma, true


def _normalised_errors(fit: SeedFit) -> dict[str, np.ndarray]:
    point = fit.result.to_json()
    errors = {}
    for group, key in FAMILIES:
        estimate, sigma, true = _family(point, fit.truth, group, key)
        errors[f"{group}.{key}"] = (estimate - true) / sigma
    lever = np.array(point["lever_arm_m"])
    errors["lever_arm_m"] = (lever - np.array(fit.truth["lever_arm_m"])) / np.array(
        point["sigma"]["lever_arm_m"]
    )
    return errors


def test_every_coefficient_is_recovered_within_4_sigma_at_the_point_temperature() -> None:
    plan = ScenarioPlan(setpoints_c=(30.0,))  # the default point: 3 rates ABBA, 60 s statics
    fit = fit_seed(full_truth(), 7, plan, HONEST_OPTIONS)
    # Self-heating puts the IMU well away from 20 °C, so the temperature dependence matters.
    assert fit.result.imu_temperature_c > 30.0
    assert fit.result.unobservable == ()
    assert fit.result.passed
    for name, z in _normalised_errors(fit).items():
        assert np.all(np.abs(z) < 4.0), f"{name}: {np.round(z, 2)}"


NOISE_FREE_TRUTH = """
gyro: {arw_deg_rthr: 0, bias_instability_dph: 0}
accel: {vrw_mps_rthr: 0, bias_instability_ug: 0}
thermal: {ambient_c: 20.0, self_heating_c: 0.0, air_noise_c: 0.0}
table: {tilt_arcsec: [20, -15], azimuth_deg: 37, rate_error_ppm: 300}
station: {latitude_deg: 52.0, height_m: 80}
"""


@pytest.mark.parametrize("method", ["harmonic", "angle_weighted"])
def test_without_noise_at_constant_temperature_the_fit_is_exact(method: MeanMethod) -> None:
    plan = ScenarioPlan(setpoints_c=(20.0,), soak_s=60.0, restabilise_s=1.0, static_hold_s=20.0)
    truth = parse_truth(NOISE_FREE_TRUTH, name="noise_free")
    fit = fit_seed(truth, 1, plan, FitOptions(windows=WindowSettings(method=method)))
    point = fit.result.to_json()
    assert point["imu_temperature_c"] == 20.0
    # The table turns 300 ppm faster than commanded: only the measured rate gives these numbers.
    tolerances = {
        "bias_dph": 0.01,
        "scale_factor_ppm": 0.1,
        "misalignment_urad": 0.1,
        "asymmetry_ppm": 0.1,
        "nonlinearity_ppm": 0.1,
        "bias_ug": 0.1,
    }
    for group, key in FAMILIES:
        estimate, _, true = _family(point, fit.truth, group, key)
        assert np.max(np.abs(estimate - true)) < tolerances.get(key, 0.1), f"{group}.{key}"
    assert np.max(np.abs(np.array(point["lever_arm_m"]) - fit.truth["lever_arm_m"])) < 1e-6
    assert fit.result.passed


def test_one_rate_magnitude_keeps_the_asymmetry_and_folds_the_nonlinearity_into_k() -> None:
    rate_dps = 50.0
    plan = ScenarioPlan(
        setpoints_c=(20.0,), rates_dps=(rate_dps,), soak_s=60.0, restabilise_s=1.0, static_hold_s=20.0
    )
    fit = fit_seed(parse_truth(NOISE_FREE_TRUTH, name="noise_free"), 1, plan, FitOptions())
    point = fit.result.to_json()
    assert point["gyro"]["nonlinearity_ppm"] is None
    assert [n for n in point["unobservable"] if n.startswith("gyro.")] == [
        f"gyro.nonlinearity_ppm[{i}]" for i in range(3)
    ]
    true = fit.truth["gyro"]
    nonlin = np.array(true["nonlinearity_ppm"])
    # K(1 + nonlin·Ω/100) at the one rate; the asymmetry shrinks by that factor (~0.01 ppm here).
    folded_sf = (1.0 + np.array(true["scale_factor_ppm"]) * 1e-6) * (1.0 + nonlin * 1e-6 * rate_dps / 100.0)
    assert np.abs(np.array(point["gyro"]["scale_factor_ppm"]) - (folded_sf - 1.0) * 1e6).max() < 0.1
    assert np.abs(np.array(point["gyro"]["asymmetry_ppm"]) - np.array(true["asymmetry_ppm"])).max() < 0.1
    # Left out, the asymmetry would move each bias by K·asym·Ω/2 (9 °/h for 100 ppm).
    assert np.abs(np.array(point["gyro"]["bias_dph"]) - np.array(true["bias_dph"])).max() < 0.01
    assert fit.result.passed


def test_sigma_is_honest_over_seeds(honest_fits: list[SeedFit]) -> None:
    assert len(honest_fits) >= 20
    per_family: dict[str, list[np.ndarray]] = {}
    for fit in honest_fits:
        for name, z in _normalised_errors(fit).items():
            per_family.setdefault(name, []).append(z)
    for name, values in per_family.items():
        spread = float(np.std(np.concatenate(values)))
        assert 0.7 <= spread <= 1.5, f"{name}: std of (estimate − truth)/σ = {spread:.2f}"
