import math
from dataclasses import replace

import numpy as np
import pytest

from orchestrator.soak import (
    NS_PER_S,
    SPAN_FRACTION,
    TWO_TAU_P_VALUE,
    AdaptiveCriteria,
    ApproachFit,
    SoakCriteria,
    SoakMonitor,
    SoakState,
    adaptive_criteria,
    decide,
    fit_approach,
    slope_is_resolvable,
)

CRITERIA = SoakCriteria(
    air_tolerance_c=0.5, slope_c_per_min=0.02, window_s=600, floor_s=3600, timeout_s=4 * 3600
)


def run_first_order(monitor: SoakMonitor, tau_s: float, step_c: float, duration_s: int) -> list[SoakState]:
    states = []
    for t in range(0, duration_s, 10):
        t_ns = t * NS_PER_S
        monitor.add_chamber(t_ns, 20.0 + (0.1 if t > 300 else 5.0), 20.0)
        monitor.add_imu_temperature(t_ns, 20.0 + step_c * math.exp(-t / tau_s))
        states.append(monitor.status().state)
    return states


def test_slope_is_the_least_squares_slope_over_a_full_window() -> None:
    monitor = SoakMonitor(CRITERIA, 0, floor_from_air=True)
    for t in range(0, 700, 10):
        monitor.add_imu_temperature(t * NS_PER_S, 10.0 + 0.05 * t / 60)
    slope = monitor.slope_c_per_min()
    assert slope is not None
    assert math.isclose(slope, 0.05, rel_tol=1e-9)


def test_no_slope_before_a_full_window() -> None:
    monitor = SoakMonitor(CRITERIA, 0, floor_from_air=True)
    for t in range(0, 590, 10):
        monitor.add_imu_temperature(t * NS_PER_S, 10.0)
    assert monitor.slope_c_per_min() is None
    assert monitor.status().state is not SoakState.STABLE


def test_first_order_lag_becomes_stable_only_after_floor_and_slope() -> None:
    # tau 1500 s, 10 °C step: slope 10/1500*60*exp(-t/tau) < 0.02 °C/min needs t > tau*ln(20) ≈ 4494 s.
    monitor = SoakMonitor(CRITERIA, 0, floor_from_air=True)
    states = run_first_order(monitor, 1500.0, 10.0, 8000)
    first_stable = states.index(SoakState.STABLE) * 10
    assert 1500 * math.log(20) < first_stable < 1500 * math.log(20) + 700


def test_timeout_is_reported_and_never_counts_as_stable() -> None:
    criteria = SoakCriteria(0.5, 0.02, 600, 600, timeout_s=1800)
    monitor = SoakMonitor(criteria, 0, floor_from_air=True)
    for t in range(0, 2000, 10):
        monitor.add_chamber(t * NS_PER_S, 25.0, 20.0)
        monitor.add_imu_temperature(t * NS_PER_S, 20.0)
    assert monitor.status().state is SoakState.TIMED_OUT


def test_coarse_temperature_relies_on_air_and_floor() -> None:
    criteria = SoakCriteria(0.5, 0.02, 600, 1200, 7200, use_slope=False)
    monitor = SoakMonitor(criteria, 0, floor_from_air=True)
    for t in range(0, 1300, 10):
        monitor.add_chamber(t * NS_PER_S, 20.1, 20.0)
    assert monitor.status().state is SoakState.STABLE


def test_restabilisation_floor_counts_from_start() -> None:
    criteria = SoakCriteria(None, 0.02, 600, 900, 7200)
    monitor = SoakMonitor(criteria, 1000 * NS_PER_S, floor_from_air=False)
    for t in range(1000, 1890, 10):
        monitor.add_imu_temperature(t * NS_PER_S, 20.0)
    assert monitor.status().state is SoakState.WAITING_FLOOR
    for t in range(1890, 1910, 10):
        monitor.add_imu_temperature(t * NS_PER_S, 20.0)
    assert monitor.status().state is SoakState.STABLE


def test_a_slope_is_judged_only_when_a_temperature_step_is_finer_than_the_allowed_change() -> None:
    # 0.02 °C/min over 10 min allows 0.2 °C: whole degrees cannot show it, 0.01 °C steps can.
    assert not slope_is_resolvable(1.0, CRITERIA.slope_c_per_min, CRITERIA.window_s)
    assert slope_is_resolvable(0.01, CRITERIA.slope_c_per_min, CRITERIA.window_s)
    assert slope_is_resolvable(0.0, CRITERIA.slope_c_per_min, CRITERIA.window_s)  # a float field


ADAPTIVE = AdaptiveCriteria(
    floor_s=300.0,
    bias_allowed_dph=0.04,
    thermal_rate_dph_per_cpm=2.0,
    bias_slope_dph_per_c=None,
    reference="test",
)


def approach(t_s: np.ndarray, amplitudes_c: list[float], taus_s: list[float], seed: int) -> np.ndarray:
    """A readout of 20 °C + Σ A·exp(−t/τ) with 0.003 °C noise in 0.01 °C steps."""
    rng = np.random.default_rng(seed)
    temp_c = 20.0 + sum(a * np.exp(-t_s / tau) for a, tau in zip(amplitudes_c, taus_s, strict=True))
    return np.round(temp_c + rng.normal(0.0, 0.003, len(t_s)), 2)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_one_time_constant_predicts_rate_and_change_within_their_bounds(seed: int) -> None:
    t_s = np.arange(0.0, 1800.0)
    fit = fit_approach(t_s, approach(t_s, [3.0], [1500.0], seed), 0.01)
    assert fit is not None and fit.good and len(fit.taus_s) == 1
    true_rate = -3.0 / 1500.0 * 60.0 * math.exp(-t_s[-1] / 1500.0)
    true_remaining = -3.0 * math.exp(-t_s[-1] / 1500.0)
    assert abs(fit.rate_c_per_min) <= fit.rate_bound_c_per_min
    assert abs(true_rate) <= fit.rate_bound_c_per_min < 1.5 * abs(true_rate)
    assert abs(true_remaining) <= fit.remaining_bound_c < 1.5 * abs(true_remaining)


def test_a_second_time_constant_is_kept_only_when_the_data_need_it() -> None:
    t_s = np.arange(0.0, 1800.0)
    two = fit_approach(t_s, approach(t_s, [3.0, -1.0], [1500.0, 60.0], 1), 0.01)
    assert two is not None and len(two.taus_s) == 2
    assert two.f_p_value is not None and two.f_p_value < TWO_TAU_P_VALUE
    one = fit_approach(t_s, approach(t_s, [3.0], [1500.0], 1), 0.01)
    assert one is not None and len(one.taus_s) == 1
    assert one.f_p_value is not None and one.f_p_value >= TWO_TAU_P_VALUE


def test_a_poor_fit_falls_back_to_the_fixed_criterion() -> None:
    # A temperature that oscillates is no approach to a set point: the fit's residual is far above the
    # readings' noise, and the monitor judges the slope and the fixed floor instead.
    criteria = SoakCriteria(None, 0.02, 600, 3600, 7200, adaptive=ADAPTIVE)
    monitor = SoakMonitor(criteria, 0, floor_from_air=False)
    for t in range(0, 1200):
        monitor.add_imu_temperature(t * NS_PER_S, 20.0 + 0.5 * math.sin(2 * math.pi * t / 400.0))
    status = monitor.status()
    assert status.decision is not None and status.decision.fallback is not None
    assert "poor fit" in status.decision.fallback
    assert status.state is not SoakState.STABLE
    assert status.floor_remaining_s > 0.0  # the fixed floor applies again


def test_adaptive_wait_ends_before_the_fixed_floor_when_the_prediction_allows() -> None:
    # 0.3 °C still to come with τ 1500 s: Ṫ ≈ 0.012 °C/min, |c|·Ṫ ≈ 0.024 °/h < 0.04 from the start.
    criteria = SoakCriteria(None, 0.02, 600, 900, 7200, adaptive=ADAPTIVE)
    fixed = SoakMonitor(replace(criteria, adaptive=None), 0, floor_from_air=False)
    adaptive = SoakMonitor(criteria, 0, floor_from_air=False)
    adaptive.set_resolution(0.01)
    t_s = np.arange(0.0, 1200.0)
    temps = approach(t_s, [0.3], [1500.0], 4)
    stable_at: dict[str, float] = {}
    for t, temp_c in zip(t_s, temps, strict=True):
        for name, monitor in (("fixed", fixed), ("adaptive", adaptive)):
            monitor.add_imu_temperature(round(t) * NS_PER_S, float(temp_c))
            if name not in stable_at and monitor.status().state is SoakState.STABLE:
                stable_at[name] = t
    assert stable_at["fixed"] >= 900.0
    assert ADAPTIVE.floor_s <= stable_at["adaptive"] < 600.0
    decision = adaptive.status().decision
    assert decision is not None and decision.settled and decision.bias_from_rate_dph is not None
    assert decision.bias_from_rate_dph <= ADAPTIVE.bias_allowed_dph


def test_adaptive_wait_keeps_waiting_while_the_rate_implies_too_much_bias() -> None:
    # 5 °C to come with τ 1500 s: Ṫ ≈ 0.2 °C/min, far above 0.04 / 2 = 0.02 °C/min.
    criteria = SoakCriteria(None, 0.02, 600, 60, 7200, adaptive=ADAPTIVE)
    monitor = SoakMonitor(criteria, 0, floor_from_air=False)
    t_s = np.arange(0.0, 1200.0)
    for t, temp_c in zip(t_s, approach(t_s, [5.0], [1500.0], 5), strict=True):
        monitor.add_imu_temperature(round(t) * NS_PER_S, float(temp_c))
    status = monitor.status()
    assert status.state is SoakState.WAITING_SLOPE
    assert status.decision is not None and status.decision.fallback is None and not status.decision.settled


def test_criteria_from_fitted_points() -> None:
    point = {
        "index": 0,
        "imu_temperature_c": 10.0,
        "gyro": {"bias_dph": [1.0, 2.0, 3.0]},
        "sigma": {"gyro": {"bias_dph": [0.2, 0.1, 0.3]}},
        "thermal_rate": {
            "applied_dph_per_cpm": [0.5, -1.0, 0.2],
            "applied_sigma_dph_per_cpm": [0.5, 0.4, 0.3],
        },
    }
    later = {**point, "index": 1, "imu_temperature_c": 20.0, "gyro": {"bias_dph": [1.5, 2.0, 2.0]}}
    kwargs = {"floor_s": 60.0, "bias_fraction": 0.5, "fixed_slope_c_per_min": 0.02, "prior_dph_per_cpm": 2.0}
    before = adaptive_criteria([], **kwargs)
    assert before.bias_allowed_dph == pytest.approx(0.04)
    assert before.thermal_rate_dph_per_cpm == 2.0 and before.bias_slope_dph_per_c is None
    after_one = adaptive_criteria([point], **kwargs)
    assert after_one.bias_allowed_dph == pytest.approx(0.05)
    assert after_one.thermal_rate_dph_per_cpm == pytest.approx(0.5)
    after_two = adaptive_criteria([point, later], **kwargs)
    assert after_two.bias_slope_dph_per_c == pytest.approx(0.1)


def test_a_change_to_come_above_the_span_limit_is_never_allowed() -> None:
    # The bias slope allows 2 °C (0.04 / 0.02), but the point's temperature span limit does not.
    fit = ApproachFit(600.0, (1500.0,), 20.0, -0.001, 0.002, -0.8, 0.9, 0.001, 0.003, None, True)
    loose = replace(ADAPTIVE, bias_slope_dph_per_c=0.02, thermal_rate_dph_per_cpm=1.0)
    assert decide(fit, loose, 0.02).settled
    bounded = adaptive_criteria(
        [],
        floor_s=60.0,
        bias_fraction=0.5,
        fixed_slope_c_per_min=0.02,
        prior_dph_per_cpm=2.0,
        temperature_span_limit_c=1.0,
    )
    assert bounded.change_limit_c == pytest.approx(SPAN_FRACTION * 1.0)
    decision = decide(fit, replace(loose, change_limit_c=bounded.change_limit_c), 0.02)
    assert not decision.settled and decision.change_allowed_c == pytest.approx(0.5)
