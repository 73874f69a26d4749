"""docs/calibration.schema.json: generated from the model, and it rejects what the model rejects."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from procedures.model.calibration import assemble_calibration
from procedures.model.calibration_json import json_schema_text
from tests.procedures.calpoints import campaign_points

SCHEMA_PATH = Path(__file__).resolve().parents[3] / "docs" / "calibration.schema.json"
NOISE = {
    "record_s": 7200.0,
    "rate_hz": 200.0,
    **{
        name: [1.0, 2.0, 3.0]
        for name in (
            "gyro_arw_deg_rthr",
            "gyro_bias_instability_dph",
            "gyro_bias_instability_tau_s",
            "gyro_rate_random_walk_dph_rthr",
            "accel_vrw_mps_rthr",
            "accel_bias_instability_ug",
            "accel_bias_instability_tau_s",
        )
    },
}


def published() -> dict[str, Any]:
    schema: dict[str, Any] = json.loads(SCHEMA_PATH.read_text(encoding="utf-8"))
    return schema


def test_the_published_schema_is_the_models() -> None:
    assert SCHEMA_PATH.read_text(encoding="utf-8") == json_schema_text(), (
        "docs/calibration.schema.json is stale: "
        "python -m procedures.model.calibration_json docs/calibration.schema.json"
    )


def test_the_schema_is_a_json_schema_2020_12() -> None:
    jsonschema.Draft202012Validator.check_schema(published())


@pytest.fixture(scope="module")
def assembled() -> dict[str, Any]:
    """A calibration with a validation point (a model validation error) and a noise record."""
    calibration = assemble_calibration(
        campaign_points(),
        imu={"model": "SIM-FOG", "serial": "0001"},
        station={"latitude_deg": 30.5, "height_m": 50.0, "gravity_mps2": 9.79345},
        procedure={"name": "quick", "sha256": "0" * 64},
        campaign={"start_ns": 0, "end_ns": 1},
        software_version="test",
        noise=NOISE,
    )
    data: dict[str, Any] = json.loads(calibration.dumps())
    return data


def test_an_assembled_calibration_validates(assembled: dict[str, Any]) -> None:
    assert assembled["temperature_model"]["quality"]["validation_error"] != {}
    assert assembled["noise"] is not None
    jsonschema.validate(assembled, published())


@pytest.mark.parametrize(
    "where",
    [
        ("temperature_model", "families", "gyro.misalignment_urad", "values", 0, 0, 1),
        ("temperature_model", "quality", "validation_error", "accel.bias_ug", "pli", 2),
        ("noise", "gyro_arw_deg_rthr", 0),
        ("station", "gravity_mps2"),
    ],
)
def test_text_where_a_number_belongs_fails(assembled: dict[str, Any], where: tuple[Any, ...]) -> None:
    data = json.loads(json.dumps(assembled))
    parent = data
    for key in where[:-1]:
        parent = parent[key]
    parent[where[-1]] = str(parent[where[-1]])
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(data, published())
