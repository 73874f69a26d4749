"""Thermal soak and re-stabilisation criteria (docs/procedure.md, ``soak`` and ``restabilise``).

A point is soaked when, all at once: the chamber air is within ``air_tolerance_c`` of its set point, the
IMU's own temperature has a least-squares slope below ``slope_c_per_min`` over a full sliding window, and
at least ``floor_s`` have passed since the chamber first reached its set point (the IMU's thermal mass
lags the air by tens of minutes, so an air reading alone says little). Re-stabilisation after a flip
uses the slope criterion and a shorter floor counted from the end of the flip. An IMU whose temperature
is too coarse to give a slope (the KVH 1750 reports whole degrees) relies on the air and the floor: see
:func:`slope_is_resolvable`.
Passing the timeout never counts as soaked: the engine pauses and alarms.

In ``adaptive`` mode (:class:`AdaptiveCriteria`) the slope and the fixed floor give way to a prediction:
:func:`fit_approach` fits the IMU temperature since the start of the wait with one time constant (two
when an F-test asks for them), and the wait ends when the bias error the predicted rate and the
predicted change still to come imply is below what the point's accuracy allows. A poor fit falls back to
the fixed criterion. docs/procedure.md derives the thresholds.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize
from scipy.stats import f as f_distribution

NS_PER_S = 1_000_000_000
# The fit's input: means over bins of this length (the slow approach needs no finer step).
FIT_BIN_S = 10.0
# Trial time constants, log-spaced from the air's scale to well past the IMU's: finely for one (its
# grid step, 1.7 %, is below what a wait's data resolve), coarsely for pairs (their count is quadratic).
TAU_GRID_S = np.geomspace(20.0, 20_000.0, 400)
TAU_PAIR_GRID_S = np.geomspace(20.0, 20_000.0, 48)
# A second time constant is kept when the F-test's p-value is below this.
TWO_TAU_P_VALUE = 0.01
# Fewer bins than this give no fit (the adaptive floor normally covers it).
MIN_FIT_BINS = 12
# A fit is poor when its rms residual is above this many times the bin means' own noise.
POOR_FIT_RATIO = 3.0
# One-sided bounds on the predictions: the value plus this many of its σ.
PREDICTION_K_SIGMA = 2.0
# The change still to come an adaptive wait may leave, as a fraction of the point's temperature-span
# limit (the rest is for the door openings' bumps).
SPAN_FRACTION = 0.5
# The adaptive fit is redone after this much new data.
REFIT_S = 30.0


class SoakState(Enum):
    WAITING_AIR = "waiting for chamber air"
    WAITING_SLOPE = "waiting for IMU temperature slope"
    WAITING_FLOOR = "waiting for the minimum soak time"
    STABLE = "stable"
    TIMED_OUT = "timed out"


@dataclass(frozen=True)
class AdaptiveCriteria:
    """What an adaptive wait allows (docs/procedure.md, "Adaptive soak").

    ``bias_allowed_dph``: the gyro bias error the wait may leave, from each of the rate and the change
    still to come; ``thermal_rate_dph_per_cpm``: the σ of the thermal-rate correction, which turns a
    rate into the bias error the fitter cannot correct;
    ``bias_slope_dph_per_c``: |∂bias/∂T| to convert a change, or None while no two points say it, when
    the change allowed is what the fixed slope leaves (slope × τ); ``change_limit_c``: a change still
    to come above this is never allowed (it would fail the point's ``temperature_span_c`` check).
    """

    floor_s: float
    bias_allowed_dph: float
    thermal_rate_dph_per_cpm: float
    bias_slope_dph_per_c: float | None
    reference: str
    change_limit_c: float = math.inf


@dataclass(frozen=True)
class SoakCriteria:
    air_tolerance_c: float | None
    slope_c_per_min: float
    window_s: float
    floor_s: float
    timeout_s: float
    use_slope: bool = True
    adaptive: AdaptiveCriteria | None = None


@dataclass(frozen=True)
class ApproachFit:
    """The IMU temperature's approach T(t) = T∞ + Σ Aₖ·exp(−t/τₖ), fitted at ``t_s`` (since the start).

    Rates in °C/min, changes in °C; each ``*_bound`` is the value's magnitude plus
    ``PREDICTION_K_SIGMA`` of its σ (from the linear parameters' covariance at the best τ, scaled by the
    residual variance). ``good`` is False when the rms residual is above ``POOR_FIT_RATIO`` times the
    bins' noise.
    """

    t_s: float
    taus_s: tuple[float, ...]
    final_c: float
    rate_c_per_min: float
    rate_bound_c_per_min: float
    remaining_c: float
    remaining_bound_c: float
    rms_residual_c: float
    noise_c: float
    f_p_value: float | None
    good: bool

    def to_json(self) -> dict[str, object]:
        return {
            "taus_s": [round(tau, 1) for tau in self.taus_s],
            "final_c": self.final_c,
            "rate_c_per_min": self.rate_c_per_min,
            "rate_bound_c_per_min": self.rate_bound_c_per_min,
            "remaining_c": self.remaining_c,
            "remaining_bound_c": self.remaining_bound_c,
            "rms_residual_c": self.rms_residual_c,
            "noise_c": self.noise_c,
            "two_tau_p_value": self.f_p_value,
            "good": self.good,
        }


def _bin_means(t_s: NDArray[np.float64], temp_c: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
    index = np.floor(t_s / FIT_BIN_S).astype(np.int64)
    edges = np.flatnonzero(np.diff(index)) + 1
    starts = np.concatenate(([0], edges))
    counts = np.diff(np.concatenate((starts, [len(t_s)])))
    return (
        np.add.reduceat(t_s, starts) / counts,
        np.add.reduceat(temp_c, starts) / counts,
        counts.astype(np.float64),
    )


@dataclass(frozen=True)
class _GridFit:
    rss: NDArray[np.float64]  # per candidate (τ or τ pair)
    beta: NDArray[np.float64]  # per candidate: T∞, amplitudes
    taus_s: NDArray[np.float64]  # per candidate: its time constants
    gram: NDArray[np.float64]

    @property
    def best(self) -> int:
        return int(np.argmin(self.rss))


def _candidates(
    t: NDArray[np.float64], y: NDArray[np.float64], w: NDArray[np.float64], taus: NDArray[np.float64]
) -> _GridFit:
    """Weighted least squares for each row of ``taus`` (its time constants); linear in T∞ and the
    amplitudes once the time constants are fixed."""
    design = np.concatenate(
        (np.ones((len(taus), 1, len(t))), np.exp(-t[None, None, :] / taus[:, :, None])), axis=1
    )
    gram = np.einsum("pkn,pln,n->pkl", design, design, w)
    rhs = np.einsum("pkn,n->pk", design, w * y)
    ok = np.linalg.cond(gram) < 1e10
    beta = np.zeros_like(rhs)
    beta[ok] = np.linalg.solve(gram[ok], rhs[ok][..., None])[..., 0]
    rss = np.maximum(float(w @ (y * y)) - np.einsum("pk,pk->p", beta, rhs), 0.0)
    rss[~ok] = np.inf
    return _GridFit(rss, beta, taus, gram)


def _grid_fit(t: NDArray[np.float64], y: NDArray[np.float64], w: NDArray[np.float64], n_tau: int) -> _GridFit:
    """Every τ (or τ pair) of the grid, and the best of them refined (Nelder–Mead on log τ) as the
    last candidate: a grid step would otherwise pass for a second time constant."""
    if n_tau == 1:
        taus = TAU_GRID_S[:, None]
    else:
        m = len(TAU_PAIR_GRID_S)
        taus = TAU_PAIR_GRID_S[np.array([(i, j) for i in range(m) for j in range(i + 1, m)])]
    grid = _candidates(t, y, w, taus)
    start = np.log(grid.taus_s[grid.best])

    lo, hi = math.log(TAU_GRID_S[0]), math.log(TAU_GRID_S[-1])

    def rss_at(log_taus: NDArray[np.float64]) -> float:
        # Kept inside the grid's range: past it an exponential is a constant or a step, not a lag.
        if np.any(log_taus < lo) or np.any(log_taus > hi):
            return math.inf
        return float(_candidates(t, y, w, np.exp(log_taus)[None, :]).rss[0])

    refined = minimize(rss_at, start, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 0.0})
    best = _candidates(t, y, w, np.exp(np.atleast_1d(refined.x))[None, :])
    if not best.rss[0] < grid.rss[grid.best]:
        return grid
    return _GridFit(
        np.concatenate((grid.rss, best.rss)),
        np.concatenate((grid.beta, best.beta)),
        np.concatenate((grid.taus_s, best.taus_s)),
        np.concatenate((grid.gram, best.gram)),
    )


def fit_approach(
    t_s: NDArray[np.float64], temp_c: NDArray[np.float64], resolution_c: float
) -> ApproachFit | None:
    """Fit the approach to the samples ``(t_s, temp_c)`` (seconds since the start); None if too few.

    Every τ of the grid is tried (the model is linear in T∞ and the amplitudes once τ is fixed), the
    best refined. A second time constant is kept when the F-test on the two residual sums says so.
    Each bound is the prediction plus k σ, σ from the linearised covariance of every parameter (the
    time constants too) scaled by the residual variance. A readout in steps of ``resolution_c`` leaves
    each bin up to half a step off a smooth curve, so the noise a good fit is held to is at least
    step/√12.
    """
    t_bin, y, counts = _bin_means(t_s, temp_c)
    n = len(t_bin)
    if n < MIN_FIT_BINS:
        return None
    one = _grid_fit(t_bin, y, counts, 1)
    two = _grid_fit(t_bin, y, counts, 2)
    rss1, rss2 = float(one.rss[one.best]), float(two.rss[two.best])
    dof2 = n - 5
    p_value: float | None = None
    chosen = one
    if dof2 > 0 and 0.0 < rss2 < math.inf:
        stat = ((rss1 - rss2) / 2.0) / (rss2 / dof2)
        p_value = float(f_distribution.sf(stat, 2, dof2))
        if p_value < TWO_TAU_P_VALUE:
            chosen = two
    best = chosen.best
    taus = chosen.taus_s[best]
    beta = chosen.beta[best]
    amplitudes = beta[1:]
    n_params = 1 + 2 * len(taus)
    rss = float(chosen.rss[best])
    # Weights are the bins' counts, so rss/dof is the variance of one reading about the model.
    reading_var = rss / max(n - n_params, 1)
    # The linearised covariance of all parameters (T∞, the amplitudes, the log time constants): early in
    # a wait the time constant is the least certain of them.
    decay_bins = np.exp(-t_bin[None, :] / taus[:, None])
    jacobian = np.vstack(
        [np.ones(n), *decay_bins, *(amplitudes[:, None] * decay_bins * t_bin[None, :] / taus[:, None])]
    )
    information = (jacobian * counts) @ jacobian.T
    cov = np.linalg.pinv(information) * reading_var
    now_s = float(t_s[-1])
    decay = np.exp(-now_s / taus)
    rate_terms = -amplitudes * decay / taus * 60.0
    remaining_terms = -amplitudes * decay
    g_rate = np.concatenate(([0.0], -decay / taus * 60.0, -rate_terms * (1.0 - now_s / taus)))
    g_remaining = np.concatenate(([0.0], -decay, remaining_terms * now_s / taus))
    rate = float(rate_terms.sum())
    remaining = float(remaining_terms.sum())
    rate_sigma = math.sqrt(max(float(g_rate @ cov @ g_rate), 0.0))
    remaining_sigma = math.sqrt(max(float(g_remaining @ cov @ g_remaining), 0.0))
    # The bins' own noise: the one-second readings' first differences (which a smooth approach barely
    # moves) scaled to a bin's count.
    noise_1s = float(np.std(np.diff(temp_c))) / math.sqrt(2.0) if len(temp_c) > 2 else 0.0
    noise_bin = max(noise_1s / math.sqrt(float(counts.mean())), resolution_c / math.sqrt(12.0))
    rms = math.sqrt(rss / float(counts.sum()))
    return ApproachFit(
        t_s=now_s,
        taus_s=tuple(float(tau) for tau in taus),
        final_c=float(beta[0]),
        rate_c_per_min=rate,
        rate_bound_c_per_min=abs(rate) + PREDICTION_K_SIGMA * rate_sigma,
        remaining_c=remaining,
        remaining_bound_c=abs(remaining) + PREDICTION_K_SIGMA * remaining_sigma,
        rms_residual_c=rms,
        noise_c=noise_bin,
        f_p_value=p_value,
        good=rms <= POOR_FIT_RATIO * max(noise_bin, 1e-6),
    )


def slope_is_resolvable(resolution_c: float, slope_c_per_min: float, window_s: float) -> bool:
    """Whether readings in steps of ``resolution_c`` can show a slope below ``slope_c_per_min``.

    Over a window the slope criterion allows a change of ``slope_c_per_min`` times the window. A
    temperature that moves less than one step in the window reads as a flat staircase, and one step
    inside it reads as a slope of about a step per window: unless a step is smaller than the change the
    criterion allows, the slope says nothing about the soak (whole degrees against 0.2 °C in 10 min).
    """
    return resolution_c < slope_c_per_min * window_s / 60.0


@dataclass(frozen=True)
class AdaptiveDecision:
    """What an adaptive wait concluded at its last look: the fit, the bias errors it implies, and
    whether it fell back to the fixed criterion (``fallback``: why, or None)."""

    fit: ApproachFit | None
    bias_from_rate_dph: float | None
    bias_from_change_dph: float | None
    bias_allowed_dph: float
    change_allowed_c: float | None
    settled: bool
    fallback: str | None

    def to_json(self, criteria: AdaptiveCriteria) -> dict[str, object]:
        return {
            "fit": None if self.fit is None else self.fit.to_json(),
            "bias_from_rate_dph": self.bias_from_rate_dph,
            "bias_from_change_dph": self.bias_from_change_dph,
            "bias_allowed_dph": self.bias_allowed_dph,
            "change_allowed_c": self.change_allowed_c,
            "thermal_rate_dph_per_cpm": criteria.thermal_rate_dph_per_cpm,
            "bias_slope_dph_per_c": criteria.bias_slope_dph_per_c,
            "reference": criteria.reference,
            "fallback": self.fallback,
        }


def decide(
    fit: ApproachFit | None, criteria: AdaptiveCriteria, fixed_slope_c_per_min: float
) -> AdaptiveDecision:
    """Whether the predicted approach leaves less bias error than ``criteria`` allow."""
    allowed = criteria.bias_allowed_dph
    if fit is None:
        return AdaptiveDecision(None, None, None, allowed, None, False, "too few readings to fit")
    if not fit.good:
        reason = (
            f"poor fit (rms residual {fit.rms_residual_c:.4f} °C > {POOR_FIT_RATIO:g} × noise "
            f"{fit.noise_c:.4f} °C)"
        )
        return AdaptiveDecision(fit, None, None, allowed, None, False, reason)
    from_rate = criteria.thermal_rate_dph_per_cpm * fit.rate_bound_c_per_min
    if criteria.bias_slope_dph_per_c is None:
        change_allowed = fixed_slope_c_per_min * max(fit.taus_s) / 60.0
        from_change = None
        change_ok = fit.remaining_bound_c <= change_allowed
    else:
        change_allowed = (
            allowed / criteria.bias_slope_dph_per_c if criteria.bias_slope_dph_per_c > 0 else math.inf
        )
        from_change = criteria.bias_slope_dph_per_c * fit.remaining_bound_c
        change_ok = from_change <= allowed
    change_allowed = min(change_allowed, criteria.change_limit_c)
    settled = from_rate <= allowed and change_ok and fit.remaining_bound_c <= criteria.change_limit_c
    return AdaptiveDecision(fit, from_rate, from_change, allowed, change_allowed, settled, None)


@dataclass(frozen=True)
class SoakStatus:
    state: SoakState
    elapsed_s: float
    slope_c_per_min: float | None
    air_error_c: float | None
    floor_remaining_s: float
    decision: AdaptiveDecision | None = None

    def describe(self) -> str:
        slope = "n/a" if self.slope_c_per_min is None else f"{self.slope_c_per_min:+.4f} °C/min"
        air = "n/a" if self.air_error_c is None else f"{self.air_error_c:+.2f} °C"
        text = (
            f"{self.state.value}: {self.elapsed_s / 60:.1f} min, IMU slope {slope}, air error {air}, "
            f"floor remaining {self.floor_remaining_s / 60:.1f} min"
        )
        d = self.decision
        if d is None:
            return text
        if d.fallback is not None:
            return f"{text}, adaptive: fixed criterion ({d.fallback})"
        assert d.fit is not None and d.bias_from_rate_dph is not None
        return (
            f"{text}, adaptive: predicted rate {d.fit.rate_c_per_min:+.4f} °C/min, still to come "
            f"{d.fit.remaining_c:+.3f} °C, bias from rate {d.bias_from_rate_dph:.3f} of "
            f"{d.bias_allowed_dph:.3f} °/h"
        )


class SoakMonitor:
    """Feeds on chamber and IMU temperature readings; says when the soak criteria hold.

    ``floor_from_air`` counts the floor from the moment the air first came within tolerance (the
    initial soak of a point); otherwise it counts from ``start_ns`` (re-stabilisation after a flip).
    """

    def __init__(self, criteria: SoakCriteria, start_ns: int, *, floor_from_air: bool) -> None:
        self.criteria = criteria
        self._start_ns = start_ns
        self._floor_from_air = floor_from_air
        self._air_reached_ns: int | None = None if floor_from_air else start_ns
        self._air_error_c: float | None = None
        self._samples: deque[tuple[int, float]] = deque()
        self._now_ns = start_ns
        self._window_ns = round(criteria.window_s * NS_PER_S)
        # An adaptive wait fits everything since its start.
        self._history: list[tuple[int, float]] = []
        self._decision: AdaptiveDecision | None = None
        self._decided_ns: int | None = None
        self._resolution_c = 0.0

    def set_resolution(self, resolution_c: float) -> None:
        """The IMU temperature's readout step (the adaptive fit's noise floor)."""
        self._resolution_c = resolution_c

    def add_chamber(self, t_ns: int, air_c: float, setpoint_c: float) -> None:
        self._now_ns = max(self._now_ns, t_ns)
        self._air_error_c = air_c - setpoint_c
        tolerance = self.criteria.air_tolerance_c
        within = tolerance is None or abs(self._air_error_c) <= tolerance
        if within and self._air_reached_ns is None:
            self._air_reached_ns = t_ns

    def add_imu_temperature(self, t_ns: int, temp_c: float) -> None:
        self._now_ns = max(self._now_ns, t_ns)
        self._samples.append((t_ns, temp_c))
        if self.criteria.adaptive is not None:
            self._history.append((t_ns, temp_c))
        # Keep one sample before the window start so a full window can be recognised.
        while len(self._samples) > 2 and self._samples[1][0] <= t_ns - self._window_ns:
            self._samples.popleft()

    def slope_c_per_min(self) -> float | None:
        """Least-squares slope over the last full window, or None until a full window is covered."""
        if len(self._samples) < 3:
            return None
        t_first = self._samples[0][0]
        t_last = self._samples[-1][0]
        if t_last - t_first < self._window_ns:
            return None
        samples = np.array(self._samples, dtype=np.float64)
        ts = (samples[:, 0] - t_last) / NS_PER_S
        ys = samples[:, 1]
        dt = ts - ts.mean()
        sxx = float(dt @ dt)
        if sxx == 0.0:
            return None
        return float(dt @ (ys - ys.mean())) / sxx * 60.0

    def _adaptive_decision(self, adaptive: AdaptiveCriteria) -> AdaptiveDecision:
        if (
            self._decision is None
            or self._decided_ns is None
            or (self._now_ns - self._decided_ns >= REFIT_S * NS_PER_S)
        ):
            if self._history:
                samples = np.array(self._history, dtype=np.float64)
                t_s = (samples[:, 0] - self._start_ns) / NS_PER_S
                fit = fit_approach(t_s, samples[:, 1], self._resolution_c)
            else:
                fit = None
            self._decision = decide(fit, adaptive, self.criteria.slope_c_per_min)
            self._decided_ns = self._now_ns
        return self._decision

    def _floor_remaining_s(self, floor_s: float) -> float:
        if self._air_reached_ns is None:
            return floor_s
        return max(0.0, floor_s - (self._now_ns - self._air_reached_ns) / NS_PER_S)

    def status(self) -> SoakStatus:
        c = self.criteria
        elapsed_s = (self._now_ns - self._start_ns) / NS_PER_S
        slope = self.slope_c_per_min()
        floor_remaining = self._floor_remaining_s(c.floor_s)
        air_ok = c.air_tolerance_c is None or (
            self._air_error_c is not None and abs(self._air_error_c) <= c.air_tolerance_c
        )
        slope_ok = not c.use_slope or (slope is not None and abs(slope) < c.slope_c_per_min)
        decision: AdaptiveDecision | None = None
        if c.adaptive is not None and c.use_slope:
            adaptive_floor = self._floor_remaining_s(c.adaptive.floor_s)
            if adaptive_floor > 0.0 or not air_ok:
                floor_remaining = adaptive_floor
            else:
                decision = self._adaptive_decision(c.adaptive)
                if decision.fallback is None:
                    slope_ok = decision.settled
                    floor_remaining = 0.0
        if air_ok and slope_ok and floor_remaining <= 0.0 and self._air_reached_ns is not None:
            state = SoakState.STABLE
        elif elapsed_s >= c.timeout_s:
            state = SoakState.TIMED_OUT
        elif not air_ok:
            state = SoakState.WAITING_AIR
        elif not slope_ok:
            state = SoakState.WAITING_SLOPE
        else:
            state = SoakState.WAITING_FLOOR
        return SoakStatus(state, elapsed_s, slope, self._air_error_c, floor_remaining, decision)


def _finite(values: Sequence[float | None]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def adaptive_criteria(
    fitted_points: Sequence[Mapping[str, Any]],
    *,
    floor_s: float,
    bias_fraction: float,
    fixed_slope_c_per_min: float,
    prior_dph_per_cpm: float,
    temperature_span_limit_c: float = math.inf,
) -> AdaptiveCriteria:
    """What an adaptive wait allows, from the points fitted so far (``calibration.json`` point objects,
    in measurement order; docs/procedure.md, "Adaptive soak").

    - Bias allowed: ``bias_fraction`` of the last fitted point's smallest gyro bias σ; before any point
      is fitted, the bound the fixed criterion allows (its slope × the thermal-rate prior).
    - c: the fitter corrects each window by −c·Ṫ (docs/fitter.md, "Thermal rate"), so what a rate
      leaves in the bias is σ_c·Ṫ: the last point's largest σ of its applied coefficient; before any
      point, the prior range (what σ_c is where the data do not resolve c).
    - |∂bias/∂T|: the largest axis's bias difference over the IMU temperature difference of the last two
      points; before two, None.
    - The change still to come never above ``SPAN_FRACTION`` of the fitter's ``temperature_span_c``
      limit: the windows measured after the wait spread over that change, and a door opening's bump
      adds to it.
    """
    last = fitted_points[-1] if fitted_points else None
    sigmas = _finite(last["sigma"]["gyro"]["bias_dph"]) if last is not None else []
    if sigmas:
        allowed = bias_fraction * min(sigmas)
        reference = f"{bias_fraction:g} × point {last['index']}'s gyro bias σ" if last else ""
    else:
        allowed = fixed_slope_c_per_min * prior_dph_per_cpm
        reference = "the fixed slope's bias bound (no point fitted yet)"
    thermal = last.get("thermal_rate") if last is not None else None
    coefficient = prior_dph_per_cpm
    if thermal is not None:
        applied_sigmas = _finite(thermal["applied_sigma_dph_per_cpm"])
        if applied_sigmas:
            coefficient = max(applied_sigmas)
    slope: float | None = None
    if len(fitted_points) >= 2:
        a, b = fitted_points[-2], fitted_points[-1]
        dt_c = abs(float(b["imu_temperature_c"]) - float(a["imu_temperature_c"]))
        if dt_c > 0:
            diffs = _finite(
                [
                    abs(y - x) if x is not None and y is not None else None
                    for x, y in zip(a["gyro"]["bias_dph"], b["gyro"]["bias_dph"], strict=True)
                ]
            )
            if diffs:
                slope = max(diffs) / dt_c
    return AdaptiveCriteria(
        floor_s, allowed, coefficient, slope, reference, SPAN_FRACTION * temperature_span_limit_c
    )
