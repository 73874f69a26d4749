"""Bias instability as the fitter models it: the covariance it puts between segment means.

Bias instability (flicker noise, Allan floor 0.664·B) is approximated by a bank of first-order
Gauss–Markov processes of equal variance with correlation times log-spaced by √10 over a band (default
2 s … 200 000 s). Its slow members hardly change over a point: they act as a common offset on every segment
mean, which is why they cannot be treated as independent per-segment noise (the bias σ would be too
small by several times). The per-process variance is set so that the bank's Allan deviation, flat within a
few per cent inside the band, has the geometric mean 0.664·B there.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
from numpy.typing import NDArray

FLICKER_ALLAN_FLOOR = math.sqrt(2.0 * math.log(2.0) / math.pi)  # 0.664


def correlation_times_s(band_s: tuple[float, float]) -> NDArray[np.float64]:
    """Correlation times from ``band_s[0]`` up to ``band_s[1]``, √10 apart."""
    count = 1 + math.floor(2.0 * math.log10(band_s[1] / band_s[0]) + 1e-9)
    return np.asarray(band_s[0] * 10.0 ** (np.arange(count) / 2.0), dtype=np.float64)


def _markov_allan_variance(tau_c: float, tau: NDArray[np.float64]) -> NDArray[np.float64]:
    x = tau / tau_c
    return np.asarray((tau_c / tau) ** 2 * (2.0 * x - 3.0 + 4.0 * np.exp(-x) - np.exp(-2.0 * x)))


@cache
def process_std_per_instability(band_s: tuple[float, float]) -> float:
    """Standard deviation of each bank member per unit of bias instability B."""
    times = correlation_times_s(band_s)
    # Inside the band, away from its edges by one step, where the bank's Allan deviation is flat.
    tau = np.geomspace(band_s[0] * math.sqrt(10.0), band_s[1] / math.sqrt(10.0), 200)
    adev = np.sqrt(sum(_markov_allan_variance(float(t), tau) for t in times))
    return FLICKER_ALLAN_FLOOR / math.sqrt(float(adev.min()) * float(adev.max()))


def window_mean_covariance(
    start_s: NDArray[np.float64], end_s: NDArray[np.float64], band_s: tuple[float, float]
) -> NDArray[np.float64]:
    """Covariance of the means of unit-B drift over non-overlapping windows [start, end) (same unit as B²)."""
    start = np.asarray(start_s, dtype=np.float64)
    end = np.asarray(end_s, dtype=np.float64)
    duration = end - start
    later = start[None, :] >= start[:, None]
    # Gap between window i's end and window j's start (j after i), symmetric.
    gap = np.where(later, start[None, :] - end[:, None], start[:, None] - end[None, :])
    gap = np.maximum(gap, 0.0)
    pair = np.outer(duration, duration)
    cov = np.zeros((start.size, start.size))
    for tau_c in correlation_times_s(band_s):
        # Double integral of exp(−|s−t|/τ) over two disjoint windows, divided by T1·T2.
        edge = -np.expm1(-duration / tau_c)
        cross = tau_c**2 * np.exp(-gap / tau_c) * np.outer(edge, edge) / pair
        same = 2.0 * tau_c**2 * (duration / tau_c + np.expm1(-duration / tau_c)) / duration**2
        np.fill_diagonal(cross, same)
        cov += cross
    std = process_std_per_instability(band_s)
    return np.asarray(cov * std**2, dtype=np.float64)
