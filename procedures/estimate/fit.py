"""The point fitter: one temperature point's segments → coefficients with 1σ and quality (docs/fitter.md).

Segment means (``procedures.estimate.windows``) feed three generalised least-squares problems, their noise the
within-window white noise plus the bias-instability drift between windows (``procedures.estimate.drift``):

- gyro, per channel i over the rate segments:
  ``ḡ_i = D_i + K_i w_i + Σ_j P_ij w_j (+ α_i |u_i| + β_i u_i|u_i|/100)``, ``w`` the body input
  (measured table rate plus the vertical Earth rate), ``P = K·E``,
  ``α = K·asym/2`` when the channel saw rates of both signs on its axis, ``β = K·nonlin`` when it saw at
  least two rate magnitudes there;
- accelerometers over the static holds: ``ā = A0 + g·S·n + g·tilt(θ)``, ``S = Ka·(I + M)``, ``n`` the up
  direction in body axes and two nuisance parameters for the table-axis tilt seen at table angle θ;
- lever arm over the rotating segments: their accelerometer means minus the static model of the same pose
  are ``−(Ω²/g₀)·S·(I − n nᵀ)·ρ`` (generalised least squares, the static model's covariance included).

A parameter in the null space of its design is refused: ``null`` and named in ``unobservable``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from procedures.estimate.drift import window_mean_covariance
from procedures.estimate.earth import (
    EARTH_RATE_DPS,
    G0_MPS2,
    body_to_table,
    horizontal_earth_rate_dps,
    pose_from_up,
    up_in_body,
    vertical_earth_rate_dps,
)
from procedures.estimate.segment import Segment, StationInfo
from procedures.estimate.thermal_rate import ThermalRate, ThermalRateSettings, thermal_rate_for_point
from procedures.estimate.variance import (
    ChannelModel,
    ComponentEstimate,
    estimate_components,
    estimate_components_without_data,
)
from procedures.estimate.windows import (
    SegmentMean,
    WindowError,
    WindowSettings,
    segment_mean,
    with_long_run_variance,
)

FloatArray = NDArray[np.float64]

_AXES = "xyz"
_DPH_PER_DPS = 3600.0
_PPM = 1e6
_UG_PER_G = 1e6
_URAD_PER_RAD = 1e6
# A design direction whose singular value (columns scaled to unit norm) is below this fraction of the
# largest is treated as not determined by the data.
_RANK_TOLERANCE = 1e-9


class FitError(ValueError):
    """Input the fitter cannot use (segments of another point, unknown pose)."""


@dataclass(frozen=True)
class FitOptions:
    """Fitter settings. The bias instabilities are optional priors (docs/fitter.md, §2): ``None`` uses the
    value each point's data give."""

    gyro_bias_instability_dph: float | None = None
    accel_bias_instability_ug: float | None = None
    windows: WindowSettings = field(default_factory=WindowSettings)
    # Rates whose magnitudes differ by less than this fraction are one magnitude.
    rate_magnitude_tolerance_rel: float = 0.05
    # False-alarm probability of each statistical check on honest data.
    false_alarm_per_check: float = 1e-3
    # Allowance on the 1/rev amplitude ratio for what it does not model (uncalibrated misalignment mixes
    # the other horizontal axis in, ~E).
    earth_rate_tolerance_rel: float = 0.01
    pose_tolerance_deg: float = 10.0
    temperature_span_limit_c: float = 1.0
    # Correlation-time band of the bias-instability model (procedures.estimate.drift): beyond a campaign's
    # length, since a 1/f bias keeps its power at periods longer than any record (docs/fitter.md, §2).
    bias_instability_band_s: tuple[float, float] = (2.0, 2.0e5)
    # What the model itself resolves (docs/fitter.md, §5: the table tilt's second-order terms): added to
    # every window mean's variance, so noise-free data do not fail the χ² checks on that residue.
    model_resolution_dph: float = 1e-3
    model_resolution_ug: float = 1e-2
    # One bias instability for a sensor's three axes unless a likelihood-ratio test rejects that at this
    # probability (docs/fitter.md, §2).
    axis_homogeneity_probability: float = 0.05
    thermal_rate: ThermalRateSettings = field(default_factory=ThermalRateSettings)


@dataclass(frozen=True)
class GyroCoefficients:
    """Gyro coefficients in reported units; NaN marks a value that is not determined."""

    bias_dph: FloatArray
    scale_factor_ppm: FloatArray
    misalignment_urad: FloatArray
    asymmetry_ppm: FloatArray
    nonlinearity_ppm: FloatArray

    def to_json(self) -> dict[str, Any]:
        return {
            "bias_dph": _json_list(self.bias_dph),
            "scale_factor_ppm": _json_list(self.scale_factor_ppm),
            "misalignment_urad": _json_matrix(self.misalignment_urad),
            "asymmetry_ppm": _json_list_or_null(self.asymmetry_ppm),
            "nonlinearity_ppm": _json_list_or_null(self.nonlinearity_ppm),
        }


@dataclass(frozen=True)
class AccelCoefficients:
    """Accelerometer coefficients in reported units; NaN marks a value that is not determined."""

    bias_ug: FloatArray
    scale_factor_ppm: FloatArray
    misalignment_urad: FloatArray

    def to_json(self) -> dict[str, Any]:
        return {
            "bias_ug": _json_list(self.bias_ug),
            "scale_factor_ppm": _json_list(self.scale_factor_ppm),
            "misalignment_urad": _json_matrix(self.misalignment_urad),
        }


@dataclass(frozen=True)
class QualityCheck:
    """One check: ``value`` against ``limit`` (the check's own sense of pass is in ``passed``)."""

    value: float
    limit: float
    passed: bool
    # Degrees of freedom of a χ² check (not part of the JSON object).
    dof: int | None = None

    def to_json(self) -> dict[str, Any]:
        return {"value": _json_float(self.value), "limit": _json_float(self.limit), "pass": self.passed}


@dataclass(frozen=True)
class SensorNoise:
    """One sensor's noise at a point: white density from the windows, bias instability from the fit.

    ``white`` is the pooled long-run variance per sample (value units²), ``interval_s`` the sample
    interval; ``drift`` the REML outcome in (value units)² per unit kernel; ``unit`` converts a value unit
    to the reported one (3600 for °/s → °/h, 1e6 for g → µg); ``white_factor`` converts √(white·Δt) to
    the reported density.
    """

    white: FloatArray
    interval_s: float
    drift: ComponentEstimate
    unit: float
    white_factor: float
    prior: float | None

    def to_json(self, density: str, instability: str) -> dict[str, Any]:
        d = self.drift
        upper = np.sqrt(d.upper) * self.unit
        return {
            density: _json_list(np.sqrt(self.white * self.interval_s) * self.white_factor),
            instability: _json_list(np.sqrt(d.used) * self.unit),
            f"{instability}_measured": _json_list(np.sqrt(np.maximum(d.measured, 0.0)) * self.unit),
            f"{instability}_upper": _json_list(upper),
            f"{instability}_prior": None if self.prior is None else float(self.prior),
            "source": d.source,
            "axes_pooled": d.pooled,
        }


@dataclass(frozen=True)
class PointNoise:
    gyro: SensorNoise
    accel: SensorNoise

    def to_json(self) -> dict[str, Any]:
        return {
            "gyro": self.gyro.to_json("arw_deg_rthr", "bias_instability_dph"),
            "accel": self.accel.to_json("vrw_mps_rthr", "bias_instability_ug"),
        }


@dataclass(frozen=True)
class PointResult:
    """One temperature point's result; :meth:`to_json` is the point object of ``calibration.json``."""

    index: int
    setpoint_c: float
    imu_temperature_c: float
    validation: bool
    gyro: GyroCoefficients
    accel: AccelCoefficients
    lever_arm_m: FloatArray
    gyro_sigma: GyroCoefficients
    accel_sigma: AccelCoefficients
    lever_arm_sigma_m: FloatArray
    unobservable: tuple[str, ...]
    checks: dict[str, QualityCheck]
    noise: PointNoise
    findings: tuple[str, ...] = ()
    segment_means: tuple[SegmentMean, ...] = field(default=(), repr=False)
    thermal_rate: ThermalRate | None = None

    @property
    def passed(self) -> bool:
        return all(check.passed for check in self.checks.values())

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "setpoint_c": float(self.setpoint_c),
            "imu_temperature_c": _json_float(self.imu_temperature_c),
            "validation": self.validation,
            "gyro": self.gyro.to_json(),
            "accel": self.accel.to_json(),
            "lever_arm_m": _json_list_or_null(self.lever_arm_m),
            "sigma": {
                "gyro": self.gyro_sigma.to_json(),
                "accel": self.accel_sigma.to_json(),
                "lever_arm_m": _json_list_or_null(self.lever_arm_sigma_m),
            },
            "unobservable": list(self.unobservable),
            "noise": self.noise.to_json(),
            "quality": {
                "checks": {name: check.to_json() for name, check in self.checks.items()},
                "pass": self.passed,
            },
            "thermal_rate": None if self.thermal_rate is None else self.thermal_rate.to_json(),
        }


def _json_float(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _json_list(values: FloatArray) -> list[float | None]:
    return [_json_float(float(v)) for v in values]


def _json_list_or_null(values: FloatArray) -> list[float | None] | None:
    return None if not np.isfinite(values).any() else _json_list(values)


def _json_matrix(values: FloatArray) -> list[list[float | None]]:
    return [_json_list(row) for row in values]


@dataclass(frozen=True)
class _Solution:
    """A generalised least-squares solution; parameters outside the design's row space are NaN in ``x``.

    ``x_min_norm`` is the minimum-norm solution (``operator @ observed``), right for every estimable
    combination of the parameters.
    """

    x: FloatArray
    x_min_norm: FloatArray
    cov: FloatArray
    operator: FloatArray
    estimable: NDArray[np.bool_]
    chi2: float
    dof: int
    row_space: FloatArray
    column_scale: FloatArray

    def is_estimable(self, combination: FloatArray) -> bool:
        """Whether ``combination · x`` is determined by the data (orthogonal to the null space)."""
        scaled = combination / self.column_scale
        norm = float(np.linalg.norm(scaled))
        if norm == 0.0:
            return True
        residual = scaled - self.row_space.T @ (self.row_space @ scaled)
        return float(np.linalg.norm(residual)) <= 1e-6 * norm


def _solve_gls(design: FloatArray, observed: FloatArray, noise_cov: FloatArray) -> _Solution:
    """Generalised least squares: whitened by the noise covariance's Cholesky factor, then an SVD of the
    column-scaled design; directions below the rank tolerance form the null space."""
    n_rows, n_params = design.shape
    if n_rows == 0:
        nan = np.full(n_params, np.nan)
        return _Solution(
            nan,
            np.zeros(n_params),
            np.full((n_params, n_params), np.nan),
            np.zeros((n_params, 0)),
            np.zeros(n_params, dtype=bool),
            0.0,
            0,
            np.zeros((0, n_params)),
            np.ones(n_params),
        )
    chol = np.linalg.cholesky(noise_cov)
    whiten = np.linalg.solve(chol, np.eye(n_rows))
    white_design = whiten @ design
    scale = np.linalg.norm(white_design, axis=0)
    scale[scale == 0.0] = 1.0
    u, s, vt = np.linalg.svd(white_design / scale, full_matrices=False)
    keep = s > _RANK_TOLERANCE * s[0] if s[0] > 0.0 else np.zeros_like(s, dtype=bool)
    vk, uk, sk = vt[keep], u[:, keep], s[keep]
    operator = ((vk.T / sk) @ uk.T @ whiten) / scale[:, None]
    x_min_norm = operator @ observed
    cov = ((vk.T / sk**2) @ vk) / np.outer(scale, scale)
    estimable = np.einsum("ij,ij->j", vk, vk) >= 1.0 - 1e-8
    white_residual = whiten @ (observed - design @ x_min_norm)
    x = x_min_norm.copy()
    x[~estimable] = np.nan
    cov[~estimable, :] = np.nan
    cov[:, ~estimable] = np.nan
    rank = int(np.count_nonzero(keep))
    return _Solution(
        x,
        x_min_norm,
        cov,
        operator,
        estimable,
        float(white_residual @ white_residual),
        n_rows - rank,
        vk,
        scale,
    )


def _ratio(
    numerator: int, denominator: int, x: FloatArray, cov: FloatArray, factor: float
) -> tuple[float, float]:
    """``factor · x[num]/x[den]`` and its 1σ from the joint covariance."""
    num, den = x[numerator], x[denominator]
    value = factor * num / den
    jac = np.array([1.0 / den, -num / den**2])
    idx = [numerator, denominator]
    var = float(jac @ cov[np.ix_(idx, idx)] @ jac)
    return value, factor * math.sqrt(max(var, 0.0))


def _input_body(pose: str, table_rate_dps: float) -> FloatArray:
    """The rate along the table axis in body axes for ``pose``."""
    return body_to_table(pose).T @ np.array([0.0, 0.0, table_rate_dps])


def _magnitude_count(magnitudes: FloatArray, tolerance_rel: float) -> int:
    if magnitudes.size == 0:
        return 0
    ordered = np.sort(magnitudes)
    return 1 + int(np.count_nonzero(ordered[1:] > ordered[:-1] * (1.0 + tolerance_rel)))


def _drift_kernel(means: Sequence[SegmentMean], band_s: tuple[float, float]) -> FloatArray:
    """Bias-instability covariance between the segment means per unit B² (the floor of docs/fitter.md, §2)."""
    if not means:
        return np.zeros((0, 0))
    reference_ns = min(m.window_start_ns for m in means)
    start = np.array([(m.window_start_ns - reference_ns) / 1e9 for m in means])
    end = np.array([(m.window_end_ns - reference_ns) / 1e9 for m in means])
    return window_mean_covariance(start, end, band_s)


@dataclass(frozen=True)
class _GyroFit:
    coefficients: GyroCoefficients
    sigma: GyroCoefficients
    scale_factor: FloatArray  # K (NaN where not determined)
    chi2: float
    dof: int
    drift: ComponentEstimate
    thermal: ThermalRate


def _variance_components(
    models: Sequence[ChannelModel], prior: float | None, options: FitOptions
) -> ComponentEstimate:
    return estimate_components(
        models,
        prior,
        homogeneity_probability=options.axis_homogeneity_probability,
        false_alarm=options.false_alarm_per_check,
    )


def _gyro_drift(
    designs: Sequence[FloatArray],
    observed: FloatArray,
    white: FloatArray,
    kernel: FloatArray,
    prior_dph: float | None,
    options: FitOptions,
) -> ComponentEstimate:
    """The three gyro channels' bias-instability variances, (°/s)² per unit kernel, by REML over each
    channel's own fit."""
    if observed.shape[0] == 0:
        return estimate_components_without_data(3, None if prior_dph is None else 0.0)
    models = [ChannelModel(designs[c], observed[:, c], white[:, c], kernel) for c in range(3)]
    prior = None if prior_dph is None else (prior_dph / _DPH_PER_DPS) ** 2
    return _variance_components(models, prior, options)


def _fit_gyro(
    rate_means: Sequence[SegmentMean],
    station: StationInfo,
    options: FitOptions,
    thermal_for: Callable[[FloatArray], ThermalRate],
) -> _GyroFit:
    vertical_dps = vertical_earth_rate_dps(station.latitude_deg)
    n = len(rate_means)
    inputs = np.array([_input_body(m.record.pose, m.rate_dps + vertical_dps) for m in rate_means]).reshape(
        -1, 3
    )
    observed = np.array([m.gyro_dps for m in rate_means]).reshape(-1, 3)
    white = np.array([m.gyro_var for m in rate_means]).reshape(-1, 3)
    # The measured table rate is the regressor; its error enters each axis as the table axis's share of it.
    if any(m.rate_var for m in rate_means):
        white = white + np.array([m.rate_var * _input_body(m.record.pose, 1.0) ** 2 for m in rate_means])
    kernel = _drift_kernel(rate_means, options.bias_instability_band_s)
    prior = options.gyro_bias_instability_dph
    drift: ComponentEstimate | None = None
    thermal: ThermalRate | None = None

    # Rates of both signs on an axis give K₊ and K₋, the bias coming from the poses where the axis sees
    # no rate: asymmetry needs one magnitude. Only a second magnitude separates the nonlinearity from K.
    asymmetric, nonlinear = [], []
    for axis in range(3):
        on_axis = np.abs(inputs[:, axis]) > 0.5 * np.linalg.norm(inputs, axis=1)
        seen = inputs[on_axis, axis]
        asymmetric.append(bool(np.any(seen > 0) and np.any(seen < 0)))
        nonlinear.append(_magnitude_count(np.abs(seen), options.rate_magnitude_tolerance_rel) >= 2)

    misalignment = np.zeros((3, 3))
    solutions: list[_Solution] = []
    # The asymmetry and nonlinearity regressors act on u = (I + E)·w, which needs E: a second pass with
    # the first pass's E converges (E ~ 1e-3, the terms it moves are second order).
    for _ in range(2 if any(asymmetric) or any(nonlinear) else 1):
        solutions = []
        u = inputs @ (np.eye(3) + misalignment).T
        designs = []
        for axis in range(3):
            columns = [np.ones(n), inputs[:, 0], inputs[:, 1], inputs[:, 2]]
            on = u[:, axis]
            if asymmetric[axis]:
                columns.append(np.abs(on))
            if nonlinear[axis]:
                columns.append(on * np.abs(on) / 100.0)
            designs.append(np.column_stack(columns))
        if drift is None:
            # The variance components from the first pass's designs: the second pass moves the
            # asymmetry and nonlinear columns at second order only. The thermal-rate estimate needs the
            # measured bias instability for its own blocks' covariance, so it comes after it.
            drift = _gyro_drift(designs, observed, white, kernel, prior, options)
            thermal = thermal_for(np.sqrt(drift.used) * _DPH_PER_DPS)
            temperature_rates = np.array(
                [thermal.window_rates_c_per_min[m.record.segment_id] for m in rate_means]
            )
            # Thermal-rate hook (procedures.estimate.thermal_rate): each window corrected by −c·Ṫ, c's σ
            # a fully correlated term of the covariance.
            corrected = observed - thermal.offset_dps(temperature_rates)
            covariances = [
                np.diag(white[:, axis])
                + drift.used[axis] * kernel
                + thermal.covariance_dps2(temperature_rates, axis)
                for axis in range(3)
            ]
        for axis, design in enumerate(designs):
            solutions.append(_solve_gls(design, corrected[:, axis], covariances[axis]))
        for i in range(3):
            for j in range(3):
                if j != i:
                    e_ij = solutions[i].x[1 + j] / solutions[i].x[1 + i]
                    misalignment[i, j] = e_ij if math.isfinite(e_ij) else 0.0

    names = ("bias", "sf", "asym", "nonlin")
    value = {name: np.full(3, np.nan) for name in names}
    sigma = {name: np.full(3, np.nan) for name in names}
    mis_value, mis_sigma = np.full((3, 3), np.nan), np.full((3, 3), np.nan)
    np.fill_diagonal(mis_value, 0.0)
    np.fill_diagonal(mis_sigma, 0.0)
    chi2, dof = 0.0, 0
    for i, sol in enumerate(solutions):
        x, cov = sol.x, sol.cov
        chi2 += sol.chi2
        dof += sol.dof
        k_index = 1 + i
        value["bias"][i] = x[0] * _DPH_PER_DPS
        sigma["bias"][i] = math.sqrt(cov[0, 0]) * _DPH_PER_DPS
        value["sf"][i] = (x[k_index] - 1.0) * _PPM
        sigma["sf"][i] = math.sqrt(cov[k_index, k_index]) * _PPM
        for j in range(3):
            if j != i:
                mis_value[i, j], mis_sigma[i, j] = _ratio(1 + j, k_index, x, cov, _URAD_PER_RAD)
        extra = 4  # the first column after D and the three inputs
        if asymmetric[i]:
            value["asym"][i], sigma["asym"][i] = _ratio(extra, k_index, x, cov, 2.0 * _PPM)
            extra += 1
        if nonlinear[i]:
            value["nonlin"][i], sigma["nonlin"][i] = _ratio(extra, k_index, x, cov, _PPM)
    # The pass loop runs at least once, and its first pass sets both.
    assert drift is not None and thermal is not None
    return _GyroFit(
        GyroCoefficients(value["bias"], value["sf"], mis_value, value["asym"], value["nonlin"]),
        GyroCoefficients(sigma["bias"], sigma["sf"], mis_sigma, sigma["asym"], sigma["nonlin"]),
        1.0 + value["sf"] / _PPM,
        chi2,
        dof,
        drift,
        thermal,
    )


_ACCEL_PARAMS = 14  # A0 (3), S = Ka·(I+M) row-major (9), table-axis tilt (2)


def _scale_index(i: int, j: int) -> int:
    return 3 + 3 * i + j


def _static_row(pose: str, channel: int, gravity_g: float) -> FloatArray:
    """The tilt-free static model of one channel: coefficients of A0 and S."""
    row = np.zeros(_ACCEL_PARAMS)
    row[channel] = 1.0
    up = up_in_body(pose)
    for j in range(3):
        row[_scale_index(channel, j)] = gravity_g * up[j]
    return row


def _accel_noise(means: Sequence[SegmentMean], options: FitOptions, drift: FloatArray) -> FloatArray:
    """Covariance of the stacked rows (mean-major, 3 channels each): white + drift, channels independent,
    ``drift`` the three channels' bias-instability variances (g² per unit kernel)."""
    kernel = _drift_kernel(means, options.bias_instability_band_s)
    white = np.array([m.accel_var for m in means]).reshape(-1)
    return np.asarray(np.kron(kernel, np.diag(drift)) + np.diag(white), dtype=np.float64)


def _accel_drift(
    static_means: Sequence[SegmentMean],
    rate_means: Sequence[SegmentMean],
    static_rows: FloatArray,
    gravity_g: float,
    options: FitOptions,
) -> ComponentEstimate:
    """The accelerometers' bias-instability variances by REML over the static and the rotating means
    together: a rotating mean is the static model of its pose plus the centripetal term in the lever arm
    (S ≈ I there: REML needs only the column space). Rows are mean-major, three channels each."""
    prior_ug = options.accel_bias_instability_ug
    prior = None if prior_ug is None else (prior_ug / _UG_PER_G) ** 2
    means = [*static_means, *rate_means]
    if not means:
        return estimate_components_without_data(3, prior)
    rows = [np.hstack((static_rows, np.zeros((static_rows.shape[0], 3))))]
    for mean in rate_means:
        up = up_in_body(mean.record.pose)
        centripetal = -(math.radians(mean.rate_dps) ** 2 / G0_MPS2) * (np.eye(3) - np.outer(up, up))
        for channel in range(3):
            row = np.zeros(_ACCEL_PARAMS + 3)
            row[:_ACCEL_PARAMS] = _static_row(mean.record.pose, channel, gravity_g)
            row[_ACCEL_PARAMS:] = centripetal[channel]
            rows.append(row[None, :])
    design = np.vstack(rows)
    observed = np.array([m.accel_g for m in means])
    white = np.array([m.accel_var for m in means])
    kernel = _drift_kernel(means, options.bias_instability_band_s)
    models = [ChannelModel(design[c::3], observed[:, c], white[:, c], kernel) for c in range(3)]
    return _variance_components(models, prior, options)


@dataclass(frozen=True)
class _AccelFit:
    coefficients: AccelCoefficients
    sigma: AccelCoefficients
    solution: _Solution
    drift: ComponentEstimate


def _fit_accel(
    static_means: Sequence[SegmentMean],
    rate_means: Sequence[SegmentMean],
    gravity_g: float,
    options: FitOptions,
) -> _AccelFit:
    rows = []
    for mean in static_means:
        table_to_body = body_to_table(mean.record.pose).T
        theta = math.radians(mean.angle_deg)
        # A tilt fixed on Earth appears in the table frame rotated by −θ; its two components in the table
        # frame at angle 0 are the nuisance parameters.
        tilt_a = table_to_body @ np.array([math.cos(theta), -math.sin(theta), 0.0])
        tilt_b = table_to_body @ np.array([math.sin(theta), math.cos(theta), 0.0])
        for channel in range(3):
            row = _static_row(mean.record.pose, channel, gravity_g)
            row[12] = gravity_g * tilt_a[channel]
            row[13] = gravity_g * tilt_b[channel]
            rows.append(row)
    observed = np.array([m.accel_g for m in static_means]).reshape(-1)
    design = np.array(rows).reshape(-1, _ACCEL_PARAMS)
    drift = _accel_drift(static_means, rate_means, design, gravity_g, options)
    sol = _solve_gls(design, observed, _accel_noise(static_means, options, drift.used))
    x, cov = sol.x, sol.cov
    bias, bias_sigma = x[:3] * _UG_PER_G, np.sqrt(np.diag(cov)[:3]) * _UG_PER_G
    sf, sf_sigma = np.full(3, np.nan), np.full(3, np.nan)
    mis, mis_sigma = np.full((3, 3), np.nan), np.full((3, 3), np.nan)
    np.fill_diagonal(mis, 0.0)
    np.fill_diagonal(mis_sigma, 0.0)
    for i in range(3):
        ii = _scale_index(i, i)
        sf[i] = (x[ii] - 1.0) * _PPM
        sf_sigma[i] = math.sqrt(cov[ii, ii]) * _PPM
        for j in range(3):
            if j != i:
                mis[i, j], mis_sigma[i, j] = _ratio(_scale_index(i, j), ii, x, cov, _URAD_PER_RAD)
    return _AccelFit(
        AccelCoefficients(bias, sf, mis), AccelCoefficients(bias_sigma, sf_sigma, mis_sigma), sol, drift
    )


@dataclass(frozen=True)
class _LeverArmFit:
    lever_arm_m: FloatArray
    sigma_m: FloatArray
    chi2: float
    dof: int


def _fit_lever_arm(
    rate_means: Sequence[SegmentMean],
    static_means: Sequence[SegmentMean],
    accel: _AccelFit,
    gravity_g: float,
    options: FitOptions,
) -> _LeverArmFit:
    """Rotating accelerometer means minus the static model of their pose: −(Ω²/g₀)·S·(I − n nᵀ)·ρ."""
    sol = accel.solution
    scale = np.where(np.isfinite(sol.x[3:12]), sol.x[3:12], np.eye(3).reshape(-1)).reshape(3, 3)
    rows, predictors, design = [], [], []
    for r, mean in enumerate(rate_means):
        up = up_in_body(mean.record.pose)
        omega_rad_s = math.radians(mean.rate_dps)
        centripetal = -(omega_rad_s**2 / G0_MPS2) * scale @ (np.eye(3) - np.outer(up, up))
        for channel in range(3):
            predictor = _static_row(mean.record.pose, channel, gravity_g)
            if sol.is_estimable(predictor):
                rows.append(3 * r + channel)
                predictors.append(predictor)
                design.append(centripetal[channel])
    if not design:
        return _LeverArmFit(np.full(3, np.nan), np.full(3, np.nan), 0.0, 0)
    n_static = 3 * len(static_means)
    joint = _accel_noise([*static_means, *rate_means], options, accel.drift.used)
    chosen = n_static + np.array(rows)
    sigma_ss = joint[:n_static, :n_static]
    sigma_rs = joint[np.ix_(chosen, np.arange(n_static))]
    sigma_rr = joint[np.ix_(chosen, chosen)]
    observed = np.array([m.accel_g for m in rate_means]).reshape(-1)[np.array(rows)]
    # d = y_r − H·L·y_s with L the static fit's operator: its covariance follows from the joint one.
    gain = np.array(predictors) @ sol.operator
    residual = observed - gain @ np.array([m.accel_g for m in static_means]).reshape(-1)
    cross = gain @ sigma_rs.T
    noise = sigma_rr - cross - cross.T + gain @ sigma_ss @ gain.T
    fit = _solve_gls(np.array(design), residual, noise)
    return _LeverArmFit(fit.x, np.sqrt(np.diag(fit.cov)), fit.chi2, fit.dof)


def _chi2_check(chi2: float, dof: int, probability: float) -> QualityCheck:
    limit = float(stats.chi2.ppf(1.0 - probability, dof)) / dof
    value = chi2 / dof
    return QualityCheck(value, limit, value <= limit, dof)


def _earth_rate_check(
    rate_means: Sequence[SegmentMean],
    scale_factor: FloatArray,
    station: StationInfo,
    options: FitOptions,
) -> QualityCheck | None:
    """Horizontal gyros' 1/rev amplitude over K·Ω_e·cos(lat), combined over segments: 1 when right."""
    horizontal_dps = horizontal_earth_rate_dps(station.latitude_deg)
    if horizontal_dps < 1e-3 * EARTH_RATE_DPS:
        return None
    ratios, weights = [], []
    for mean in rate_means:
        vertical_axis = int(np.argmax(np.abs(up_in_body(mean.record.pose))))
        for axis in range(3):
            if axis == vertical_axis:
                continue
            k = scale_factor[axis] if math.isfinite(scale_factor[axis]) else 1.0
            expected = k * horizontal_dps
            c = mean.gyro_harmonic[axis]
            noise_var = float(np.sum(mean.gyro_harmonic_var[axis]))
            # c1² + c2² overestimates the squared amplitude by the noise power: remove it (Rice bias).
            amplitude = math.sqrt(max(float(c @ c) - noise_var, 0.0))
            ratios.append(amplitude / expected)
            weights.append(expected**2 / max(noise_var / 2.0, 1e-30))
    if not ratios:
        return None
    w = np.array(weights)
    ratio = float(np.sum(w * np.array(ratios)) / np.sum(w))
    sigma = 1.0 / math.sqrt(float(np.sum(w)))
    z = float(stats.norm.isf(options.false_alarm_per_check / 2.0))
    limit = z * sigma + options.earth_rate_tolerance_rel
    return QualityCheck(ratio - 1.0, limit, abs(ratio - 1.0) <= limit)


def _pooled(means: Sequence[SegmentMean], options: FitOptions) -> tuple[list[SegmentMean], FloatArray, float]:
    """The means with their variances from the long-run variance pooled per channel over all of them
    (one kind of window of one point: same sensor, same temperature, same motion) plus the model's
    resolution, that variance and the mean sample interval."""
    if not means:
        return [], np.full(6, np.nan), math.nan
    long_run = np.sum([m.noise_sum for m in means], axis=0) / sum(m.noise_count for m in means)
    interval_s = sum(m.duration_s for m in means) / sum(m.n_samples for m in means)
    gyro_floor = (options.model_resolution_dph / _DPH_PER_DPS) ** 2
    accel_floor = (options.model_resolution_ug / _UG_PER_G) ** 2
    pooled = []
    for mean in means:
        m = with_long_run_variance(mean, long_run)
        pooled.append(replace(m, gyro_var=m.gyro_var + gyro_floor, accel_var=m.accel_var + accel_floor))
    return pooled, long_run, interval_s


def _noise_findings(noise: PointNoise) -> list[str]:
    """One line per sensor whose configured bias instability the data reject or cannot check."""
    lines = []
    for name, sensor, unit in (("gyro", noise.gyro, "°/h"), ("accelerometer", noise.accel, "µg")):
        drift, prior = sensor.drift, sensor.prior
        measured = ", ".join(f"{math.sqrt(max(v, 0.0)) * sensor.unit:.3g}" for v in drift.measured)
        if drift.source == "measured_prior_rejected":
            lines.append(
                f"{name} bias instability: this point's data give [{measured}] {unit}, the configured "
                f"{prior:g} {unit} is rejected (likelihood ratio {drift.prior_lr:.1f}); the fit uses the "
                "measured value"
            )
        elif drift.source == "prior_unverified":
            lines.append(
                f"{name} bias instability: the configured {prior:g} {unit} is used unverified: this point's "
                "data cannot tell it from 0"
            )
    return lines


def _names(prefix: str, values: FloatArray) -> list[str]:
    if values.ndim == 1:
        return [f"{prefix}[{i}]" for i in range(values.size) if not math.isfinite(values[i])]
    return [
        f"{prefix}[{i}][{j}]"
        for i in range(values.shape[0])
        for j in range(values.shape[1])
        if i != j and not math.isfinite(values[i, j])
    ]


def fit_point(
    segments: Sequence[Segment],
    station: StationInfo,
    *,
    index: int,
    setpoint_c: float,
    validation: bool = False,
    options: FitOptions = FitOptions(),
) -> PointResult:
    """Fit one temperature point from its ``rate`` and ``static`` segments; the traces of its ``soak`` and
    ``settle`` segments give the thermal-rate coefficient (procedures.estimate.thermal_rate)."""
    settings = options.windows
    means: list[SegmentMean] = []
    findings: list[str] = []
    unusable = 0
    for segment in segments:
        record = segment.record
        if record.point != index:
            raise FitError(f"segment {record.segment_id}: belongs to point {record.point}, not {index}")
        if record.kind not in ("rate", "static"):
            continue
        up_in_body(record.pose)  # rejects an unknown pose with a clear message
        try:
            means.append(segment_mean(segment, settings))
        except WindowError as exc:
            unusable += 1
            findings.append(str(exc))
    rate_means, rate_white, rate_interval_s = _pooled([m for m in means if m.record.kind == "rate"], options)
    static_means, static_white, static_interval_s = _pooled(
        [m for m in means if m.record.kind == "static"], options
    )
    pooled = {"rate": iter(rate_means), "static": iter(static_means)}
    means = [next(pooled[m.record.kind]) for m in means]
    gravity_g = station.gravity_mps2 / G0_MPS2

    def thermal_for(bias_instability_dph: FloatArray) -> ThermalRate:
        return thermal_rate_for_point(
            segments,
            means,
            bias_instability_dph=bias_instability_dph,
            bias_instability_band_s=options.bias_instability_band_s,
            settings=options.thermal_rate,
        )

    gyro = _fit_gyro(rate_means, station, options, thermal_for)
    thermal = gyro.thermal
    findings += thermal.findings()
    accel = _fit_accel(static_means, rate_means, gravity_g, options)
    lever = _fit_lever_arm(rate_means, static_means, accel, gravity_g, options)
    noise = PointNoise(
        SensorNoise(
            rate_white[:3], rate_interval_s, gyro.drift, _DPH_PER_DPS, 60.0, options.gyro_bias_instability_dph
        ),
        SensorNoise(
            static_white[3:],
            static_interval_s,
            accel.drift,
            _UG_PER_G,
            G0_MPS2 * 60.0,
            options.accel_bias_instability_ug,
        ),
    )
    findings += _noise_findings(noise)

    unobservable = (
        _names("gyro.bias_dph", gyro.coefficients.bias_dph)
        + _names("gyro.scale_factor_ppm", gyro.coefficients.scale_factor_ppm)
        + _names("gyro.misalignment_urad", gyro.coefficients.misalignment_urad)
        + _names("accel.bias_ug", accel.coefficients.bias_ug)
        + _names("accel.scale_factor_ppm", accel.coefficients.scale_factor_ppm)
        + _names("accel.misalignment_urad", accel.coefficients.misalignment_urad)
    )
    core_unobservable = len(unobservable)
    unobservable += (
        _names("gyro.asymmetry_ppm", gyro.coefficients.asymmetry_ppm)
        + _names("gyro.nonlinearity_ppm", gyro.coefficients.nonlinearity_ppm)
        + _names("lever_arm_m", lever.lever_arm_m)
    )

    probability = options.false_alarm_per_check
    checks: dict[str, QualityCheck] = {
        "segment_windows": QualityCheck(float(unusable), 0.0, unusable == 0),
        "observability": QualityCheck(float(core_unobservable), 0.0, core_unobservable == 0),
    }
    earth = _earth_rate_check(rate_means, gyro.scale_factor, station, options)
    if earth is not None:
        checks["gyro_earth_rate_1rev"] = earth
    for name, chi2, dof in (
        ("gyro_residual_chi2", gyro.chi2, gyro.dof),
        ("accel_residual_chi2", accel.solution.chi2, accel.solution.dof),
        ("lever_arm_residual_chi2", lever.chi2, lever.dof),
    ):
        if dof > 0:
            checks[name] = _chi2_check(chi2, dof, probability)
    for pose in sorted({m.record.pose for m in means}):
        directions = [m.accel_g / np.linalg.norm(m.accel_g) for m in means if m.record.pose == pose]
        seen = np.mean(directions, axis=0)
        seen /= np.linalg.norm(seen)
        angle_deg = math.degrees(math.acos(min(1.0, float(seen @ up_in_body(pose)))))
        checks[f"pose[{pose}]"] = QualityCheck(
            angle_deg, options.pose_tolerance_deg, angle_deg <= options.pose_tolerance_deg
        )
        if angle_deg > options.pose_tolerance_deg:
            findings.append(f"pose recorded as {pose}, the accelerometers say {pose_from_up(seen)}")
    temperatures = np.array([m.temperature_c for m in means])
    samples = np.array([m.n_samples for m in means], dtype=np.float64)
    if temperatures.size:
        span = float(np.ptp(temperatures))
        checks["temperature_span_c"] = QualityCheck(
            span, options.temperature_span_limit_c, span <= options.temperature_span_limit_c
        )
        imu_temperature_c = float(np.sum(temperatures * samples) / np.sum(samples))
    else:
        imu_temperature_c = math.nan

    return PointResult(
        index=index,
        setpoint_c=setpoint_c,
        imu_temperature_c=imu_temperature_c,
        validation=validation,
        gyro=gyro.coefficients,
        accel=accel.coefficients,
        lever_arm_m=lever.lever_arm_m,
        gyro_sigma=gyro.sigma,
        accel_sigma=accel.sigma,
        lever_arm_sigma_m=lever.sigma_m,
        unobservable=tuple(unobservable),
        checks=checks,
        noise=noise,
        findings=tuple(findings),
        segment_means=tuple(means),
        thermal_rate=thermal,
    )
