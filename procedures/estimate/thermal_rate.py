"""The gyro bias per °C/min of the IMU's temperature rate (the Shupe effect), from a point's soak and
re-stabilisation traces (docs/fitter.md, "Thermal rate").

Each window's temperature rate Ṫ is the least-squares slope of its IMU temperature against time. The
coefficient c is estimated per gyro axis from the one-second traces of the point's ``soak`` and ``settle``
segments (table at rest, one pose each): block means over ``block_s`` of the seconds near the point's
temperature, modelled as

    ḡ_b = a_segment + b·(T_b − T_point) + c·Ṫ_b

with one intercept per segment (pose, Earth rate), a local bias slope b and the rate term. For one
first-order lag at constant air Ṫ is linear in T, so b and c separate only where the air moved (a flip
opens the door: the air steps and recovers within minutes, long before the IMU has followed). The noise of
the block means is their white part (from the trace's first differences) plus the fitter's bias-
instability covariance between them; the fit is generalised least squares, σ scaled up by √(χ²/dof)
when the residual says so.

The correction of a rate window is −c·Ṫ_window with the variance σ_c²·Ṫ Ṫᵀ (fully correlated between
windows). It uses c combined with the prior range ``prior_dph_per_cpm`` (0 ± prior): where the data do
not resolve c, the correction is nearly zero and its σ the prior's effect.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from procedures.estimate.drift import window_mean_covariance
from procedures.estimate.earth import POSES, up_in_body
from procedures.estimate.segment import NS_PER_S, TRACE_KINDS, Segment, TraceArrays
from procedures.estimate.windows import SegmentMean

FloatArray = NDArray[np.float64]

_AXES = "xyz"
_DPH_PER_DPS = 3600.0
_S_PER_MIN = 60.0


@dataclass(frozen=True)
class ThermalRateSettings:
    """How the coefficient is estimated (docs/fitter.md, "Thermal rate")."""

    block_s: float = 30.0
    # A window's temperature rate is the slope over at least this span about its centre.
    rate_span_s: float = 300.0
    # A block needs this fraction of its seconds (a trace with gaps).
    min_block_fill: float = 0.8
    # Half-width of the temperature range around the point in which the bias is taken as linear in T.
    temperature_halfwidth_c: float = 2.0
    # A second whose specific force is further than this from the segment's pose is handling (a flip):
    # it and everything before it in the segment are left out, plus ``after_motion_s``.
    pose_tolerance_deg: float = 2.0
    after_motion_s: float = 30.0
    # The coefficient range that matters (|c| of a FOG IMU up to about 2 °/h per °C/min): the prior of
    # the correction, and the σ above which the data are said not to resolve c. 0: no correction.
    prior_dph_per_cpm: float = 2.0


@dataclass(frozen=True)
class ThermalRate:
    """The estimate of one point: per axis c and σ from the data (NaN: no data), the correction applied."""

    coefficient_dph_per_cpm: FloatArray
    sigma_dph_per_cpm: FloatArray
    bias_slope_dph_per_c: FloatArray
    applied_dph_per_cpm: FloatArray
    applied_sigma_dph_per_cpm: FloatArray
    blocks: int
    window_rates_c_per_min: dict[str, float]
    prior_dph_per_cpm: float

    @property
    def resolved(self) -> NDArray[np.bool_]:
        return np.asarray(self.sigma_dph_per_cpm < self.prior_dph_per_cpm)

    def offset_dps(self, rates_c_per_min: FloatArray) -> FloatArray:
        """Gyro offset (N×3, °/s) the thermal rate adds to windows with these temperature rates."""
        return np.outer(rates_c_per_min, self.applied_dph_per_cpm) / _DPH_PER_DPS

    def covariance_dps2(self, rates_c_per_min: FloatArray, axis: int) -> FloatArray:
        """Covariance (°/s)² the correction's uncertainty adds to one axis's window means."""
        sigma_dps = self.applied_sigma_dph_per_cpm[axis] / _DPH_PER_DPS
        return np.asarray(sigma_dps**2 * np.outer(rates_c_per_min, rates_c_per_min))

    def findings(self) -> list[str]:
        out = []
        prior_dph_per_cpm = self.prior_dph_per_cpm
        for axis in range(3):
            sigma = float(self.sigma_dph_per_cpm[axis])
            if not sigma < prior_dph_per_cpm:
                shown = "no usable trace" if not math.isfinite(sigma) else f"σ {sigma:.2g}"
                out.append(
                    f"gyro thermal rate {_AXES[axis]}: not resolved ({shown}, the range that matters is "
                    f"±{prior_dph_per_cpm:g} °/h per °C/min); σ of the bias carries that range"
                )
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "window_rates_c_per_min": dict(self.window_rates_c_per_min),
            "coefficient_dph_per_cpm": _json_list(self.coefficient_dph_per_cpm),
            "sigma_dph_per_cpm": _json_list(self.sigma_dph_per_cpm),
            "applied_dph_per_cpm": _json_list(self.applied_dph_per_cpm),
            "applied_sigma_dph_per_cpm": _json_list(self.applied_sigma_dph_per_cpm),
            "blocks": self.blocks,
            "prior_dph_per_cpm": self.prior_dph_per_cpm,
        }


def _json_list(values: FloatArray) -> list[float | None]:
    return [float(v) if math.isfinite(float(v)) else None for v in values]


def _temperature_seconds(segments: Sequence[Segment]) -> tuple[FloatArray, FloatArray]:
    """The point's IMU temperature as one-second means (s since the epoch, °C): the samples of its rate and
    static segments and the seconds of its traces, a second seen in both taken from the samples."""
    times: list[NDArray[np.int64]] = []
    temps: list[FloatArray] = []
    for segment in segments:
        if len(segment.imu):
            second = segment.imu.t_ns // NS_PER_S
            unique, inverse = np.unique(second, return_inverse=True)
            times.append(unique)
            temps.append(np.bincount(inverse, segment.imu.temperature_c) / np.bincount(inverse))
    for segment in segments:
        if len(segment.trace):
            times.append(segment.trace.t_ns // NS_PER_S)
            temps.append(segment.trace.temperature_c)
    if not times:
        return np.zeros(0), np.zeros(0)
    all_t, all_temp = np.concatenate(times), np.concatenate(temps)
    unique, first = np.unique(all_t, return_index=True)
    finite = np.isfinite(all_temp[first])
    return (unique[finite] + 0.5).astype(np.float64), all_temp[first][finite]


def window_temperature_rate_c_per_min(
    t_s: FloatArray, temperature_c: FloatArray, mean: SegmentMean, span_s: float
) -> float:
    """Least-squares slope of the IMU temperature against time (°C/min) over the window, widened to at
    least ``span_s`` about its centre: a readout in 0.01 °C steps shows no slope over a few seconds."""
    start_s, end_s = mean.window_start_ns / NS_PER_S, mean.window_end_ns / NS_PER_S
    half_s = max(end_s - start_s, span_s) / 2.0
    centre_s = (start_s + end_s) / 2.0
    lo, hi = np.searchsorted(t_s, [centre_s - half_s, centre_s + half_s])
    t, temp = t_s[lo:hi] - centre_s, temperature_c[lo:hi]
    if t.size < 2:
        return 0.0
    t = t - t.mean()
    denominator = float(t @ t)
    if denominator == 0.0:
        return 0.0
    return float(t @ (temp - temp.mean())) / denominator * _S_PER_MIN


@dataclass(frozen=True)
class _Blocks:
    """Block means of one trace segment: start/end (s from the campaign's first trace), gyro (°/h)."""

    start_s: FloatArray
    end_s: FloatArray
    gyro_dph: FloatArray
    temperature_c: FloatArray
    rate_c_per_min: FloatArray
    white_dph2: FloatArray


def _usable_seconds(segment: Segment, settings: ThermalRateSettings) -> TraceArrays:
    trace = segment.trace
    up = up_in_body(segment.record.pose)
    norm = np.linalg.norm(trace.accel_g, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cosine = (trace.accel_g @ up) / norm
    still = np.isfinite(cosine) & (cosine >= math.cos(math.radians(settings.pose_tolerance_deg)))
    still &= np.isfinite(trace.gyro_dps).all(axis=1) & np.isfinite(trace.temperature_c)
    moved = np.flatnonzero(~still)
    first_ns = (
        int(trace.t_ns[moved[-1]]) + NS_PER_S + round(settings.after_motion_s * NS_PER_S)
        if moved.size
        else int(trace.t_ns[0])
        if len(trace)
        else 0
    )
    keep = still & (trace.t_ns >= first_ns)
    return TraceArrays(
        trace.t_ns[keep], trace.gyro_dps[keep], trace.accel_g[keep], trace.temperature_c[keep], trace.n[keep]
    )


def _blocks(
    seconds: TraceArrays, reference_ns: int, point_c: float, settings: ThermalRateSettings
) -> _Blocks | None:
    near = np.abs(seconds.temperature_c - point_c) <= settings.temperature_halfwidth_c
    t_ns, gyro, temp = seconds.t_ns[near], seconds.gyro_dps[near] * _DPH_PER_DPS, seconds.temperature_c[near]
    if t_ns.size < 2:
        return None
    block_ns = round(settings.block_s * NS_PER_S)
    index = (t_ns - t_ns[0]) // block_ns
    # White noise of a one-second mean from first differences of consecutive seconds (slow terms cancel).
    consecutive = np.diff(t_ns) == NS_PER_S
    if np.count_nonzero(consecutive) < 2:
        return None
    white_per_s = np.mean(np.diff(gyro, axis=0)[consecutive] ** 2, axis=0) / 2.0
    rows: list[tuple[float, float, FloatArray, float, float, FloatArray]] = []
    need = settings.min_block_fill * settings.block_s
    for b in np.unique(index):
        members = np.flatnonzero(index == b)
        if members.size < max(need, 2):
            continue
        first, last = members[0], members[-1]
        span_s = (t_ns[last] - t_ns[first]) / NS_PER_S
        rows.append(
            (
                (t_ns[first] - reference_ns) / NS_PER_S,
                (t_ns[last] - reference_ns) / NS_PER_S + 1.0,
                gyro[members].mean(axis=0),
                float(temp[members].mean()),
                float(temp[last] - temp[first]) / span_s * _S_PER_MIN,
                white_per_s / members.size,
            )
        )
    if len(rows) < 2:
        return None
    return _Blocks(
        np.array([r[0] for r in rows]),
        np.array([r[1] for r in rows]),
        np.array([r[2] for r in rows]),
        np.array([r[3] for r in rows]),
        np.array([r[4] for r in rows]),
        np.array([r[5] for r in rows]),
    )


def estimate_thermal_rate(
    trace_segments: Sequence[Segment],
    window_rates_c_per_min: dict[str, float],
    point_c: float,
    *,
    bias_instability_dph: FloatArray,
    bias_instability_band_s: tuple[float, float],
    settings: ThermalRateSettings,
) -> ThermalRate:
    """The point's coefficient from its soak/settle traces (any order; sorted here so that the engine and a
    refit from files agree)."""
    ordered = sorted(
        (
            s
            for s in trace_segments
            if s.record.kind in TRACE_KINDS and s.record.pose in POSES and len(s.trace)
        ),
        key=lambda s: (s.record.start_ns, s.record.segment_id),
    )
    reference_ns = int(ordered[0].trace.t_ns[0]) if ordered else 0
    groups = [
        b
        for s in ordered
        if math.isfinite(point_c)
        and (b := _blocks(_usable_seconds(s, settings), reference_ns, point_c, settings)) is not None
    ]
    coefficient = np.full(3, np.nan)
    sigma = np.full(3, np.nan)
    slope = np.full(3, np.nan)
    blocks = sum(g.start_s.size for g in groups)
    if groups:
        n_groups = len(groups)
        intercepts = np.zeros((blocks, n_groups))
        row = 0
        for g, group in enumerate(groups):
            intercepts[row : row + group.start_s.size, g] = 1.0
            row += group.start_s.size
        temperature = np.concatenate([g.temperature_c for g in groups]) - point_c
        rate = np.concatenate([g.rate_c_per_min for g in groups])
        design = np.column_stack([intercepts, temperature, rate])
        kernel = window_mean_covariance(
            np.concatenate([g.start_s for g in groups]),
            np.concatenate([g.end_s for g in groups]),
            bias_instability_band_s,
        )
        gyro = np.concatenate([g.gyro_dph for g in groups])
        white = np.concatenate([g.white_dph2 for g in groups])
        for axis in range(3):
            # The bias instability the point's rate windows measured for this axis (docs/fitter.md, §2).
            drift = kernel * bias_instability_dph[axis] ** 2
            estimate = _gls(design, gyro[:, axis], np.diag(white[:, axis]) + drift)
            if estimate is not None:
                slope[axis], coefficient[axis] = estimate[0][-2], estimate[0][-1]
                sigma[axis] = estimate[1]
    # The estimate combined with the prior 0 ± prior (precision-weighted); a prior of 0 turns it off.
    prior_var = settings.prior_dph_per_cpm**2
    measured = np.isfinite(sigma)
    data_var = np.where(measured, sigma, 1.0) ** 2
    gain = np.where(measured, prior_var / (prior_var + data_var), 0.0) if prior_var > 0 else np.zeros(3)
    applied_var = np.where(measured, gain * data_var, prior_var)
    applied = gain * np.where(measured, coefficient, 0.0)
    return ThermalRate(
        coefficient,
        sigma,
        slope,
        applied,
        np.sqrt(applied_var),
        blocks,
        window_rates_c_per_min,
        settings.prior_dph_per_cpm,
    )


def _gls(design: FloatArray, observed: FloatArray, cov: FloatArray) -> tuple[FloatArray, float] | None:
    """GLS solution and the σ of the last parameter, or None when the design does not determine it."""
    n_rows, n_params = design.shape
    if n_rows <= n_params:
        return None
    chol = np.linalg.cholesky(cov)
    white_design = np.linalg.solve(chol, design)
    white_observed = np.linalg.solve(chol, observed)
    scale = np.linalg.norm(white_design, axis=0)
    if np.any(scale == 0.0):
        return None
    singular = np.linalg.svd(white_design / scale, compute_uv=False)
    if singular[-1] < 1e-9 * singular[0]:
        return None
    solution, *_ = np.linalg.lstsq(white_design, white_observed, rcond=None)
    normal_inv = np.linalg.inv(white_design.T @ white_design)
    residual = white_observed - white_design @ solution
    dof = n_rows - n_params
    # The block model is only an approximation (bias curvature, Ṫ from end points): a residual larger than
    # the noise says so, and widens σ rather than being ignored.
    inflation = max(1.0, float(residual @ residual) / dof)
    return solution, math.sqrt(float(normal_inv[-1, -1]) * inflation)


def thermal_rate_for_point(
    segments: Sequence[Segment],
    means: Sequence[SegmentMean],
    *,
    bias_instability_dph: FloatArray,
    bias_instability_band_s: tuple[float, float],
    settings: ThermalRateSettings,
) -> ThermalRate:
    """The windows' temperature rates and the coefficient near the point's mean window temperature."""
    # Per pose: the span about a pose's last window must not reach into the next flip's door opening.
    series = {
        pose: _temperature_seconds([s for s in segments if s.record.pose == pose])
        for pose in {m.record.pose for m in means}
    }
    rates = {
        m.record.segment_id: window_temperature_rate_c_per_min(
            *series[m.record.pose], m, settings.rate_span_s
        )
        for m in means
    }
    weights = np.array([m.n_samples for m in means], dtype=np.float64)
    point_c = (
        float(np.sum(weights * np.array([m.temperature_c for m in means])) / np.sum(weights))
        if means
        else math.nan
    )
    return estimate_thermal_rate(
        [s for s in segments if s.record.kind in TRACE_KINDS],
        rates,
        point_c,
        bias_instability_dph=bias_instability_dph,
        bias_instability_band_s=bias_instability_band_s,
        settings=settings,
    )
