"""The truth file: schema, defaults, errors with file:line: field, YAML round trip."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.config import ConfigError
from simulators.truth import (
    FIXTURE_PLACES_M,
    AxisCoefficients,
    Misalignment,
    Truth,
    default_truth,
    evaluate,
    load_truth,
    parse_truth,
    truth_family,
)

DOCS = Path(__file__).resolve().parents[2] / "docs" / "truth.md"


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "truth.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def test_design_example_loads(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """\
imu:     {rate_hz: 200, lever_arm_m: [0.02, -0.01, 0.0]}
gyro:    {bias_dph: {x: [1.5, 0.02, -4e-4], y: 0.8, z: -2.0},
          scale_factor_ppm: {x: 150, y: [-80, 2.0], z: 40},
          misalignment_urad: {xy: 120, xz: -80, yx: 40, yz: 60, zx: -30, zy: 90},
          arw_deg_rthr: 0.02, bias_instability_dph: 0.05}
accel:   {vrw_mps_rthr: 0.02, bias_instability_ug: 10}
thermal: {time_constant_s: 1500, self_heating_c: 6.0}
table:   {tilt_arcsec: [20, -15], azimuth_deg: 37, rate_error_ppm: 5}
station: {latitude_deg: 30.5, height_m: 50}
""",
    )
    truth = load_truth(path)
    assert truth.gyro.bias_dph.x == (1.5, 0.02, -4e-4)
    assert truth.gyro.bias_dph.y == 0.8
    assert truth.gyro.scale_factor_ppm.y == (-80.0, 2.0)
    assert truth.gyro.arw_deg_rthr.z == 0.02
    assert truth.gyro.bias_instability_dph.x == 0.05
    assert truth.station.gravity_mps2 is None


def test_partial_mapping_keeps_other_axes_default_and_scalar_sets_all() -> None:
    truth = parse_truth("gyro: {bias_dph: {y: 4}, scale_factor_ppm: [10, 1]}\naccel: {bias_ug: 5}")
    default = default_truth()
    assert truth.gyro.bias_dph == AxisCoefficients(
        x=default.gyro.bias_dph.x, y=4.0, z=default.gyro.bias_dph.z
    )
    assert truth.gyro.scale_factor_ppm == AxisCoefficients(x=(10.0, 1.0), y=(10.0, 1.0), z=(10.0, 1.0))
    assert truth.accel.bias_ug == AxisCoefficients(x=5.0, y=5.0, z=5.0)
    assert truth.accel.misalignment_urad == default.accel.misalignment_urad


def test_empty_file_is_the_default(tmp_path: Path) -> None:
    assert load_truth(write(tmp_path, "")) == default_truth()


def test_defaults_are_a_small_low_precision_fog_imu() -> None:
    truth = default_truth()
    for axis in "xyz":
        bias = abs(evaluate(getattr(truth.gyro.bias_dph, axis), 20.0))
        assert 0.3 <= bias <= 3.0
        assert 0.005 <= getattr(truth.gyro.arw_deg_rthr, axis) <= 0.05
        assert 50 <= abs(evaluate(getattr(truth.gyro.scale_factor_ppm, axis), 20.0)) <= 500
        assert 20 <= abs(evaluate(getattr(truth.accel.bias_ug, axis), 20.0)) <= 300
    assert truth.imu.rate_hz == 200.0
    assert truth.thermal.time_constant_s == 1500.0 and truth.thermal.self_heating_c == 6.0
    assert truth.station.latitude_deg == 30.5 and truth.station.height_m == 50.0
    for key in Misalignment.model_fields:
        assert 10 <= abs(evaluate(getattr(truth.gyro.misalignment_urad, key), 20.0)) <= 300


def test_to_yaml_round_trips(tmp_path: Path) -> None:
    truth = parse_truth("gyro: {bias_dph: {x: [1, 0.1, 1e-17]}}\nstation: {gravity_mps2: 9.7934512345678}")
    assert load_truth(write(tmp_path, truth.to_yaml())) == truth
    assert parse_truth(default_truth().to_yaml()) == default_truth()


coefficient = st.one_of(
    st.floats(-1e6, 1e6, allow_nan=False),
    st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=1, max_size=4),
)


@settings(max_examples=40, deadline=None)
@given(x=coefficient, y=coefficient, lat=st.floats(-90, 90))
def test_to_yaml_round_trips_any_values(x: float | list[float], y: float | list[float], lat: float) -> None:
    truth = Truth.model_validate(
        {"gyro": {"bias_dph": {"x": x}, "misalignment_urad": {"zy": y}}, "station": {"latitude_deg": lat}}
    )
    assert parse_truth(truth.to_yaml()) == truth


@pytest.mark.parametrize(
    ("text", "line", "field", "words"),
    [
        ("gyro:\n  bias_dph:\n    x: fast\n", 3, "gyro.bias_dph.x", "polynomial"),
        ("gyro:\n  bias_dph: {w: 1}\n", 2, "gyro.bias_dph.w", "unknown key"),
        ("gyro:\n  bias_dph:\n    z: []\n", 3, "gyro.bias_dph.z", "non-empty list"),
        ("accel:\n  vrw_mps_rthr: -0.1\n", 2, "accel.vrw_mps_rthr", ">= 0"),
        ("accel:\n  bias_ug: [1, x]\n", 2, "accel.bias_ug", "constant first) (got [1, 'x'])"),
        ("imu:\n  rate_hz: 3\n", 2, "imu.rate_hz", "whole number of nanoseconds"),
        ("imu:\n  rate_hz: 200\n  lever_arm_m: [1, 2]\n", 3, "imu.lever_arm_m", "list of 3 numbers"),
        ("imu:\n  lever_arm_m: [1.5, 0, 0]\n", 2, "imu.lever_arm_m", "within ±1 m"),
        ("table:\n  tilt_arcsec: 20\n", 2, "table.tilt_arcsec", "list of 2 numbers"),
        ("thermal:\n  time_constant_s: 0\n", 2, "thermal.time_constant_s", "> 0"),
        ("imu:\n  output_filter_hz: 0\n", 2, "imu.output_filter_hz", "> 0"),
        ("gyro:\n  rate_random_walk_dph_rthr: -1\n", 2, "gyro.rate_random_walk_dph_rthr", ">= 0"),
        ("table:\n  speed: 3\n", 2, "table.speed", "unknown key"),
        ("station:\n  latitude_deg: 95\n", 2, "station.latitude_deg", "<= 90"),
        ("gyro:\n  misalignment_urad: {xx: 3}\n", 2, "gyro.misalignment_urad.xx", "unknown key"),
        ("seed: 4\n", 1, "seed", "unknown key"),
    ],
)
def test_bad_files_give_one_line_errors(tmp_path: Path, text: str, line: int, field: str, words: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as caught:
        load_truth(path)
    message = str(caught.value)
    assert message.startswith(f"{path}:{line}: {field}: "), message
    assert words in message
    assert "\n" not in message
    assert "more problem" not in message


def test_missing_file_and_bad_yaml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="file not found"):
        load_truth(tmp_path / "absent.yaml")
    with pytest.raises(ConfigError, match="YAML syntax"):
        load_truth(write(tmp_path, "gyro: {bias_dph: [1, 2\n"))


def test_evaluate_is_a_polynomial_in_t_minus_20() -> None:
    assert evaluate((1.0, 2.0, 3.0), 22.0) == pytest.approx(1.0 + 2.0 * 2.0 + 3.0 * 4.0)
    assert evaluate(4.5, -40.0) == 4.5


def _keys(model: type, prefix: str = "") -> list[str]:
    from pydantic import BaseModel

    out: list[str] = []
    for name, info in model.model_fields.items():
        annotation = info.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel) and prefix == "":
            out.append(name)
            out += _keys(annotation, name + ".")
        else:
            out.append(prefix + name)
    return out


def test_docs_list_every_key() -> None:
    text = DOCS.read_text(encoding="utf-8")
    for key in _keys(Truth):
        assert f"`{key.split('.')[-1]}`" in text, key


UNITS_TRUTH = """\
thermal: {time_constant_s: 900}
units:
  - imu: {serial: A}
    gyro: {bias_dph: 3.0}
  - imu: {serial: B, lever_arm_m: [0.05, 0.05, 0]}
    accel: {bias_ug: -50}
"""


def test_units_share_the_lab_and_keep_their_own_imu() -> None:
    truth = parse_truth(UNITS_TRUTH)
    a, b = truth.unit_truths()
    assert (a.imu.serial, b.imu.serial) == ("A", "B")
    assert a.thermal.time_constant_s == b.thermal.time_constant_s == 900
    assert a.gyro.bias_dph.x == 3.0 and b.gyro.bias_dph == default_truth().gyro.bias_dph
    assert b.accel.bias_ug.z == -50 and b.imu.lever_arm_m == (0.05, 0.05, 0.0)
    assert parse_truth(truth.to_yaml()) == truth
    assert truth_family(truth, 2, seed=9) == [a, b]
    with pytest.raises(ValueError, match="lists 2 units, not 3"):
        truth_family(truth, 3, seed=9)


@pytest.mark.parametrize(
    ("text", "line", "field", "words"),
    [
        (UNITS_TRUTH + "imu: {serial: C}\n", 1, "", "leave out imu"),
        (UNITS_TRUTH.replace("serial: B", "serial: A"), 5, "units[1].imu.serial", "serials must differ"),
        ("units: []\n", 1, "units", "at least 1"),
    ],
)
def test_bad_units_are_one_line(tmp_path: Path, text: str, line: int, field: str, words: str) -> None:
    with pytest.raises(ConfigError) as caught:
        load_truth(write(tmp_path, text))
    assert (caught.value.line, caught.value.field) == (line, field), str(caught.value)
    assert words in caught.value.message


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 8), st.integers(0, 2**31))
def test_a_family_varies_the_truth_by_seed_and_places_each_unit(count: int, seed: int) -> None:
    family = truth_family(default_truth(), count, seed)
    assert family[0] == default_truth()
    assert [t.imu.serial for t in family] == [f"SIM-{k + 1:04d}" for k in range(count)]
    assert [t.imu.lever_arm_m for t in family] == list(FIXTURE_PLACES_M[:count])
    assert len({t.gyro.bias_dph for t in family}) == count
    assert all(
        t.thermal == family[0].thermal and t.gyro.arw_deg_rthr == family[0].gyro.arw_deg_rthr for t in family
    )
    assert truth_family(default_truth(), count, seed) == family
    assert all(parse_truth(t.to_yaml()) == t for t in family)
