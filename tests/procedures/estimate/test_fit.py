"""Fitter units: windows, segment means, the drift covariance, the JSON point object, input errors."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy import signal

from procedures.estimate.drift import window_mean_covariance
from procedures.estimate.fit import FitError, fit_point
from procedures.estimate.segment import ImuArrays, Segment, SegmentRecord, StationInfo, TableArrays
from procedures.estimate.windows import (
    MeanMethod,
    WindowError,
    WindowSettings,
    segment_mean,
    with_long_run_variance,
)
from tests.procedures.conftest import SeedFit

RATE_HZ = 200.0
POLL_HZ = 10.0


def _rate_segment(
    rate_dps: float, duration_s: float, accel_dps2: float = 20.0, rng: np.random.Generator | None = None
) -> tuple[Segment, dict[str, float]]:
    """A table spinning up at ``accel_dps2`` to ``rate_dps``; each channel reads c + a·cos(θ + φ)."""
    ramp_s = abs(rate_dps) / accel_dps2
    sign = math.copysign(1.0, rate_dps)

    def angle(t: np.ndarray) -> np.ndarray:
        ramp = 0.5 * accel_dps2 * np.minimum(t, ramp_s) ** 2
        return 30.0 + sign * (ramp + abs(rate_dps) * np.maximum(t - ramp_s, 0.0))

    def rate(t: np.ndarray) -> np.ndarray:
        return sign * np.minimum(accel_dps2 * t, abs(rate_dps))

    start_ns = 10**18
    t_imu = np.arange(0.0, duration_s, 1.0 / RATE_HZ) + 0.0013
    t_tab = np.arange(0.0, duration_s, 1.0 / POLL_HZ) + 0.037
    theta = np.radians(angle(t_imu))
    truth = {"mean": 0.25, "amplitude": 0.004, "phase": 0.7}
    signal = truth["mean"] + truth["amplitude"] * np.cos(theta + truth["phase"])
    values = np.tile(signal[:, None], (1, 3))
    if rng is not None:
        values = values + rng.normal(0.0, 0.01, values.shape)
    record = SegmentRecord("s", 0, 20.0, "+Z", "rate", rate_dps * 0.99, None, start_ns, start_ns + 10**10)
    imu = ImuArrays(
        start_ns + np.round(t_imu * 1e9).astype(np.int64),
        np.arange(t_imu.size, dtype=np.int64),
        values.copy(),
        values.copy(),
        np.full(t_imu.size, 20.0),
    )
    table = TableArrays(start_ns + np.round(t_tab * 1e9).astype(np.int64), angle(t_tab), rate(t_tab))
    return Segment(record, imu, table), truth


@pytest.mark.parametrize("method", ["harmonic", "angle_weighted"])
@pytest.mark.parametrize("rate_dps", [10.0, -50.0])
def test_rate_window_is_whole_revolutions_after_settling_and_removes_the_1_per_rev_term(
    method: MeanMethod, rate_dps: float
) -> None:
    segment, truth = _rate_segment(rate_dps, duration_s=3.0 * 360.0 / abs(rate_dps) + 12.0)
    mean = segment_mean(segment, WindowSettings(method=method))
    ramp_s = abs(rate_dps) / 20.0
    settle_s = max(360.0 / abs(rate_dps), 5.0)
    start_s = (mean.window_start_ns - segment.record.start_ns) / 1e9
    # The plateau starts at the first poll at rate, after the ramp; settling follows it.
    assert ramp_s + settle_s <= start_s <= ramp_s + settle_s + 1.0 / POLL_HZ + 1e-9
    assert mean.revolutions >= 2
    assert mean.duration_s == pytest.approx(mean.revolutions * 360.0 / abs(rate_dps), abs=1e-6)
    # The measured rate (angle over time), never the commanded one (recorded 1 % off here).
    assert mean.rate_dps == pytest.approx(rate_dps, rel=1e-9)
    assert mean.gyro_dps == pytest.approx(np.full(3, truth["mean"]), abs=2e-7)
    amplitude = float(np.hypot(*mean.gyro_harmonic[0]))
    assert amplitude == pytest.approx(truth["amplitude"], rel=1e-3)


def test_white_noise_variance_of_a_window_mean_is_estimated_from_the_data() -> None:
    rng = np.random.default_rng(5)
    segment, _ = _rate_segment(50.0, duration_s=40.0, rng=rng)
    mean = segment_mean(segment, WindowSettings())
    expected = 0.01**2 / mean.n_samples
    # One window's block estimate has about 1.5·(window / block) ≈ 40 degrees of freedom here (σ 22 %);
    # the fitter pools a point's windows.
    assert mean.gyro_var == pytest.approx(np.full(3, expected), rel=0.6)
    pooled = with_long_run_variance(mean, np.full(6, 0.01**2))
    assert pooled.gyro_var == pytest.approx(np.full(3, expected), rel=1e-3)


def _static_segment(values: np.ndarray, index: int) -> Segment:
    start_ns = 10**18 + index * 10**11
    t_ns = start_ns + np.arange(values.shape[0], dtype=np.int64) * round(1e9 / RATE_HZ)
    t_table = np.arange(start_ns, int(t_ns[-1]) + 1, round(1e9 / POLL_HZ), dtype=np.int64)
    record = SegmentRecord(f"s{index}", 0, 20.0, "+Z", "static", 0.0, 0.0, start_ns, int(t_ns[-1]))
    imu = ImuArrays(
        t_ns, np.arange(t_ns.size, dtype=np.int64), values, values.copy(), np.full(t_ns.size, 20.0)
    )
    return Segment(record, imu, TableArrays(t_table, np.zeros(t_table.size), np.zeros(t_table.size)))


@pytest.mark.parametrize("filter_hz", [None, 20.0])
def test_window_mean_variance_follows_the_datas_own_correlation(filter_hz: float | None) -> None:
    """White noise through a first-order low-pass (the simulator's output filter), 400 windows of 10 s:
    the pooled block estimate gives each window mean a σ within 30 % of the means' spread; first
    differences see only the sample-to-sample variance, right for white noise alone."""
    rng = np.random.default_rng(11)
    windows, n = 400, int(10 * RATE_HZ)
    white = rng.normal(0.0, 0.01, (windows, n + 200, 3))
    if filter_hz is None:
        values = white[:, 200:]
    else:
        alpha = 1.0 - math.exp(-2.0 * math.pi * filter_hz / RATE_HZ)
        values = signal.lfilter([alpha], [1.0, alpha - 1.0], white, axis=1)[:, 200:]
    means = [
        segment_mean(_static_segment(v, i), WindowSettings(static_settle_s=0.0)) for i, v in enumerate(values)
    ]
    spread = np.std([m.gyro_dps for m in means], axis=0)
    long_run = np.sum([m.noise_sum for m in means], axis=0) / sum(m.noise_count for m in means)
    sigma = np.sqrt(with_long_run_variance(means[0], long_run).gyro_var)
    first_difference = np.sqrt(np.mean(np.diff(values, axis=1) ** 2, axis=(0, 1)) / 2.0 / means[0].n_samples)
    assert sigma == pytest.approx(spread, rel=0.3)
    if filter_hz is None:
        assert first_difference == pytest.approx(spread, rel=0.3)
    else:
        assert np.all(first_difference < 0.7 * spread)


def test_a_segment_shorter_than_one_revolution_after_settling_has_no_window() -> None:
    segment, _ = _rate_segment(10.0, duration_s=30.0)
    with pytest.raises(WindowError, match="revolutions at rate after settling"):
        segment_mean(segment, WindowSettings())


def _brute_force_gm_window_cov(a: tuple[float, float], b: tuple[float, float], tau: float) -> float:
    s = np.linspace(*a, 2001)
    t = np.linspace(*b, 2001)
    kernel = np.exp(-np.abs(s[:, None] - t[None, :]) / tau)
    return float(np.trapezoid(np.trapezoid(kernel, t, axis=1), s) / ((a[1] - a[0]) * (b[1] - b[0])))


def test_drift_covariance_matches_the_double_integral_of_the_markov_kernels() -> None:
    band = (20.0, 20.0)  # a single Gauss–Markov process with τ = 20 s
    windows = [(0.0, 30.0), (45.0, 60.0)]
    cov = window_mean_covariance(np.array([w[0] for w in windows]), np.array([w[1] for w in windows]), band)
    scale = cov[0, 0] / _brute_force_gm_window_cov(windows[0], windows[0], 20.0)
    for i in range(2):
        for j in range(2):
            expected = scale * _brute_force_gm_window_cov(windows[i], windows[j], 20.0)
            assert cov[i, j] == pytest.approx(expected, rel=1e-4)


POINT_KEYS = {
    "index",
    "setpoint_c",
    "imu_temperature_c",
    "validation",
    "gyro",
    "accel",
    "lever_arm_m",
    "sigma",
    "unobservable",
    "noise",
    "quality",
    "thermal_rate",
}
GYRO_KEYS = {"bias_dph", "scale_factor_ppm", "misalignment_urad", "asymmetry_ppm", "nonlinearity_ppm"}
ACCEL_KEYS = {"bias_ug", "scale_factor_ppm", "misalignment_urad"}


def test_point_json_is_the_calibration_point_object(honest_fits: list[SeedFit]) -> None:
    point = honest_fits[0].result.to_json()
    text = json.dumps(point, allow_nan=False)
    assert json.loads(text) == point
    assert set(point) == POINT_KEYS
    assert set(point["gyro"]) == GYRO_KEYS and set(point["sigma"]["gyro"]) == GYRO_KEYS
    assert set(point["accel"]) == ACCEL_KEYS and set(point["sigma"]["accel"]) == ACCEL_KEYS
    assert set(point["sigma"]) == {"gyro", "accel", "lever_arm_m"}
    for group in ("gyro", "accel"):
        matrix = np.array(point[group]["misalignment_urad"])
        assert matrix.shape == (3, 3) and np.all(np.diag(matrix) == 0.0)
    assert set(point["quality"]) == {"checks", "pass"}
    for check in point["quality"]["checks"].values():
        assert set(check) == {"value", "limit", "pass"}
    assert point["index"] == 0 and point["validation"] is False


def test_segments_of_another_point_are_refused() -> None:
    segment, _ = _rate_segment(10.0, duration_s=100.0)
    wrong = dataclasses.replace(segment, record=dataclasses.replace(segment.record, point=3))
    with pytest.raises(FitError, match="belongs to point 3"):
        fit_point([wrong], StationInfo(52.0, 80.0, 9.81), index=0, setpoint_c=20.0)


def test_host_timed_table_readings_give_the_window_rate_an_honest_variance() -> None:
    """Each poll happened somewhere in its round trip (±h of the recorded midpoint): over many such
    segments the window rate's error, in units of its own σ, has a spread of 1."""
    segment, _ = _rate_segment(50.0, duration_s=40.0)
    assert segment_mean(segment, WindowSettings()).rate_var == 0.0, "latched times: no timing variance"
    rng = np.random.default_rng(17)
    half_rtt_ns = 2_000_000
    true_t_ns = segment.table.t_ns
    z = []
    for _ in range(400):
        jitter = rng.integers(-half_rtt_ns, half_rtt_ns + 1, size=true_t_ns.size)
        table = dataclasses.replace(
            segment.table, t_ns=true_t_ns + jitter, t_uncertainty_ns=np.full(true_t_ns.size, half_rtt_ns)
        )
        mean = segment_mean(dataclasses.replace(segment, table=table), WindowSettings())
        assert mean.rate_var > 0.0
        z.append((mean.rate_dps - 50.0) / math.sqrt(mean.rate_var))
        # Least squares over every poll, not the window's two end times alone.
        two_ends_sigma = 50.0 * math.sqrt(2.0 * (half_rtt_ns / 1e9) ** 2 / 3.0) / mean.duration_s
        assert math.sqrt(mean.rate_var) < 0.3 * two_ends_sigma
    assert abs(float(np.mean(z))) < 0.15
    assert 0.85 < float(np.std(z)) < 1.15
