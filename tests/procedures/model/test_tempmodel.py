"""Temperature model: PLI, polynomials, leave-one-out, method choice (docs/fitter.md, §6)."""

from __future__ import annotations

import numpy as np
import pytest

from procedures.coefficients import MODELLED_FAMILIES
from procedures.model.tempmodel import (
    TemperatureModel,
    TemperatureModelOptions,
    fit_family,
)
from tests.procedures.calpoints import campaign_points, make_point, smooth_truth

NODES_C = np.array([-10.0, 5.0, 20.0, 30.0, 40.0])


def _fit_scalar(values: np.ndarray, choice: str = "pli", extrapolation: str = "clamp", temps=NODES_C):
    columns = values.reshape(len(temps), -1)
    return fit_family("gyro.bias_dph", temps, columns, np.ones_like(columns), choice, extrapolation)


@pytest.mark.parametrize("extrapolation", ["clamp", "linear"])
def test_pli_reproduces_every_node_exactly(extrapolation: str) -> None:
    points = campaign_points(validation_c=None)
    model = TemperatureModel.fit(points, TemperatureModelOptions(extrapolation=extrapolation))
    temps = np.array([p["imu_temperature_c"] for p in points])
    for family in MODELLED_FAMILIES:
        expected = np.array([smooth_truth(family, t) for t in temps])
        assert np.array_equal(model.evaluate(family, temps), expected), family


def test_evaluate_shapes_and_end_policies() -> None:
    values = np.array([1.0, 2.0, 4.0, 4.0, 3.0])
    clamp = _fit_scalar(values, extrapolation="clamp")
    linear = _fit_scalar(values, extrapolation="linear")
    below, above = np.array([-30.0]), np.array([60.0])
    assert clamp.evaluate_flat(below)[0, 0] == 1.0 and clamp.evaluate_flat(above)[0, 0] == 3.0
    # Along the end segments: slope 1/15 below, -1/10 above.
    assert linear.evaluate_flat(below)[0, 0] == pytest.approx(1.0 - 20.0 / 15.0)
    assert linear.evaluate_flat(above)[0, 0] == pytest.approx(3.0 - 2.0)
    model = TemperatureModel.fit(campaign_points(validation_c=None))
    assert model.evaluate("gyro.bias_dph", np.linspace(-20, 60, 7)).shape == (7, 3)
    assert model.evaluate("accel.misalignment_urad", np.linspace(-20, 60, 7)).shape == (7, 3, 3)


def test_pli_leave_one_out_uses_the_extrapolation_policy_at_the_ends() -> None:
    values = np.array([30.0, 15.0, 0.0, 10.0, 20.0])  # |T - 20|: a kink at 20 °C
    clamp = _fit_scalar(values, extrapolation="clamp")
    linear = _fit_scalar(values, extrapolation="linear")
    # Left out: -10 (clamp predicts 15, linear 30), 5 (exact), 20 (predicts 12), 30 (exact),
    # 40 (clamp 10, linear 20).
    assert clamp.loo_rms["pli"][0] == pytest.approx(np.sqrt((15**2 + 12**2 + 10**2) / 5))
    assert linear.loo_rms["pli"][0] == pytest.approx(np.sqrt(12**2 / 5))


def test_cubic_truth_cubic_leave_one_out_beats_pli() -> None:
    def cubic(t: np.ndarray) -> np.ndarray:
        x = t - 15.0
        return 0.5 + 0.01 * x - 4e-4 * x**2 + 2e-5 * x**3

    model = _fit_scalar(cubic(NODES_C), choice="auto", extrapolation="linear")
    assert model.loo_rms["poly3"][0] < 1e-9 < model.loo_rms["pli"][0]
    assert model.method == "poly3"
    grid = np.linspace(-10, 40, 101)
    assert np.allclose(model.evaluate_flat(grid, "poly3")[:, 0], cubic(grid), atol=1e-12)


def test_under_clamp_polynomial_leave_one_out_clamps_the_left_out_end_nodes() -> None:
    # A straight line: poly1 through any four nodes is the line itself, so only the policy at the ends
    # separates it from PLI. Clamped, both predict a left-out end node by its neighbour's value.
    values = 0.5 * NODES_C
    clamp = _fit_scalar(values, extrapolation="clamp")
    linear = _fit_scalar(values, extrapolation="linear")
    ends = np.sqrt((7.5**2 + 5.0**2) / 5)
    assert clamp.loo_rms["pli"][0] == pytest.approx(ends)
    assert clamp.loo_rms["poly1"][0] == pytest.approx(ends)
    assert linear.loo_rms["poly1"][0] < 1e-12 and linear.loo_rms["pli"][0] < 1e-12


def test_kinked_truth_pli_beats_the_linear_fit() -> None:
    def kinked(t: np.ndarray) -> np.ndarray:
        return np.where(t < 20.0, 0.2 * (20.0 - t), 0.0) + 0.01 * t

    model = _fit_scalar(kinked(NODES_C), choice="auto", extrapolation="linear")
    assert model.loo_rms["pli"][0] < model.loo_rms["poly1"][0]
    assert model.method == "pli"


def test_quadratic_scale_factor_case_of_calibration_math_3_2() -> None:
    """§3.2's quadratic SF curve (curvature 1/36 ppm/°C² reproduces its table), noise-free columns."""

    def truth(t: np.ndarray) -> np.ndarray:
        return 40.0 + (t - 12.0) ** 2 / 36.0

    model = _fit_scalar(truth(NODES_C), extrapolation="linear")
    grid = np.linspace(-10.0, 40.0, 5001)
    outside = np.array([-20.0, 50.0])
    expected = {  # method: (RMS in range, max in range, max extrapolating to -20/+50), ppm
        "pli": (0.94, 1.56, 6.94),
        "poly1": (6.06, 8.91, 25.5),
        "poly2": (0.0, 0.0, 0.0),
        "poly3": (0.0, 0.0, 0.0),
    }
    for method, (rms, worst, extrapolated) in expected.items():
        error = model.evaluate_flat(grid, method)[:, 0] - truth(grid)
        error_out = model.evaluate_flat(outside, method)[:, 0] - truth(outside)
        assert np.sqrt(np.mean(error**2)) == pytest.approx(rms, abs=0.011), method
        assert np.max(np.abs(error)) == pytest.approx(worst, abs=0.011), method
        assert np.max(np.abs(error_out)) == pytest.approx(extrapolated, abs=0.06), method


def test_quadratic_scale_factor_case_with_node_noise() -> None:
    """§3.2 with node σ = 5 ppm: RMS in range 3.94 / 6.61 / 3.14 / 3.81 ppm (PLI, poly1..3), the
    mean over Monte-Carlo trials of each trial's RMS error."""
    rng = np.random.default_rng(32)
    trials = 1500
    truth_nodes = 40.0 + (NODES_C - 12.0) ** 2 / 36.0
    noisy = truth_nodes[:, None] + rng.normal(0.0, 5.0, (5, trials))
    model = fit_family("gyro.scale_factor_ppm", NODES_C, noisy, np.full_like(noisy, 5.0), "pli", "linear")
    grid = np.linspace(-10.0, 40.0, 201)
    truth_grid = 40.0 + (grid - 12.0) ** 2 / 36.0
    for method, rms in {"pli": 3.94, "poly1": 6.61, "poly2": 3.14, "poly3": 3.81}.items():
        error = model.evaluate_flat(grid, method) - truth_grid[:, None]
        per_trial_rms = np.sqrt(np.mean(error**2, axis=0))
        assert np.mean(per_trial_rms) == pytest.approx(rms, rel=0.03), method


def test_polynomial_degrees_follow_the_number_of_points() -> None:
    temps = np.array([0.0, 20.0, 40.0])
    model = _fit_scalar(np.array([1.0, 2.0, 5.0]), temps=temps)
    assert model.polynomials["poly1"] is not None
    assert model.polynomials["poly2"] is None and model.loo_rms["poly3"] is None
    with pytest.raises(ValueError, match="poly3 needs at least 5"):
        _fit_scalar(np.array([1.0, 2.0, 5.0]), choice="poly3", temps=temps)


def test_misalignment_constant_is_the_weighted_mean() -> None:
    points = campaign_points(validation_c=None)
    for k, point in enumerate(points):
        point["sigma"]["gyro"]["misalignment_urad"] = (np.full((3, 3), 1.0 + k) * (1 - np.eye(3))).tolist()
    model = TemperatureModel.fit(points, TemperatureModelOptions(misalignment="constant"))
    family = model.families["gyro.misalignment_urad"]
    assert family.method == "constant"
    values = np.array([p["gyro"]["misalignment_urad"][0][1] for p in points])
    weights = 1.0 / (1.0 + np.arange(5)) ** 2
    expected = np.sum(weights * values) / np.sum(weights)
    evaluated = model.evaluate("gyro.misalignment_urad", np.array([-40.0, 20.0, 90.0]))
    assert np.allclose(evaluated[:, 0, 1], expected, rtol=1e-13)
    assert np.all(evaluated[:, [0, 1, 2], [0, 1, 2]] == 0.0)
    assert model.families["gyro.bias_dph"].method == "pli"


def test_null_elements_use_the_other_nodes_and_stay_null_when_never_measured() -> None:
    points = campaign_points(validation_c=None)
    points[2]["gyro"]["bias_dph"][0] = None
    for point in points:
        point["accel"]["bias_ug"][1] = None
    model = TemperatureModel.fit(points)
    t_mid = points[2]["imu_temperature_c"]
    left, right = points[1]["imu_temperature_c"], points[3]["imu_temperature_c"]
    v_left, v_right = points[1]["gyro"]["bias_dph"][0], points[3]["gyro"]["bias_dph"][0]
    expected = v_left + (v_right - v_left) * (t_mid - left) / (right - left)
    assert model.evaluate("gyro.bias_dph", [t_mid])[0, 0] == pytest.approx(expected, rel=1e-12)
    assert np.isnan(model.evaluate("accel.bias_ug", [t_mid])[0, 1])
    assert json_null_free(model)


def json_null_free(model: TemperatureModel) -> bool:
    """The JSON of the model holds None, never NaN."""
    text = repr(model.families_json())
    return "nan" not in text and "None" in text


def test_repeated_setpoint_is_one_node() -> None:
    points = campaign_points(validation_c=None)
    repeat = make_point(5, 20.0, points[2]["imu_temperature_c"] + 0.04)
    points.append(repeat)
    model = TemperatureModel.fit(points)
    family = model.families["gyro.bias_dph"]
    assert family.nodes_c.size == 5
    assert family.nodes_c[2] == pytest.approx(points[2]["imu_temperature_c"] + 0.02)


def test_validation_points_are_left_out_and_scored() -> None:
    points = campaign_points()
    model = TemperatureModel.fit(points)
    validation = [p for p in points if p["validation"]]
    assert model.families["gyro.bias_dph"].nodes_c.size == 5
    errors = model.validation_error(validation)
    t = validation[0]["imu_temperature_c"]
    for method in ("pli", "poly1", "poly2", "poly3"):
        predicted = model.evaluate("gyro.bias_dph", [t], method)[0]
        assert np.allclose(
            errors["gyro.bias_dph"][method], np.abs(predicted - smooth_truth("gyro.bias_dph", t))
        )
    # The smooth truth is cubic: poly3 is exact where PLI is not.
    assert np.all(errors["gyro.bias_dph"]["poly3"] < 1e-9)
    assert np.all(errors["gyro.bias_dph"]["pli"] > 1e-6)


def test_json_round_trip_evaluates_identically() -> None:
    model = TemperatureModel.fit(
        campaign_points(), TemperatureModelOptions(methods={"gyro.bias_dph": "poly3"}, extrapolation="linear")
    )
    again = TemperatureModel.from_json({"extrapolation": "linear", "families": model.families_json()})
    temps = np.linspace(-30.0, 70.0, 41)
    for family in MODELLED_FAMILIES:
        assert np.array_equal(again.evaluate(family, temps), model.evaluate(family, temps)), family


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"extrapolation": "nearest"}, "extrapolation"),
        ({"default_method": "spline"}, "default_method"),
        ({"methods": {"gyro.bias": "pli"}}, "unknown family"),
        ({"misalignment": "zero"}, "misalignment"),
    ],
)
def test_bad_options_are_one_line_errors(options: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TemperatureModelOptions(**options)


def test_no_model_points_is_an_error() -> None:
    with pytest.raises(ValueError, match="no non-validation"):
        TemperatureModel.fit([make_point(0, 20.0, 25.0, validation=True)])
