"""The bias-instability variance of a linear model by restricted maximum likelihood (docs/fitter.md, §2).

One channel's model is ``y = X β + e``, ``Cov(e) = W + v K`` with W the measured within-window noise
(diagonal) and K the unit drift kernel. REML is the likelihood of the error contrasts, the combinations
of y the design cannot absorb, so v is not biased low by the parameters fitted with it. With
``M`` an orthonormal basis of the complement of ``W^-½ X`` the contrasts ``z = Mᵀ W^-½ y`` have
covariance ``I + v A``, ``A = Mᵀ W^-½ K W^-½ M = U Λ Uᵀ``, so with ``z̃ = Uᵀ z``

    l(v) = −½ Σ_k (log(1 + v λ_k) + z̃_k² / (1 + v λ_k)),   I(v) = ½ Σ_k λ_k² / (1 + v λ_k)²,

one eigendecomposition per channel and O(n) per evaluation. A design with a null space needs no special
case: only its column space enters. The channels of a sensor are independent, so their log-likelihoods
add; a channel whose design shares parameters with the others (the accelerometers' tilt and lever arm)
is given its own copy of them, which keeps every contrast a true error contrast at the cost of a few
degrees of freedom.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import optimize, stats

FloatArray = NDArray[np.float64]

# Singular values of the whitened design below this fraction of the largest span its null space.
_RANK_TOLERANCE = 1e-9
# log v is searched within this many e-folds of the scale where drift and white noise are equal.
_LOG_SPAN = 14.0
_GRID_POINTS = 29
_POSTERIOR_POINTS = 241
# The reported upper bound on v.
_UPPER_QUANTILE = 0.975


class ChannelModel:
    """One channel's error contrasts in the eigenbasis of its drift kernel."""

    def __init__(
        self, design: FloatArray, observed: FloatArray, white: FloatArray, kernel: FloatArray
    ) -> None:
        weight = 1.0 / np.sqrt(white)
        white_design = design * weight[:, None]
        u, s, _ = np.linalg.svd(white_design, full_matrices=True)
        rank = int(np.count_nonzero(s > _RANK_TOLERANCE * s[0])) if s.size and s[0] > 0.0 else 0
        contrasts = u[:, rank:]
        projected = contrasts.T @ (kernel * np.outer(weight, weight)) @ contrasts
        eigenvalues, vectors = np.linalg.eigh(projected)
        self.eigenvalues = np.maximum(eigenvalues, 0.0)
        self.squares = (vectors.T @ (contrasts.T @ (observed * weight))) ** 2

    @property
    def dof(self) -> int:
        return int(self.eigenvalues.size)

    def loglik(self, v: float) -> float:
        scaled = 1.0 + v * self.eigenvalues
        return -0.5 * float(np.sum(np.log(scaled) + self.squares / scaled))

    def information(self, v: float) -> float:
        return 0.5 * float(np.sum((self.eigenvalues / (1.0 + v * self.eigenvalues)) ** 2))

    def loglik_grid(self, v: FloatArray) -> FloatArray:
        scaled = 1.0 + np.outer(v, self.eigenvalues)
        return np.asarray(-0.5 * np.sum(np.log(scaled) + self.squares / scaled, axis=1), dtype=np.float64)

    def information_grid(self, v: FloatArray) -> FloatArray:
        ratio = self.eigenvalues / (1.0 + np.outer(v, self.eigenvalues))
        return np.asarray(0.5 * np.sum(ratio**2, axis=1), dtype=np.float64)


def _posterior(models: Sequence[ChannelModel], quantile: float) -> tuple[float, float]:
    """Mean and ``quantile`` of v under the REML likelihood with the Jeffreys prior √I(v): the value a
    fit should use when v is uncertain (its σ² is close to linear in v, so the mean of σ² over v is
    about σ² at the mean of v), and an upper bound. A likelihood flat towards 0 gives a mean well above
    0: data that cannot exclude a drift do not get the σ of no drift."""
    level = float(np.mean(np.concatenate([m.eigenvalues for m in models])))
    if not level > 0.0:
        return 0.0, 0.0
    log_v = np.linspace(-math.log(level) - _LOG_SPAN, -math.log(level) + _LOG_SPAN, _POSTERIOR_POINTS)
    v = np.exp(log_v)
    loglik = sum(m.loglik_grid(v) for m in models)
    prior = np.sqrt(sum(m.information_grid(v) for m in models))
    # Density in log v: likelihood × prior × dv/d(log v).
    log_density = np.asarray(loglik, dtype=np.float64) + np.log(prior) + log_v
    density = np.exp(log_density - np.max(log_density))
    cumulative = np.concatenate(([0.0], np.cumsum((density[1:] + density[:-1]) / 2.0 * np.diff(log_v))))
    total = float(cumulative[-1])
    mean = float(np.trapezoid(density * v, log_v)) / total
    return mean, float(np.interp(quantile * total, cumulative, v))


def _maximise(models: Sequence[ChannelModel]) -> float:
    """v ≥ 0 maximising the summed REML log-likelihood of ``models``."""
    level = float(np.mean(np.concatenate([m.eigenvalues for m in models])))
    if not level > 0.0:
        return 0.0

    def cost(log_v: float) -> float:
        return -sum(m.loglik(math.exp(log_v)) for m in models)

    centre = -math.log(level)
    # A grid first: the likelihood in log v is flat towards 0, and can have a shoulder.
    grid = np.linspace(centre - _LOG_SPAN, centre + _LOG_SPAN, _GRID_POINTS)
    best = int(np.argmin([cost(g) for g in grid]))
    bounds = (float(grid[max(best - 1, 0)]), float(grid[min(best + 1, grid.size - 1)]))
    found = optimize.minimize_scalar(cost, bounds=bounds, method="bounded")
    value = math.exp(float(found.x))
    at_zero = sum(m.loglik(0.0) for m in models)
    return value if -float(found.fun) > at_zero else 0.0


@dataclass(frozen=True)
class ComponentEstimate:
    """One sensor's bias-instability variance per channel: the value used, the REML value (the mode) and
    a 97.5 % upper bound."""

    used: FloatArray
    measured: FloatArray
    upper: FloatArray
    pooled: bool
    # "measured", "prior", "prior_unverified", "measured_prior_rejected" or, without residual degrees of
    # freedom and without a prior, "unmeasured" (no drift term).
    source: str
    prior_lr: float | None


def estimate_components_without_data(count: int, prior: float | None) -> ComponentEstimate:
    """No residual degree of freedom: the prior unverified, or no drift term at all."""
    used = np.full(count, prior if prior is not None else 0.0)
    source = "prior_unverified" if prior is not None else "unmeasured"
    return ComponentEstimate(used, np.full(count, np.nan), np.full(count, np.nan), False, source, None)


def estimate_components(
    models: Sequence[ChannelModel],
    prior: float | None,
    *,
    homogeneity_probability: float,
    false_alarm: float,
) -> ComponentEstimate:
    """Per-channel REML values, pooled to one common value unless a likelihood-ratio test rejects that at
    ``homogeneity_probability``. Without a prior the fit uses the posterior mean (:func:`_posterior`) of
    the pooled or per-channel likelihood. A ``prior`` (one value for every channel) is used when the data
    do not reject it at ``false_alarm``, and called unverified when the data cannot tell it from 0 (its
    1σ at the prior, from the Fisher information, is larger than the prior)."""
    count = len(models)
    if sum(m.dof for m in models) < 1:
        return estimate_components_without_data(count, prior)
    separate = np.array([_maximise([m]) for m in models])
    common = _maximise(models)
    l_separate = sum(m.loglik(float(v)) for m, v in zip(models, separate, strict=True))
    homogeneity = 2.0 * (l_separate - sum(m.loglik(common) for m in models))
    pooled = count == 1 or homogeneity <= float(stats.chi2.isf(homogeneity_probability, count - 1))
    if pooled:
        measured = np.full(count, common)
        mean, upper = _posterior(models, _UPPER_QUANTILE)
        used, bound = np.full(count, mean), np.full(count, upper)
    else:
        measured = separate
        each = np.array([_posterior([m], _UPPER_QUANTILE) for m in models])
        used, bound = each[:, 0], each[:, 1]
    if prior is None:
        return ComponentEstimate(used, measured, bound, pooled, "measured", None)
    ratio = 2.0 * (l_separate - sum(m.loglik(prior) for m in models))
    if ratio > float(stats.chi2.isf(false_alarm, count)):
        return ComponentEstimate(used, measured, bound, pooled, "measured_prior_rejected", ratio)
    prior_sigma = 1.0 / math.sqrt(max(sum(m.information(prior) for m in models), 1e-300))
    source = "prior" if prior > 0.0 and prior_sigma <= prior else "prior_unverified"
    return ComponentEstimate(np.full(count, prior), measured, bound, pooled, source, ratio)
