"""Allan deviation read-offs on synthetic static records with known noise terms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from procedures.estimate.earth import G0_MPS2
from procedures.estimate.noise import allan_deviation, analyse_noise


def _white(rng: np.random.Generator, n: int, rate_hz: float, density_per_rts: float) -> np.ndarray:
    """White rate noise with a random-walk coefficient of ``density_per_rts`` (units·√s)."""
    return rng.normal(0.0, density_per_rts * np.sqrt(rate_hz), (n, 3))


def _flicker(rng: np.random.Generator, n: int, rate_hz: float, bias_instability: float) -> np.ndarray:
    """Flicker rate noise by spectral shaping: one-sided PSD B²/(π f), whose Allan floor is 0.664·B."""
    out = np.empty((n, 3))
    frequencies = np.fft.rfftfreq(n, 1.0 / rate_hz)
    psd = np.zeros_like(frequencies)
    psd[1:] = bias_instability**2 / (np.pi * frequencies[1:])
    for axis in range(3):
        spectrum = np.fft.rfft(rng.standard_normal(n))
        out[:, axis] = np.fft.irfft(spectrum * np.sqrt(psd * rate_hz / 2.0), n)
    return out


def test_white_noise_arw_and_vrw() -> None:
    rng = np.random.default_rng(21)
    rate_hz, n = 100.0, 360_000
    arw_deg_rthr, vrw_mps_rthr = 0.02, 0.03
    gyro_dps = _white(rng, n, rate_hz, arw_deg_rthr / 60.0)
    accel_g = _white(rng, n, rate_hz, vrw_mps_rthr / 60.0 / G0_MPS2)
    result = analyse_noise(gyro_dps, accel_g, rate_hz)
    assert np.allclose(result.gyro_arw_deg_rthr, arw_deg_rthr, rtol=0.03)
    assert np.allclose(result.accel_vrw_mps_rthr, vrw_mps_rthr, rtol=0.03)
    # σ(τ) of white noise falls as τ^-½ over the whole curve.
    curve = result.gyro_curve
    expected = arw_deg_rthr * 60.0 / np.sqrt(curve.taus_s)
    assert np.allclose(curve.deviation[:12], expected[:12, None], rtol=0.05)
    noise = result.to_json()
    assert noise["record_s"] == 3600.0 and len(noise["gyro_bias_instability_dph"]) == 3


def test_white_plus_flicker_recovers_arw_and_bias_instability() -> None:
    rng = np.random.default_rng(22)
    rate_hz, n = 50.0, 720_000  # 4 h
    arw_deg_rthr, bias_instability_dph = 0.02, 0.5
    gyro_dph = _white(rng, n, rate_hz, arw_deg_rthr * 60.0) + _flicker(rng, n, rate_hz, bias_instability_dph)
    bias_instability_ug, vrw = 20.0, 0.02
    accel_ug = _white(rng, n, rate_hz, vrw / 60.0 / G0_MPS2 * 1e6) + _flicker(
        rng, n, rate_hz, bias_instability_ug
    )
    result = analyse_noise(gyro_dph / 3600.0, accel_ug * 1e-6, rate_hz)
    assert np.allclose(result.gyro_arw_deg_rthr, arw_deg_rthr, rtol=0.04)
    assert np.allclose(result.gyro_bias_instability_dph, bias_instability_dph, rtol=0.3)
    assert np.allclose(result.accel_vrw_mps_rthr, vrw, rtol=0.04)
    assert np.allclose(result.accel_bias_instability_ug, bias_instability_ug, rtol=0.3)
    assert np.all(result.gyro_bias_instability_tau_s > 10.0)


def test_filtered_output_reads_arw_where_the_slope_is_minus_half_and_rate_random_walk_where_plus_half() -> (
    None
):
    """A 2 Hz first-order filter flattens σ(τ) below ~0.5 s, so the −½ line starts later on the curve; a
    rate random walk of 30 °/h/√h rises at +½ beyond a few hundred seconds."""
    rng = np.random.default_rng(23)
    rate_hz, n = 20.0, 144_000  # 2 h
    arw_deg_rthr, rrw_dph_rthr = 0.05, 30.0
    white = _white(rng, n, rate_hz, arw_deg_rthr * 60.0)
    alpha = 1.0 - np.exp(-2.0 * np.pi * 2.0 / rate_hz)
    filtered = signal.lfilter([alpha], [1.0, alpha - 1.0], white, axis=0)
    walk = np.cumsum(rng.normal(0.0, rrw_dph_rthr / 60.0 / np.sqrt(rate_hz), (n, 3)), axis=0)
    gyro_dph = filtered + walk
    accel_g = _white(rng, n, rate_hz, 0.02 / 60.0 / G0_MPS2)
    result = analyse_noise(gyro_dph / 3600.0, accel_g, rate_hz)
    assert np.allclose(result.gyro_arw_deg_rthr, arw_deg_rthr, rtol=0.1)
    assert np.allclose(result.gyro_rate_random_walk_dph_rthr, rrw_dph_rthr, rtol=0.35)
    white_only = analyse_noise(white / 3600.0, accel_g, rate_hz)
    assert np.all(np.isnan(white_only.gyro_rate_random_walk_dph_rthr))
    assert white_only.to_json()["gyro_rate_random_walk_dph_rthr"] == [None, None, None]


def test_short_or_malformed_records_are_rejected() -> None:
    with pytest.raises(ValueError, match="at least 100 samples"):
        allan_deviation(np.zeros((50, 3)), 100.0, "deg/h")
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        allan_deviation(np.zeros(500), 100.0, "deg/h")
    with pytest.raises(ValueError, match="rate_hz"):
        allan_deviation(np.zeros((500, 3)), 0.0, "deg/h")
