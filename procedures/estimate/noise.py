"""Noise terms from static data: overlapping Allan deviation and the IEEE 952 Annex C read-offs.

allantools computes σ(τ) (``oadev``, ``data_type="freq"``: the samples are rates, the label does not
change the units). The coefficients are ours:

- random walk (ARW, VRW): a line of slope −½ in log σ–log τ fitted over the longest run of τ, anywhere
  on the curve, where the local slope is close to −½ (an output filter flattens the shortest τ), read
  at τ = 1 s; N[°/√h] = 60·N[°/√s].
- rate random walk (gyros): likewise a line of slope +½ over the longest run where the local slope is
  close to +½, read at τ = 3 s (σ² = K²τ/3); K[°/h/√h] = 60·K[°/h/√s]. null when the curve has no such
  run (a record too short for the walk to rise above the floor).
- bias instability: the flat floor (a slope-0 fit around the minimum), B = floor/0.664
  (0.664 = √(2 ln 2/π)). A record too short to reach the floor gives σ at its longest τ, so B is
  then an upper bound; ``*_tau_s`` says where the minimum was.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import allantools
import numpy as np
from numpy.typing import ArrayLike, NDArray

from procedures.estimate.earth import G0_MPS2
from procedures.estimate.segment import ImuArrays, Segment

FloatArray = NDArray[np.float64]

BIAS_INSTABILITY_FACTOR = math.sqrt(2.0 * math.log(2.0) / math.pi)
# σ(τ) has too few clusters to mean much beyond this fraction of the record.
_MAX_TAU_FRACTION = 0.1
_TAUS_PER_DECADE = 8
# A local log-log slope within this of −½ counts as white-noise dominated.
_WHITE_SLOPE_TOLERANCE = 0.1
_MIN_SAMPLES = 100
# σ within this factor of its minimum counts as the bias-instability floor.
_FLOOR_BAND = 1.2


@dataclass
class AllanCurve:
    """σ(τ) of three axes: ``taus_s`` (K,), ``deviation`` (K, 3) in the curve's units, ``pairs`` (K, 3)."""

    taus_s: FloatArray
    deviation: FloatArray
    pairs: NDArray[np.int64]
    units: str

    def to_json(self) -> dict[str, Any]:
        return {
            "taus_s": [float(t) for t in self.taus_s],
            "deviation": [[float(v) for v in row] for row in self.deviation],
            "units": self.units,
        }


def allan_deviation(rates: ArrayLike, rate_hz: float, units: str) -> AllanCurve:
    """Overlapping Allan deviation of (N, 3) rate samples at log-spaced τ up to a tenth of the record."""
    samples = np.asarray(rates, dtype=np.float64)
    if samples.ndim != 2 or samples.shape[1] != 3:
        raise ValueError(f"allan_deviation: need an (N, 3) array, got shape {samples.shape}")
    if samples.shape[0] < _MIN_SAMPLES:
        raise ValueError(f"allan_deviation: need at least {_MIN_SAMPLES} samples, got {samples.shape[0]}")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"allan_deviation: rate_hz must be > 0 (got {rate_hz!r})")
    max_m = max(1, int(samples.shape[0] * _MAX_TAU_FRACTION))
    decades = math.log10(max_m)
    m = np.unique(np.round(np.logspace(0, decades, int(decades * _TAUS_PER_DECADE) + 1)).astype(np.int64))
    taus = m / rate_hz
    deviation = np.empty((m.size, 3))
    pairs = np.empty((m.size, 3), dtype=np.int64)
    for axis in range(3):
        taus_out, dev, _err, n = allantools.oadev(samples[:, axis], rate=rate_hz, data_type="freq", taus=taus)
        if taus_out.size != m.size:
            raise ValueError("allan_deviation: allantools dropped τ values; record too short")
        deviation[:, axis] = dev
        pairs[:, axis] = n
    return AllanCurve(taus, deviation, pairs, units)


def _longest_slope_run(log_tau: FloatArray, log_sigma: FloatArray, slope: float) -> tuple[int, int] | None:
    """[first, last] point indices of the longest run of consecutive segments whose local slope is within
    tolerance of ``slope`` (the earliest of equally long runs)."""
    slopes = np.diff(log_sigma) / np.diff(log_tau)
    inside = np.abs(slopes - slope) <= _WHITE_SLOPE_TOLERANCE
    best: tuple[int, int] | None = None
    start = None
    for k, flag in enumerate([*inside, False]):
        if flag and start is None:
            start = k
        elif not flag and start is not None:
            if best is None or k - start > best[1] - best[0]:
                best = (start, k)
            start = None
    return best


def _line_intercept(taus_s: FloatArray, log_sigma: FloatArray, first: int, last: int, slope: float) -> float:
    # Var(log σ) grows like τ (fewer independent clusters): weight 1/τ.
    weights = 1.0 / taus_s[first : last + 1]
    offsets = log_sigma[first : last + 1] - slope * np.log(taus_s[first : last + 1])
    return float(np.sum(weights * offsets) / np.sum(weights))


def random_walk_coefficient(taus_s: FloatArray, deviation: FloatArray, pairs: NDArray[np.int64]) -> float:
    """σ at τ = 1 s of the slope −½ line fitted over the white-noise region (units of σ·√s); without
    any such region, the line through the two shortest τ."""
    log_tau, log_sigma = np.log(taus_s), np.log(deviation)
    run = _longest_slope_run(log_tau, log_sigma, -0.5)
    first, last = run if run is not None else (0, 1)
    return math.exp(_line_intercept(taus_s, log_sigma, first, last, -0.5))


def rate_random_walk_coefficient(taus_s: FloatArray, deviation: FloatArray) -> float:
    """K (units of σ/√s) of the slope +½ line σ = K·√(τ/3) over the longest rising run, NaN without one."""
    log_tau, log_sigma = np.log(taus_s), np.log(deviation)
    run = _longest_slope_run(log_tau, log_sigma, 0.5)
    if run is None:
        return math.nan
    return math.exp(_line_intercept(taus_s, log_sigma, run[0], run[1], 0.5)) * math.sqrt(3.0)


def bias_instability(taus_s: FloatArray, deviation: FloatArray) -> tuple[float, float]:
    """(B in σ's units, τ of the floor's minimum in s): the slope-0 level fitted to the floor/0.664.

    The floor is the contiguous run of τ around the minimum with σ within ``_FLOOR_BAND`` of it; the
    level is the 1/τ-weighted mean of log σ there, less biased than the minimum of noisy estimates.
    """
    k = int(np.argmin(deviation))
    in_band = deviation <= deviation[k] * _FLOOR_BAND
    low = k
    while low > 0 and in_band[low - 1]:
        low -= 1
    high = k
    while high < deviation.size - 1 and in_band[high + 1]:
        high += 1
    weights = 1.0 / taus_s[low : high + 1]
    level = np.exp(np.sum(weights * np.log(deviation[low : high + 1])) / np.sum(weights))
    return float(level / BIAS_INSTABILITY_FACTOR), float(taus_s[k])


@dataclass
class NoiseResult:
    gyro_arw_deg_rthr: FloatArray
    gyro_bias_instability_dph: FloatArray
    gyro_bias_instability_tau_s: FloatArray
    gyro_rate_random_walk_dph_rthr: FloatArray
    accel_vrw_mps_rthr: FloatArray
    accel_bias_instability_ug: FloatArray
    accel_bias_instability_tau_s: FloatArray
    gyro_curve: AllanCurve
    accel_curve: AllanCurve
    record_s: float
    rate_hz: float

    def to_json(self) -> dict[str, Any]:
        """The ``noise`` object of calibration.json (curves not included: see ``curves_json``)."""
        return {
            "record_s": self.record_s,
            "rate_hz": self.rate_hz,
            "gyro_arw_deg_rthr": [float(v) for v in self.gyro_arw_deg_rthr],
            "gyro_bias_instability_dph": [float(v) for v in self.gyro_bias_instability_dph],
            "gyro_bias_instability_tau_s": [float(v) for v in self.gyro_bias_instability_tau_s],
            "gyro_rate_random_walk_dph_rthr": [
                float(v) if math.isfinite(v) else None for v in self.gyro_rate_random_walk_dph_rthr
            ],
            "accel_vrw_mps_rthr": [float(v) for v in self.accel_vrw_mps_rthr],
            "accel_bias_instability_ug": [float(v) for v in self.accel_bias_instability_ug],
            "accel_bias_instability_tau_s": [float(v) for v in self.accel_bias_instability_tau_s],
        }

    def curves_json(self) -> dict[str, Any]:
        return {"gyro": self.gyro_curve.to_json(), "accel": self.accel_curve.to_json()}


def _terms(curve: AllanCurve) -> tuple[FloatArray, FloatArray, FloatArray]:
    walk = np.array(
        [random_walk_coefficient(curve.taus_s, curve.deviation[:, a], curve.pairs[:, a]) for a in range(3)]
    )
    floors = [bias_instability(curve.taus_s, curve.deviation[:, a]) for a in range(3)]
    return walk, np.array([f[0] for f in floors]), np.array([f[1] for f in floors])


def analyse_noise(gyro_dps: ArrayLike, accel_g: ArrayLike, rate_hz: float) -> NoiseResult:
    """Noise terms of a static record: gyro °/s and accelerometer g samples (N, 3) at ``rate_hz``."""
    gyro = np.asarray(gyro_dps, dtype=np.float64)
    accel = np.asarray(accel_g, dtype=np.float64)
    gyro_curve = allan_deviation(gyro * 3600.0, rate_hz, "deg/h")
    accel_curve = allan_deviation(accel * 1e6, rate_hz, "ug")
    gyro_walk_dph_rts, gyro_floor_dph, gyro_tau = _terms(gyro_curve)
    accel_walk_ug_rts, accel_floor_ug, accel_tau = _terms(accel_curve)
    # (°/h)·√s → °/√h: ÷60;  µg·√s → m/s/√h: ×1e-6·g0·60.
    return NoiseResult(
        gyro_arw_deg_rthr=gyro_walk_dph_rts / 60.0,
        gyro_bias_instability_dph=gyro_floor_dph,
        gyro_bias_instability_tau_s=gyro_tau,
        gyro_rate_random_walk_dph_rthr=np.array(
            [rate_random_walk_coefficient(gyro_curve.taus_s, gyro_curve.deviation[:, a]) for a in range(3)]
        )
        * 60.0,
        accel_vrw_mps_rthr=accel_walk_ug_rts * 1e-6 * G0_MPS2 * 60.0,
        accel_bias_instability_ug=accel_floor_ug,
        accel_bias_instability_tau_s=accel_tau,
        gyro_curve=gyro_curve,
        accel_curve=accel_curve,
        record_s=float(gyro.shape[0] / rate_hz),
        rate_hz=float(rate_hz),
    )


def static_record(segment: Segment, record_s: float | None, *, settle_s: float = 5.0) -> ImuArrays:
    """The part of a long static segment to analyse: its last ``record_s`` seconds, or, when the
    duration is not known (a refit without the procedure), everything ``settle_s`` after the table last
    moved."""
    imu = segment.imu
    end_ns = segment.record.end_ns
    if record_s is not None:
        return imu.window(end_ns - round(record_s * 1e9), end_ns)
    moving = np.flatnonzero(np.abs(segment.table.rate_dps) > 1e-3)
    start_ns = segment.record.start_ns if moving.size == 0 else int(segment.table.t_ns[moving[-1]])
    return imu.window(start_ns + round(settle_s * 1e9), end_ns)


def noise_from_segments(
    segments: Sequence[Segment], rate_hz: float, record_s: float | None = None
) -> dict[str, Any] | None:
    """The ``noise`` object of calibration.json from the campaign's long static record (the segment
    whose id ends in ``/noise``), or None when the procedure recorded none."""
    records = [s for s in segments if s.record.segment_id.endswith("/noise")]
    if not records:
        return None
    samples = static_record(records[0], record_s)
    if len(samples) < 100 * rate_hz:
        return None
    return analyse_noise(samples.gyro_dps, samples.accel_g, rate_hz).to_json()
