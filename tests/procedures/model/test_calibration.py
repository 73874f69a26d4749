"""calibration.json assembly (docs/calibration-json.md): uncertainty, limits, model, deterministic JSON."""

from __future__ import annotations

import copy
import json
import math
from typing import Any

import numpy as np
import pytest

from drivers.station import Uncertainty
from procedures.coefficients import MODELLED_FAMILIES
from procedures.estimate.segment import StationInfo
from procedures.model.calibration import (
    AcceptanceLimit,
    acceptance_from_mapping,
    assemble_calibration,
)
from procedures.model.calibration_json import Calibration, dumps_calibration
from procedures.model.tempmodel import TemperatureModelOptions
from tests.procedures.calpoints import campaign_points

BUDGET = Uncertainty(
    misalignment_urad=50.0,
    gyro_scale_factor_ppm=3.0,
    accel_scale_factor_ppm=2.0,
    gyro_bias_dph=0.05,
    accel_bias_ug=4.0,
    time_base_ppm=4.0,
)


NOISE = {
    "record_s": 7200.0,
    "rate_hz": 200.0,
    "gyro_arw_deg_rthr": [0.02, 0.021, 0.019],
    "gyro_bias_instability_dph": [0.05, 0.06, 0.04],
    "gyro_bias_instability_tau_s": [100.0, 120.0, 90.0],
    "gyro_rate_random_walk_dph_rthr": [0.01, None, 0.02],
    "accel_vrw_mps_rthr": [0.01, 0.01, 0.01],
    "accel_bias_instability_ug": [5.0, 6.0, 4.0],
    "accel_bias_instability_tau_s": [60.0, 80.0, 70.0],
}


def _assemble(points: list[dict[str, Any]], **overrides: Any) -> Calibration:
    arguments: dict[str, Any] = {
        "imu": {"model": "SIM-FOG", "serial": "0001"},
        "station": StationInfo(30.5, 50.0, 9.79345),
        "procedure": {"name": "full_temperature_tripartite", "sha256": "f" * 64},
        "campaign": {"start_ns": 1_767_225_600_000_000_000, "end_ns": 1_767_300_000_000_000_000},
        "software_version": "0.1.0",
        "systematic": BUDGET,
        "noise": NOISE,
    }
    arguments.update(overrides)
    return assemble_calibration(points, **arguments)


def _file(points: list[dict[str, Any]], **overrides: Any) -> dict[str, Any]:
    """The calibration as its file holds it."""
    loaded: dict[str, Any] = json.loads(_assemble(points, **overrides).dumps())
    return loaded


def test_top_level_shape_and_point_order() -> None:
    points = campaign_points()
    shuffled = [points[k] for k in (3, 5, 0, 4, 1, 2)]
    calibration = _file(shuffled)
    assert list(calibration) == [
        "format",
        "software_version",
        "imu",
        "station",
        "procedure",
        "campaign",
        "points",
        "temperature_model",
        "noise",
    ]
    assert calibration["format"] == "fogcal-calibration/1"
    assert calibration["station"] == {"latitude_deg": 30.5, "height_m": 50.0, "gravity_mps2": 9.79345}
    assert [p["index"] for p in calibration["points"]] == [0, 1, 2, 3, 4, 5]
    point = calibration["points"][0]
    assert list(point) == [
        "index",
        "setpoint_c",
        "imu_temperature_c",
        "validation",
        "gyro",
        "accel",
        "lever_arm_m",
        "sigma",
        "expanded_uncertainty_k2",
        "unobservable",
        "noise",
        "quality",
        "thermal_rate",
    ]
    model = calibration["temperature_model"]
    assert list(model) == ["extrapolation", "quality", "families"]
    assert sorted(model["families"]) == sorted(MODELLED_FAMILIES)
    family = model["families"]["gyro.bias_dph"]
    assert family["method"] == "pli" and len(family["nodes_c"]) == 5
    assert set(family["loo_rms"]) >= {"pli", "poly1", "poly2", "poly3"}


def test_expanded_uncertainty_combines_sigma_and_the_budget() -> None:
    points = campaign_points()
    points[0]["sigma"]["gyro"]["bias_dph"] = [0.01, None, 0.03]
    calibration = _file(points)
    expanded = calibration["points"][0]["expanded_uncertainty_k2"]
    assert expanded["gyro"]["bias_dph"][0] == pytest.approx(2 * math.hypot(0.01, 0.05))
    assert expanded["gyro"]["bias_dph"][1] is None
    assert expanded["gyro"]["scale_factor_ppm"][0] == pytest.approx(2 * math.sqrt(1.0 + 9.0 + 16.0))
    assert expanded["accel"]["scale_factor_ppm"][2] == pytest.approx(2 * math.hypot(1.0, 2.0))
    assert expanded["accel"]["bias_ug"][1] == pytest.approx(2 * math.hypot(1.0, 4.0))
    misalignment = np.array(expanded["gyro"]["misalignment_urad"])
    assert np.all(np.diag(misalignment) == 0.0)
    assert misalignment[0, 1] == pytest.approx(2 * math.hypot(1.0, 50.0))
    assert expanded["gyro"]["asymmetry_ppm"] == [2.0, 2.0, 2.0]  # σ = 1, no systematic term
    assert list(expanded) == ["gyro", "accel"]


def test_acceptance_limits_judge_points_and_the_model() -> None:
    points = campaign_points()
    points[4]["gyro"]["bias_dph"][1] = 25.0
    limits = {
        "gyro.bias_dph": {"max_abs": 20.0, "max_validation_error": 1e-9},
        "accel.scale_factor_ppm": AcceptanceLimit(max_expanded_k2=5.0, max_validation_error=1e3),
    }
    calibration = _file(points, acceptance=limits)
    failing = calibration["points"][4]
    check = failing["quality"]["checks"]["acceptance.gyro.bias_dph"]
    assert check == {"value": 25.0, "limit": 20.0, "pass": False}
    assert failing["quality"]["pass"] is False
    assert failing["quality"]["checks"]["residual_rms"]["pass"] is True
    passing = calibration["points"][0]["quality"]
    assert passing["pass"] is True
    assert passing["checks"]["acceptance.accel.scale_factor_ppm.expanded_k2"]["value"] == pytest.approx(
        2 * math.hypot(1.0, 2.0)
    )
    quality = calibration["temperature_model"]["quality"]
    assert quality["validation_points"] == [5]
    assert quality["checks"]["acceptance.gyro.bias_dph.validation_error"]["pass"] is False
    assert quality["checks"]["acceptance.accel.scale_factor_ppm.validation_error"]["pass"] is True
    assert quality["pass"] is False
    assert set(quality["validation_error"]["gyro.bias_dph"]) >= {"pli", "poly1", "poly2", "poly3"}


def test_validation_point_is_kept_out_of_the_model() -> None:
    points = campaign_points()
    with_validation = _file(points)
    without = _file(points[:5])
    assert with_validation["temperature_model"]["families"] == without["temperature_model"]["families"]
    assert with_validation["points"][5]["validation"] is True
    assert without["temperature_model"]["quality"]["validation_error"] == {}


def test_method_choice_is_recorded() -> None:
    calibration = _file(
        campaign_points(),
        temperature_model=TemperatureModelOptions(default_method="auto", misalignment="constant"),
    )
    families = calibration["temperature_model"]["families"]
    # The synthetic truth is cubic: auto picks poly3 (zero leave-one-out error).
    assert families["gyro.bias_dph"]["method"] == "poly3"
    assert families["accel.misalignment_urad"]["method"] == "constant"


def test_dumps_is_strict_exact_and_deterministic() -> None:
    points = campaign_points()
    points[1]["quality"]["checks"]["odd"] = {"value": float("nan"), "limit": float("inf"), "pass": False}
    calibration = _assemble(points)
    text = calibration.dumps()
    assert text.endswith("}\n")
    assert text == _assemble(copy.deepcopy(points)).dumps()

    def refuse(constant: str) -> None:
        raise AssertionError(f"non-strict JSON constant {constant}")

    loaded = json.loads(text, parse_constant=refuse)
    assert loaded["points"][1]["quality"]["checks"]["odd"] == {"value": None, "limit": None, "pass": False}
    assert loaded["points"][2]["gyro"]["bias_dph"] == points[2]["gyro"]["bias_dph"]
    assert loaded["temperature_model"]["families"] == json.loads(
        json.dumps(calibration.temperature_model.families.model_dump(by_alias=True))
    )
    assert dumps_calibration({"a": [0.1, 1e-300, 123456789.123456789, -0.0]}) == (
        '{\n  "a": [0.1, 1e-300, 123456789.12345679, -0.0]\n}\n'
    )


def test_bad_input_is_a_clear_error() -> None:
    points = campaign_points()
    del points[2]["imu_temperature_c"]
    with pytest.raises(ValueError, match=r"points\[2\]: missing field 'imu_temperature_c'"):
        _assemble(points)
    points = campaign_points()
    points[3]["index"] = 1
    with pytest.raises(ValueError, match="index 1 appears more than once"):
        _assemble(points)
    with pytest.raises(ValueError, match="unknown coefficient"):
        acceptance_from_mapping({"gyro.drift": {"max_abs": 1.0}})
    with pytest.raises(ValueError, match="unknown limit 'max'"):
        acceptance_from_mapping({"gyro.bias_dph": {"max": 1.0}})
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="time_base_ppm"):
            Uncertainty(time_base_ppm=bad)
