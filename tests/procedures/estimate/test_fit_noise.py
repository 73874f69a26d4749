"""Noise nobody told the fitter: measured per point, with configured values only as priors (issue 13)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import yaml

from procedures.estimate.fit import FitOptions, PointResult, fit_point
from procedures.measure.schema import builtin_procedure_path, load_procedure
from procedures.settings import fit_options
from simulators.scenario import Scenario, plan_for, station_info
from simulators.truth import parse_truth
from simulators.world import World
from tests.procedures.conftest import EPOCH_NS, FULL_TRUTH_YAML, SeedFit
from tests.procedures.estimate.test_fit_recovery import _normalised_errors

QUICK = load_procedure(builtin_procedure_path("quick"))


def _noisy_truth(gyro_b_dph: float, arw: float, accel_b_ug: float, filter_hz: float | None = None) -> Any:
    data = yaml.safe_load(FULL_TRUTH_YAML)
    data["gyro"].update(bias_instability_dph=gyro_b_dph, arw_deg_rthr=arw)
    data["accel"]["bias_instability_ug"] = accel_b_ug
    if filter_hz is not None:
        data["imu"]["output_filter_hz"] = filter_hz
    return parse_truth(yaml.safe_dump(data), name="noisy")


def _quick_point(truth: Any, seed: int, options: FitOptions, point: int = 1) -> SeedFit:
    world = World(truth, seed, EPOCH_NS)
    plan = dataclasses.replace(plan_for(QUICK), setpoints_c=(QUICK.temperatures_c[point],))
    data = Scenario(world, plan).run_point(0, plan.setpoints_c[0])
    result = fit_point(
        data.segments, station_info(world), index=0, setpoint_c=data.setpoint_c, options=options
    )
    return SeedFit(seed, result, world.truth_at(result.imu_temperature_c))


def _failed(result: PointResult) -> list[str]:
    return [name for name, check in result.checks.items() if not check.passed]


def test_the_quick_procedure_needs_no_noise_configured() -> None:
    assert QUICK.fit.gyro_bias_instability_dph is None and QUICK.fit.accel_bias_instability_ug is None
    assert fit_options(QUICK).gyro_bias_instability_dph is None


def test_a_noisier_imu_than_the_default_passes_with_honest_sigma() -> None:
    """Issue 13's example: B 0.5 °/h (five times the old configured value), ARW 0.05 °/√h, accel B 30 µg,
    a 20 Hz output filter; the quick procedure with no noise configured."""
    truth = _noisy_truth(0.5, 0.05, 30.0, filter_hz=20.0)
    options = fit_options(QUICK)
    for seed in (1, 2):
        fit = _quick_point(truth, seed, options)
        assert _failed(fit.result) == [], f"seed {seed}"
        noise = fit.result.to_json()["noise"]
        assert noise["gyro"]["source"] == "measured" and noise["accel"]["source"] == "measured"
        assert np.allclose(noise["gyro"]["arw_deg_rthr"], 0.05, rtol=0.1)
        for name, z in _normalised_errors(fit).items():
            finite = z[np.isfinite(z)]
            assert np.all(np.abs(finite) < 4.0), f"seed {seed}, {name}: {np.round(finite, 2)}"


def test_a_configured_prior_the_data_reject_is_reported_and_not_used() -> None:
    truth = _noisy_truth(1.0, 0.005, 60.0)
    options = dataclasses.replace(fit_options(QUICK), gyro_bias_instability_dph=0.1)
    fit = _quick_point(truth, 3, options)
    noise = fit.result.to_json()["noise"]["gyro"]
    assert noise["source"] == "measured_prior_rejected"
    assert noise["bias_instability_dph_prior"] == 0.1
    assert all(0.3 < b < 2.0 for b in noise["bias_instability_dph"])
    assert any("gyro bias instability" in f and "rejected" in f for f in fit.result.findings)
    assert "gyro_residual_chi2" not in _failed(fit.result)


def test_a_configured_prior_the_data_agree_with_is_used() -> None:
    truth = _noisy_truth(1.0, 0.005, 60.0)
    options = dataclasses.replace(fit_options(QUICK), gyro_bias_instability_dph=1.0)
    fit = _quick_point(truth, 3, options)
    noise = fit.result.to_json()["noise"]["gyro"]
    assert noise["source"] == "prior"
    assert noise["bias_instability_dph"] == [1.0, 1.0, 1.0]
    assert fit.result.passed


def test_a_prior_the_data_cannot_check_is_used_with_a_warning() -> None:
    # Bias instability far below what a quick point's white noise lets one see.
    truth = _noisy_truth(0.02, 0.08, 2.0)
    options = dataclasses.replace(fit_options(QUICK), gyro_bias_instability_dph=0.02)
    fit = _quick_point(truth, 4, options)
    assert fit.result.to_json()["noise"]["gyro"]["source"] == "prior_unverified"
    assert any("used unverified" in f for f in fit.result.findings)
