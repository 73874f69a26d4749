"""Counter-based random streams: white noise per sample and Gauss–Markov drift on a fixed time grid.

Every random number is a pure function of (seed, stream, absolute index): white noise is drawn in fixed
blocks of absolute sample indices from ``numpy.random.Philox`` keyed by (seed, stream) with the block
index in the counter, so any chunking of a request gives the same numbers. Slow processes are computed
sequentially on an absolute grid, block by block, and cached.

Bias instability is modelled as a sum of first-order Gauss–Markov processes with correlation times
log-spaced by √10 from 2 s to 20 000 s and equal variances. Their Allan deviation (sum of the
analytic GM Allan variances) is flat within ±4 % for 10 s ≤ τ ≤ 10⁴ s; the common scale is chosen so
that the floor is 0.664·B (IEEE 952's flicker floor), the geometric mean of the band's extremes.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

UINT64_MASK = (1 << 64) - 1
WHITE_BLOCK_SAMPLES = 4096
GRID_BLOCK_STEPS = 4096
FLICKER_FLOOR = math.sqrt(2.0 * math.log(2.0) / math.pi)  # 0.664: Allan floor of flicker noise / B
MARKOV_TIMES_S: tuple[float, ...] = tuple(2.0 * 10.0 ** (k / 2.0) for k in range(9))
_FLAT_BAND_S = (10.0, 1.0e4)


def _generator(seed: int, stream: int, block: int) -> np.random.Generator:
    key = np.array([seed & UINT64_MASK, stream & UINT64_MASK], dtype=np.uint64)
    counter = np.array([0, 0, 0, block & UINT64_MASK], dtype=np.uint64)
    return np.random.Generator(np.random.Philox(key=key, counter=counter))


class WhiteNoise:
    """Standard normal numbers, ``channels`` per absolute index n >= 0, chunk-invariant."""

    def __init__(self, seed: int, stream: int, channels: int, block: int = WHITE_BLOCK_SAMPLES) -> None:
        self._seed = seed
        self._stream = stream
        self._channels = channels
        self._block = block
        self._cache: dict[int, NDArray[np.float64]] = {}

    def _block_values(self, b: int) -> NDArray[np.float64]:
        values = self._cache.get(b)
        if values is None:
            if len(self._cache) >= 4:
                self._cache.pop(next(iter(self._cache)))
            values = _generator(self._seed, self._stream, b).standard_normal((self._channels, self._block))
            self._cache[b] = values
        return values

    def normals(self, n0: int, n1: int) -> NDArray[np.float64]:
        """Shape (channels, n1 − n0) for indices n0..n1−1."""
        b0, b1 = n0 // self._block, (n1 - 1) // self._block
        off = b0 * self._block
        if b0 == b1:
            return self._block_values(b0)[:, n0 - off : n1 - off]
        joined = np.concatenate([self._block_values(b) for b in range(b0, b1 + 1)], axis=1)
        return joined[:, n0 - off : n1 - off]


def markov_allan_variance(
    variance: float, correlation_s: float, tau_s: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Allan variance of a first-order Gauss–Markov process with the given variance and time."""
    x = tau_s / correlation_s
    return variance * (correlation_s / tau_s) ** 2 * (2.0 * x - 3.0 + 4.0 * np.exp(-x) - np.exp(-2.0 * x))


def bank_allan_deviation(per_process_std: float, tau_s: NDArray[np.float64]) -> NDArray[np.float64]:
    """Allan deviation of the bias-instability bank (equal std per process)."""
    total = sum(markov_allan_variance(per_process_std**2, tc, tau_s) for tc in MARKOV_TIMES_S)
    return np.sqrt(np.asarray(total, dtype=np.float64))


def _unit_floor() -> float:
    tau = np.geomspace(_FLAT_BAND_S[0], _FLAT_BAND_S[1], 400)
    adev = bank_allan_deviation(1.0, tau)
    return math.sqrt(float(adev.min()) * float(adev.max()))


PROCESS_STD_PER_B = FLICKER_FLOOR / _unit_floor()


class BiasInstability:
    """Sum of Gauss–Markov processes per channel on the grid t_k = k·step_s (k >= 0), cached.

    ``instability`` is B per channel (any unit); the grid values come out in the same unit.
    """

    def __init__(self, seed: int, stream: int, instability: NDArray[np.float64], step_s: float) -> None:
        self._seed = seed
        self._stream = stream
        self._std = np.asarray(instability, dtype=np.float64) * PROCESS_STD_PER_B
        self._phi = np.array([math.exp(-step_s / tc) for tc in MARKOV_TIMES_S])
        self._gain = np.sqrt(1.0 - self._phi**2)
        self._blocks: list[NDArray[np.float64]] = []
        channels = self._std.size
        init = _generator(seed, stream, UINT64_MASK).standard_normal((len(MARKOV_TIMES_S), channels))
        self._state = init  # unit-variance process states before grid step 0
        self.enabled = bool(np.any(self._std > 0))

    def _extend(self) -> None:
        b = len(self._blocks)
        channels = self._std.size
        w = _generator(self._seed, self._stream, b).standard_normal(
            (GRID_BLOCK_STEPS, len(MARKOV_TIMES_S), channels)
        )
        drive = w * self._gain[None, :, None]
        phi = self._phi[:, None]
        states = np.empty_like(w)
        x = self._state
        for k in range(GRID_BLOCK_STEPS):
            x = phi * x + drive[k]
            states[k] = x
        self._state = x
        self._blocks.append(np.ascontiguousarray((states.sum(axis=1) * self._std).T))

    def grid(self, k0: int, k1: int) -> NDArray[np.float64]:
        """Grid values for k0..k1−1, shape (channels, k1 − k0)."""
        b1 = (k1 - 1) // GRID_BLOCK_STEPS
        while len(self._blocks) <= b1:
            self._extend()
        b0 = k0 // GRID_BLOCK_STEPS
        off = b0 * GRID_BLOCK_STEPS
        if b0 == b1:
            return self._blocks[b0][:, k0 - off : k1 - off]
        joined = np.concatenate(self._blocks[b0 : b1 + 1], axis=1)
        return joined[:, k0 - off : k1 - off]
