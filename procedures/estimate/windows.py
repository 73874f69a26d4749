"""Segment windows and segment means (docs/fitter.md, §1).

A rate segment's window starts after the table has held its plateau rate for the settling time and spans
exactly an integer number of revolutions, chosen by table angle; the table angle is interpolated to the IMU
sample times. Over such a window every 1/rev term (horizontal Earth rate, table tilt, azimuth) averages
out. A static segment's window is the hold after the table has come to rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from procedures.estimate.segment import Segment, SegmentRecord, TableArrays

MeanMethod = Literal["harmonic", "angle_weighted"]

_NS_PER_S = 1e9


class WindowError(ValueError):
    """A segment without a usable window (too short, never at rate, no table data)."""


@dataclass(frozen=True)
class WindowSettings:
    """How windows are chosen; the fitter builds it from its options."""

    method: MeanMethod = "harmonic"
    settle_revolutions: float = 1.0
    settle_min_s: float = 5.0
    static_settle_s: float = 2.0
    min_revolutions: int = 1
    plateau_tolerance_rel: float = 0.01
    plateau_tolerance_dps: float = 0.05
    rest_tolerance_dps: float = 0.05
    # Block length of the within-window noise estimate (docs/fitter.md, §1): long against an output
    # filter's correlation time (8 ms at 20 Hz), short against every window.
    noise_block_s: float = 0.5


@dataclass(frozen=True)
class SegmentMean:
    """One segment reduced to its window mean, the variance of that mean and the 1/rev harmonics.

    ``*_var`` is the variance of the mean from the within-window noise: the per-sample long-run variance
    (block Allan variance, :func:`long_run_sums`) times ``mean_factor``; the fitter replaces the window's
    own long-run variance by the one pooled over the point (:func:`with_long_run_variance`).
    ``*_harmonic`` are the 1/rev cosine and sine coefficients in table angle (zero for a static hold).
    ``rate_var`` is the variance of ``rate_dps`` from the uncertainty of host-timed table readings (zero
    when the table latched its time). ``noise_sum``/``noise_count`` (per channel: gyro x y z, accel x y z)
    are the window's long-run variance sums; ``mean_factor`` is the variance of (mean, cos, sin)
    coefficients per unit per-sample variance.
    """

    record: SegmentRecord
    window_start_ns: int
    window_end_ns: int
    revolutions: int
    rate_dps: float
    angle_deg: float
    n_samples: int
    temperature_c: float
    gyro_dps: NDArray[np.float64]
    accel_g: NDArray[np.float64]
    gyro_var: NDArray[np.float64]
    accel_var: NDArray[np.float64]
    gyro_harmonic: NDArray[np.float64]
    gyro_harmonic_var: NDArray[np.float64]
    accel_harmonic: NDArray[np.float64]
    noise_sum: NDArray[np.float64]
    noise_count: int
    mean_factor: NDArray[np.float64]
    rate_var: float = 0.0

    @property
    def duration_s(self) -> float:
        return (self.window_end_ns - self.window_start_ns) / _NS_PER_S


def _longest_run(mask: NDArray[np.bool_]) -> tuple[int, int] | None:
    """Index range [first, last] of the longest run of True values."""
    if not mask.any():
        return None
    padded = np.concatenate(([False], mask, [False]))
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    starts, stops = edges[0::2], edges[1::2]
    best = int(np.argmax(stops - starts))
    return int(starts[best]), int(stops[best]) - 1


def long_run_sums(
    values: NDArray[np.float64], residual: NDArray[np.float64], block: int
) -> tuple[NDArray[np.float64], int]:
    """Per channel, the sum of m·(b_(k+m) − b_k)²/2 over overlapping blocks of m = ``block`` samples
    (b the block means), and the number of terms: their ratio is m·σ²_Allan(m), the long-run variance
    per sample (the spectral density at 0, in sample units) of noise whose correlation ends well within
    m samples. Differences of adjacent blocks remove everything slow, as first differences would, but
    keep the correlation a low-pass filter puts between neighbouring samples. The result is at least the
    float64 rounding of ``values``, so that noise-free data keep a positive definite covariance."""
    n = residual.shape[0]
    m = max(1, min(block, (n - 1) // 2))
    if n < 3:
        raise WindowError("fewer than 3 samples in the window")
    sums = np.vstack((np.zeros((1, residual.shape[1])), np.cumsum(residual, axis=0)))
    block_sums = sums[m:] - sums[:-m]
    diffs = block_sums[m:] - block_sums[:-m]
    count = int(diffs.shape[0])
    rounding = (np.finfo(np.float64).eps * np.max(np.abs(values), axis=0)) ** 2
    sums = np.maximum(np.einsum("ij,ij->j", diffs, diffs) / (2.0 * m), rounding * count)
    return np.asarray(sums, dtype=np.float64), count


def _block_samples(t_ns: NDArray[np.int64], settings: WindowSettings) -> int:
    if t_ns.size < 2:
        return 1
    interval_s = float(t_ns[-1] - t_ns[0]) / _NS_PER_S / (t_ns.size - 1)
    return max(1, round(settings.noise_block_s / interval_s)) if interval_s > 0.0 else 1


def with_long_run_variance(mean: SegmentMean, long_run: NDArray[np.float64]) -> SegmentMean:
    """``mean`` with the variances of its coefficients from the per-sample long-run variance ``long_run``
    (6 channels) instead of its own window's estimate."""
    coef_var = np.outer(mean.mean_factor, long_run)
    return replace(
        mean,
        gyro_var=coef_var[0, :3].copy(),
        accel_var=coef_var[0, 3:].copy(),
        gyro_harmonic_var=coef_var[1:, :3].T.copy() if mean.revolutions else mean.gyro_harmonic_var,
    )


def _rate_window(segment: Segment, settings: WindowSettings) -> SegmentMean:
    record = segment.record
    table = segment.table
    if len(table) < 2:
        raise WindowError(f"segment {record.segment_id}: no table states")
    t_table_s = (table.t_ns - record.start_ns) / _NS_PER_S
    rate = table.rate_dps
    peak = float(np.max(np.abs(rate)))
    if peak <= settings.plateau_tolerance_dps:
        raise WindowError(f"segment {record.segment_id}: the table never turned")
    near_peak = np.abs(rate) >= 0.9 * peak
    direction = 1.0 if float(np.sum(rate[near_peak])) > 0.0 else -1.0
    plateau_dps = float(np.median(rate[near_peak & (rate * direction > 0.0)]))
    tolerance = max(settings.plateau_tolerance_rel * abs(plateau_dps), settings.plateau_tolerance_dps)
    run = _longest_run(np.abs(rate - plateau_dps) <= tolerance)
    assert run is not None  # the median itself lies within tolerance
    first, last = run
    run_t = t_table_s[first : last + 1]
    run_angle = table.angle_deg[first : last + 1] * direction
    settle_s = max(settings.settle_revolutions * 360.0 / abs(plateau_dps), settings.settle_min_s)
    start_s = float(run_t[0]) + settle_s
    start_angle = float(np.interp(start_s, run_t, run_angle))
    available_deg = float(run_angle[-1]) - start_angle
    revolutions = math.floor(available_deg / 360.0 + 1e-9) if start_s < run_t[-1] else 0
    if revolutions < settings.min_revolutions:
        raise WindowError(
            f"segment {record.segment_id}: {max(available_deg, 0.0) / 360.0:.2f} revolutions at rate after "
            f"settling, {settings.min_revolutions} needed"
        )
    end_angle = start_angle + 360.0 * revolutions
    end_s = float(np.interp(end_angle, run_angle, run_t))
    measured_rate_dps, rate_var = _rate_fit(record.segment_id, table, first, last, start_s, end_s, t_table_s)

    imu = segment.imu
    t_imu_s = (imu.t_ns - record.start_ns) / _NS_PER_S
    lo, hi = np.searchsorted(t_imu_s, [start_s, end_s], side="left")
    if hi - lo < 3:
        raise WindowError(f"segment {record.segment_id}: no IMU samples in the window")
    theta = np.radians(np.interp(t_imu_s[lo:hi], run_t, run_angle))
    values = np.hstack((imu.gyro_dps[lo:hi], imu.accel_g[lo:hi]))
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    regressors = np.column_stack((np.ones_like(theta), cos_t, sin_t))
    if settings.method == "harmonic":
        normal_inv = np.linalg.inv(regressors.T @ regressors)
        coef = normal_inv @ (regressors.T @ values)
        mean_factor = np.diag(normal_inv)
    else:
        # Trapezoidal weights in angle, the end samples stretched to the window edges so the weights sum
        # to exactly the window's angle: the mean is then ∫y dθ / Θ.
        weights = np.empty_like(theta)
        weights[1:-1] = (theta[2:] - theta[:-2]) / 2.0
        weights[0] = (theta[1] - theta[0]) / 2.0 + (theta[0] - math.radians(start_angle))
        weights[-1] = (theta[-1] - theta[-2]) / 2.0 + (math.radians(end_angle) - theta[-1])
        total = float(np.sum(weights))
        basis = np.vstack((weights, 2.0 * weights * cos_t, 2.0 * weights * sin_t)) / total
        coef = basis @ values
        mean_factor = np.sum(basis**2, axis=1)
    # The noise is what the window's own model (mean and 1/rev terms) leaves.
    block = _block_samples(imu.t_ns[lo:hi], settings)
    noise_sum, noise_count = long_run_sums(values, values - regressors @ coef, block)
    coef_var = np.outer(mean_factor, noise_sum / noise_count)
    return SegmentMean(
        record=record,
        window_start_ns=record.start_ns + round(start_s * _NS_PER_S),
        window_end_ns=record.start_ns + round(end_s * _NS_PER_S),
        revolutions=revolutions,
        rate_dps=measured_rate_dps,
        angle_deg=direction * start_angle,
        n_samples=int(hi - lo),
        temperature_c=float(np.mean(imu.temperature_c[lo:hi])),
        gyro_dps=coef[0, :3].copy(),
        accel_g=coef[0, 3:].copy(),
        gyro_var=coef_var[0, :3].copy(),
        accel_var=coef_var[0, 3:].copy(),
        gyro_harmonic=coef[1:, :3].T.copy(),
        gyro_harmonic_var=coef_var[1:, :3].T.copy(),
        accel_harmonic=coef[1:, 3:].T.copy(),
        noise_sum=noise_sum,
        noise_count=noise_count,
        mean_factor=mean_factor,
        rate_var=rate_var,
    )


def _rate_fit(
    segment_id: str,
    table: TableArrays,
    first: int,
    last: int,
    start_s: float,
    end_s: float,
    t_table_s: NDArray[np.float64],
) -> tuple[float, float]:
    """The window's rate by least squares of table angle against time over every poll in the window, and
    its variance from the polls' time bounds: a host-timed reading happened somewhere in its round trip
    (±h, σ = h/√3 for a uniform spread) and the angles are exact, so a time off by δ is an angle off by
    rate·δ. Many polls average the timing errors that two end points alone would keep."""
    run = slice(first, last + 1)
    t = t_table_s[run]
    inside = (t >= start_s) & (t <= end_s)
    if np.count_nonzero(inside) < 3:
        raise WindowError(f"segment {segment_id}: fewer than 3 table states in the window")
    centred = t[inside] - float(np.mean(t[inside]))
    weights = centred / float(centred @ centred)
    rate_dps = float(weights @ table.angle_deg[run][inside])
    time_var_s2 = (table.t_uncertainty_ns[run][inside] / _NS_PER_S) ** 2 / 3.0
    return rate_dps, rate_dps**2 * float(weights**2 @ time_var_s2)


def _static_window(segment: Segment, settings: WindowSettings) -> SegmentMean:
    record = segment.record
    table = segment.table
    if len(table) < 1:
        raise WindowError(f"segment {record.segment_id}: no table states")
    t_table_s = (table.t_ns - record.start_ns) / _NS_PER_S
    run = _longest_run(np.abs(table.rate_dps) <= settings.rest_tolerance_dps)
    if run is None:
        raise WindowError(f"segment {record.segment_id}: the table never came to rest")
    first, last = run
    imu = segment.imu
    t_imu_s = (imu.t_ns - record.start_ns) / _NS_PER_S
    start_s = float(t_table_s[first]) + settings.static_settle_s
    # A hold runs to the end of its recording: the last at-rest state is only the last poll.
    end_s = float(t_imu_s[-1]) + 1e-9 if last == len(table) - 1 and len(imu) else float(t_table_s[last])
    lo, hi = np.searchsorted(t_imu_s, [start_s, end_s], side="left")
    if hi - lo < 3:
        raise WindowError(f"segment {record.segment_id}: no IMU samples at rest after settling")
    values = np.hstack((imu.gyro_dps[lo:hi], imu.accel_g[lo:hi]))
    mean = np.mean(values, axis=0)
    n = int(hi - lo)
    noise_sum, noise_count = long_run_sums(values, values - mean, _block_samples(imu.t_ns[lo:hi], settings))
    long_run = noise_sum / noise_count
    return SegmentMean(
        record=record,
        window_start_ns=int(imu.t_ns[lo]),
        window_end_ns=int(imu.t_ns[hi - 1]),
        revolutions=0,
        rate_dps=0.0,
        angle_deg=float(np.mean(table.angle_deg[first : last + 1])),
        n_samples=n,
        temperature_c=float(np.mean(imu.temperature_c[lo:hi])),
        gyro_dps=mean[:3].copy(),
        accel_g=mean[3:].copy(),
        gyro_var=long_run[:3] / n,
        accel_var=long_run[3:] / n,
        gyro_harmonic=np.zeros((3, 2)),
        gyro_harmonic_var=np.zeros((3, 2)),
        accel_harmonic=np.zeros((3, 2)),
        noise_sum=noise_sum,
        noise_count=noise_count,
        mean_factor=np.array([1.0 / n, 0.0, 0.0]),
    )


def segment_mean(segment: Segment, settings: WindowSettings) -> SegmentMean:
    """Reduce a ``rate`` or ``static`` segment to its window mean; :class:`WindowError` if unusable."""
    if segment.record.kind == "rate":
        return _rate_window(segment, settings)
    if segment.record.kind == "static":
        return _static_window(segment, settings)
    raise WindowError(f"segment {segment.record.segment_id}: kind {segment.record.kind!r} has no window")
