"""The thermal-rate estimator: what the traces can and cannot separate, and its use in the gyro fit."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import yaml

from procedures.estimate.fit import FitOptions, PointResult, fit_point
from procedures.estimate.segment import ImuArrays, Segment, SegmentRecord, TableArrays, TraceArrays
from procedures.estimate.thermal_rate import ThermalRate, ThermalRateSettings, estimate_thermal_rate
from simulators.scenario import Scenario, ScenarioPlan, station_info
from simulators.truth import parse_truth
from simulators.world import World
from tests.procedures.conftest import EPOCH_NS, FULL_TRUTH_YAML

NS = 1_000_000_000
TAU_IMU_S = 1500.0
TAU_AIR_S = 60.0
SETTINGS = ThermalRateSettings()


def _trace_segment(segment_id: str, start_s: int, temperature_c: np.ndarray, gyro_dph: np.ndarray) -> Segment:
    """A +Z settle segment of one-second means starting ``start_s`` after the epoch."""
    n = temperature_c.size
    t_ns = EPOCH_NS + (start_s + np.arange(n, dtype=np.int64)) * NS
    record = SegmentRecord(segment_id, 0, 20.0, "+Z", "settle", 0.0, None, int(t_ns[0]), int(t_ns[-1]) + NS)
    accel = np.tile([0.0, 0.0, 1.0], (n, 1))
    trace = TraceArrays(t_ns, gyro_dph[:, None] * np.ones(3) / 3600.0, accel, temperature_c, np.full(n, 200))
    return Segment(record, ImuArrays(), TableArrays(), trace)


def _cascade(air_step_c: float, start_offset_c: float, n_s: int) -> tuple[np.ndarray, np.ndarray]:
    """IMU temperature (one-second means) and its rate (°C/min) behind an air step that recovers with
    τ_air, the IMU starting ``start_offset_c`` from equilibrium (two cascaded first-order lags)."""
    dt = 0.05
    steps_per_s = round(1 / dt)
    temp, air = 20.0 + start_offset_c, 20.0 + air_step_c
    temps, rates = np.empty(n_s), np.empty(n_s)
    for k in range(n_s):
        t_sum = r_sum = 0.0
        for _ in range(steps_per_s):
            rate = (air - temp) / TAU_IMU_S
            temp += rate * dt
            air += (20.0 - air) / TAU_AIR_S * dt
            t_sum += temp
            r_sum += rate * 60.0
        temps[k], rates[k] = t_sum / steps_per_s, r_sum / steps_per_s
    return temps, rates


def _estimate(segments: list[Segment]) -> ThermalRate:
    return estimate_thermal_rate(
        segments,
        {},
        20.0,
        bias_instability_dph=np.full(3, 0.1),
        bias_instability_band_s=(2.0, 2.0e4),
        settings=SETTINGS,
    )


def test_constant_air_leaves_the_coefficient_unresolved_and_says_so() -> None:
    # One first-order lag at constant air: Ṫ = −(T − T_eq)/τ, a bias slope in T explains it all.
    temps, rates = _cascade(0.0, 1.0, 3600)
    gyro = 2.0 * rates + 0.02 * (temps - 20.0) + np.random.default_rng(1).normal(0.0, 1.2, temps.size)
    result = _estimate([_trace_segment("p0/+Z/pose", 0, temps, gyro)])
    assert result.blocks > 100
    assert not result.resolved.any()
    assert len(result.findings()) == 3 and "not resolved" in result.findings()[0]
    # The correction then carries the range that matters, not an invented number.
    np.testing.assert_allclose(result.applied_sigma_dph_per_cpm, SETTINGS.prior_dph_per_cpm, rtol=0.05)
    assert np.all(np.abs(result.applied_dph_per_cpm) < 0.5)


def test_an_air_step_separates_the_rate_from_the_temperature_slope() -> None:
    rng = np.random.default_rng(7)
    segments = []
    for k, step_c in enumerate((-9.0, 9.0)):
        temps, rates = _cascade(step_c, 0.0, 900)
        gyro = 1.0 * k + 2.0 * rates + 0.5 * (temps - 20.0) + rng.normal(0.0, 1.2, temps.size)
        segments.append(_trace_segment(f"p0/+Z/pose{k}", 2000 * k, temps, gyro))
    result = _estimate(segments)
    assert result.resolved.all()
    z = (result.coefficient_dph_per_cpm - 2.0) / result.sigma_dph_per_cpm
    assert np.all(np.abs(z) < 4.0), z


def test_a_trace_window_keeps_only_whole_seconds() -> None:
    t_ns = np.arange(5, dtype=np.int64) * NS
    trace = TraceArrays(t_ns, np.zeros((5, 3)), np.zeros((5, 3)), np.arange(5.0), np.full(5, 200))
    # Seconds 1, 2 and 3 lie inside [0.5 s, 4.2 s]; second 0 starts before it and second 4 ends after it.
    np.testing.assert_array_equal(trace.window(NS // 2, 4 * NS + NS // 5).t_ns, [NS, 2 * NS, 3 * NS])


TRUTH_DPH_PER_CPM = np.array([2.0, -1.0, 2.0])
# A quiet IMU at −10 °C with short re-stabilisations: the windows see Ṫ of about 0.01 °C/min, whose
# thermal-rate bias (~0.02 °/h) is several times the bias σ.
QUIET_PLAN = ScenarioPlan(
    setpoints_c=(-10.0,),
    rates_dps=(10.0, 50.0),
    static_hold_s=30.0,
    soak_s=7200.0,
    restabilise_s=180.0,
    traces=True,
)
QUIET_OPTIONS = FitOptions(gyro_bias_instability_dph=0.005, accel_bias_instability_ug=10.0)
UNCORRECTED = replace(QUIET_OPTIONS, thermal_rate=ThermalRateSettings(prior_dph_per_cpm=0.0))


def _quiet_truth() -> str:
    truth = yaml.safe_load(FULL_TRUTH_YAML)
    truth["gyro"].update(
        arw_deg_rthr=0.002,
        bias_instability_dph=0.005,
        thermal_rate_dph_per_cpm=dict(zip("xyz", TRUTH_DPH_PER_CPM.tolist(), strict=True)),
    )
    return yaml.safe_dump(truth)


@pytest.fixture(scope="module")
def quiet_fits() -> list[tuple[PointResult, PointResult, np.ndarray]]:
    """Per seed: the fit with the correction, without it, and the true gyro bias."""
    truth = parse_truth(_quiet_truth(), name="quiet_thermal_rate")
    fits = []
    for seed in range(3):
        world = World(truth, seed, EPOCH_NS)
        point = Scenario(world, QUIET_PLAN).run_point(0, QUIET_PLAN.setpoints_c[0])
        station = station_info(world)
        corrected, uncorrected = (
            fit_point(point.segments, station, index=0, setpoint_c=point.setpoint_c, options=options)
            for options in (QUIET_OPTIONS, UNCORRECTED)
        )
        true_bias = np.array(world.truth_at(corrected.imu_temperature_c)["gyro"]["bias_dph"])
        fits.append((corrected, uncorrected, true_bias))
    return fits


def test_the_coefficient_is_recovered_within_4_sigma(
    quiet_fits: list[tuple[PointResult, PointResult, np.ndarray]],
) -> None:
    for corrected, _, _ in quiet_fits:
        thermal = corrected.thermal_rate
        assert thermal is not None and thermal.resolved.all()
        z = (thermal.coefficient_dph_per_cpm - TRUTH_DPH_PER_CPM) / thermal.sigma_dph_per_cpm
        assert np.all(np.abs(z) < 4.0), z
        rates = np.array(list(thermal.window_rates_c_per_min.values()))
        assert np.all(np.isfinite(rates)) and 0.003 < float(np.max(np.abs(rates))) < 0.1


def test_the_correction_brings_the_gyro_bias_within_4_sigma(
    quiet_fits: list[tuple[PointResult, PointResult, np.ndarray]],
) -> None:
    for corrected, uncorrected, true_bias in quiet_fits:
        z = (corrected.gyro.bias_dph - true_bias) / corrected.gyro_sigma.bias_dph
        z_without = (uncorrected.gyro.bias_dph - true_bias) / uncorrected.gyro_sigma.bias_dph
        assert np.all(np.abs(z) < 4.0), z
        assert float(np.max(np.abs(z_without))) > 4.0, z_without
        assert corrected.checks["gyro_residual_chi2"].passed
        assert math.isfinite(corrected.imu_temperature_c)
