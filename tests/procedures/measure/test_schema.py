"""The procedure file: defaults, built-in files, bad files, and the checks against a station."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.config import ConfigError
from drivers.station import Station, load_station
from procedures.coefficients import POINT_FAMILIES
from procedures.measure.limits import check_against_station
from procedures.measure.plan import build_plan, estimated_duration_s
from procedures.measure.schema import (
    BUILTIN_PROCEDURES,
    Procedure,
    builtin_procedure_path,
    load_procedure,
    procedure_from_data,
)

ROOT = Path(__file__).resolve().parents[3]
EXAMPLE_STATION = ROOT / "docs" / "examples" / "station.yaml"
FULL = builtin_procedure_path("full_temperature_tripartite")
FULL_TEXT = FULL.read_text()


@pytest.fixture(scope="module")
def station() -> Station:
    return load_station(EXAMPLE_STATION)


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "procedure.yaml"
    path.write_text(text)
    return path


def _line_of(text: str, needle: str) -> int:
    """1-based line of the first line containing ``needle``."""
    return next(i for i, line in enumerate(text.splitlines(), start=1) if needle in line)


def test_the_default_procedure_is_design_section_5() -> None:
    procedure = load_procedure(FULL)
    defaults = procedure_from_data({"name": "full_temperature_tripartite"}, "defaults.yaml")
    assert procedure.model_dump(exclude={"description"}) == defaults.model_dump(exclude={"description"})
    assert procedure.imu_warmup_min == 30
    assert procedure.temperatures_c == [-10, 5, 20, 30, 40]
    assert procedure.validation_points_c == [] and procedure.repeat_point_c is None
    assert procedure.rate_poses == ["+X", "+Y", "+Z"] and procedure.position_poses == ["-Z"]
    assert procedure.rates_dps == [10, 50, 100] and procedure.abba and procedure.revolutions == 2
    assert (procedure.settle.revolutions, procedure.settle.min_s) == (1, 5)
    assert procedure.static_hold.azimuths_deg == [0, 90, 180, 270] and procedure.static_hold.duration_s == 60
    soak = procedure.soak
    assert (soak.air_tolerance_c, soak.slope_c_per_min, soak.window_min) == (0.5, 0.02, 10)
    assert (soak.min_after_setpoint_min, soak.timeout_h) == (60, 4)
    assert (procedure.restabilise.min_min, procedure.restabilise.slope_c_per_min) == (15, 0.02)
    assert procedure.ramp_c_per_min == 1.0
    assert (
        procedure.temperature_model.method == "pli" and procedure.temperature_model.extrapolation == "clamp"
    )
    assert all(procedure.acceptance.limit_for(family) is None for family in POINT_FAMILIES)
    assert procedure.acceptance.validation_error == {}


@pytest.mark.parametrize("name", BUILTIN_PROCEDURES)
def test_builtin_procedures_load_and_fit_the_example_station(name: str, station: Station) -> None:
    procedure = load_procedure(builtin_procedure_path(name))
    assert procedure.name == name
    check_against_station(procedure, station)


def test_six_position_has_static_holds_in_all_six_poses() -> None:
    procedure = load_procedure(builtin_procedure_path("six_position"))
    assert sorted(procedure.poses) == sorted(["+X", "+Y", "+Z", "-X", "-Y", "-Z"])
    posed = {step.pose for step in build_plan(procedure) if step.kind == "static"}
    assert posed == set(procedure.poses)


def test_quick_is_short_and_keeps_two_rate_magnitudes() -> None:
    procedure = load_procedure(builtin_procedure_path("quick"))
    assert len(procedure.rates_dps) >= 2 and procedure.abba
    assert len(procedure.temperatures_c) == 3
    assert procedure.position_poses == ["-Z"]
    assert estimated_duration_s(build_plan(procedure)) <= 3 * 3600


def test_unknown_builtin_procedure() -> None:
    with pytest.raises(ConfigError, match="built in: full_temperature_tripartite, six_position, quick"):
        builtin_procedure_path("slow")


def test_the_documented_example_loads(tmp_path: Path, station: Station) -> None:
    doc = (ROOT / "docs" / "procedure.md").read_text()
    example = re.search(r"```yaml\n(.*?)```", doc, re.DOTALL)
    assert example is not None
    procedure = load_procedure(_write(tmp_path, example.group(1)))
    assert procedure.acceptance.limit_for("gyro.bias_dph") is not None
    assert procedure.temperature_model.method_for("gyro.bias_dph") == "auto"
    assert procedure.temperature_model.method_for("accel.bias_ug") == "pli"
    check_against_station(procedure, station)


def test_acceptance_limits_by_family(tmp_path: Path) -> None:
    text = "name: a\nacceptance:\n  gyro.bias_dph: {max_abs: 50}\n  validation_error: {accel.bias_ug: 30}\n"
    acceptance = load_procedure(_write(tmp_path, text)).acceptance
    limit = acceptance.limit_for("gyro.bias_dph")
    assert limit is not None and limit.max_abs == 50
    assert acceptance.limit_for("accel.bias_ug") is None
    assert acceptance.validation_error == {"accel.bias_ug": 30}


@pytest.mark.parametrize(
    ("section", "field"),
    [
        ("acceptance:\n  lever_arm_m: {max_abs: 0.1}", "acceptance.lever_arm_m"),
        ("acceptance:\n  validation_error: {lever_arm_m: 5}", "acceptance.validation_error"),
        ("temperature_model:\n  families: {lever_arm_m: pli}", "temperature_model.families"),
    ],
)
def test_no_limit_or_model_for_a_family_the_model_does_not_produce(
    tmp_path: Path, section: str, field: str
) -> None:
    with pytest.raises(ConfigError) as caught:
        load_procedure(_write(tmp_path, f"name: a\n{section}\n"))
    assert caught.value.line == 3 and caught.value.field.startswith(field)


@pytest.mark.parametrize(
    ("temperatures", "model", "line", "field"),
    [
        ("[10, 20, 30]", "{method: poly2}", 3, "temperature_model.method"),
        (
            "[10, 20, 30, 40]",
            "{families: {gyro.bias_dph: poly3}}",
            3,
            "temperature_model.families.gyro.bias_dph",
        ),
    ],
)
def test_a_polynomial_needs_its_degree_plus_two_temperatures_at_load(
    tmp_path: Path, temperatures: str, model: str, line: int, field: str
) -> None:
    # Refused when the file is read, not at the campaign's last step (where it was an internal error).
    text = f"name: a\ntemperatures_c: {temperatures}\ntemperature_model: {model}\n"
    with pytest.raises(ConfigError) as caught:
        load_procedure(_write(tmp_path, text))
    assert (caught.value.line, caught.value.field) == (line, field)
    assert "needs at least" in caught.value.message


def test_a_polynomial_with_enough_temperatures_loads(tmp_path: Path) -> None:
    text = "name: a\ntemperatures_c: [10, 20, 30, 40]\ntemperature_model: {method: poly2}\n"
    assert load_procedure(_write(tmp_path, text)).temperature_model.method == "poly2"


@pytest.mark.parametrize(
    ("old", "new", "anchor", "field", "message"),
    [
        ("rates_dps: [10, 50, 100]", "rates_dps: [10, 50, 100", "accel_dps2", "", "YAML syntax error"),
        ("abba: true", "abba: true\nabab: false", "abab", "abab", "unknown key"),
        (
            "  window_min: 10\n  min_after",
            "  window_mins: 10\n  min_after",
            "window_mins",
            "soak.window_mins",
            "unknown key",
        ),
        ("abba: true", "abba: often", "abba", "abba", "must be true or false"),
        ("revolutions: 2\n", "revolutions: two\n", "revolutions: two", "revolutions", "must be an integer"),
        (
            "revolutions: 2\n",
            "revolutions: 2.5\n",
            "revolutions: 2.5",
            "revolutions",
            "must be a whole number",
        ),
        (
            "rates_dps: [10, 50, 100]",
            "rates_dps: [10, 0, 100]",
            "rates_dps",
            "rates_dps[1]",
            "must be > 0 (got 0)",
        ),
        (
            "max_loss_fraction: 0.001",
            "max_loss_fraction: 1.5",
            "max_loss",
            "max_loss_fraction",
            "must be < 1",
        ),
        ("  method: pli", "  method: spline", "method: spline", "temperature_model.method", "must be one of"),
        (
            "  method: pli",
            "  method: pli\n  families: {gyro.bogus: poly2}",
            "families",
            "temperature_model.families.gyro.bogus",
            "must be one of 'gyro.bias_dph'",
        ),
        ("name: full_temperature_tripartite\n", "", "description:", "name", "required key is missing"),
        (
            "rate_poses: [+X, +Y, +Z]",
            "rate_poses: [+X, +Y, +W]",
            "rate_poses",
            "rate_poses[2]",
            "must be one of",
        ),
        ("rate_poses: [+X, +Y, +Z]", "rate_poses: [+X, +Y]", "rate_poses", "rate_poses", "at least 3"),
        ("rate_poses: [+X, +Y, +Z]", "rate_poses: [+X, +Y, -X]", "rate_poses", "rate_poses", "missing Z"),
        (
            "position_poses: [-Z]",
            "position_poses: [+Z]",
            "position_poses",
            "position_poses[0]",
            "listed twice",
        ),
        ("[-10, 5, 20, 30, 40]", "[-10, 5, 20, 5, 40]", "temperatures_c", "temperatures_c[3]", "distinct"),
        (
            "  azimuths_deg: [0, 90, 180, 270]",
            "  azimuths_deg: [0, 90, 360]",
            "azimuths_deg",
            "static_hold.azimuths_deg[2]",
            "must be < 360",
        ),
        (
            "ramp_c_per_min: 1.0",
            "ramp_c_per_min: 1.0\nrepeat_point_c: 25",
            "repeat_point_c",
            "repeat_point_c",
            "must be one of temperatures_c",
        ),
        (
            "ramp_c_per_min: 1.0",
            "ramp_c_per_min: 1.0\nvalidation_points_c: [12.5, 20]",
            "validation_points_c",
            "validation_points_c[1]",
            "is a model temperature",
        ),
        (
            "max_attempts: 3",
            "max_attempts: 3\nnoise_record: {point: 9}",
            "noise_record",
            "noise_record.point",
            "must be < 5",
        ),
        (
            "max_attempts: 3",
            "max_attempts: 3\nnoise_record: {pose: +Z}",
            "noise_record",
            "noise_record.point",
            "exactly one of",
        ),
        (
            "max_attempts: 3",
            "max_attempts: 3\nnoise_record: {point: 0, pose: -X}",
            "noise_record",
            "noise_record.pose",
            "procedure's poses",
        ),
    ],
)
def test_bad_procedure_files(
    tmp_path: Path, old: str, new: str, anchor: str, field: str, message: str
) -> None:
    assert old in FULL_TEXT
    text = FULL_TEXT.replace(old, new, 1)
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as caught:
        load_procedure(path)
    error = caught.value
    assert (error.file, error.line, error.field) == (str(path), _line_of(text, anchor), field), str(error)
    assert message in error.message, str(error)


@pytest.mark.parametrize(
    ("old", "new", "anchor", "field", "message"),
    [
        (
            "rates_dps: [10, 50, 100]",
            "rates_dps: [10, 50, 400]",
            "rates_dps",
            "rates_dps[2]",
            "400 °/s exceeds the station's table.limits.max_rate_dps (300)",
        ),
        ("accel_dps2: 20", "accel_dps2: 80", "accel_dps2", "accel_dps2", "table.limits.max_accel_dps2 (50)"),
        (
            "[-10, 5, 20, 30, 40]",
            "[-10, 5, 20, 30, 90]",
            "temperatures_c",
            "temperatures_c[4]",
            "90 °C is outside the station's chamber.limits (-40..85 °C)",
        ),
        (
            "[-10, 5, 20, 30, 40]",
            "[-10, 5, 20, 30, 40]\nvalidation_points_c: [12.5, -45]",
            "validation_points_c",
            "validation_points_c[1]",
            "outside the station's chamber.limits",
        ),
        (
            "ramp_c_per_min: 1.0",
            "ramp_c_per_min: 3",
            "ramp_c_per_min",
            "ramp_c_per_min",
            "chamber.limits.max_ramp_c_per_min (2)",
        ),
        (
            "revolutions: 2\n",
            "revolutions: 10\n",
            "revolutions: 10",
            "revolutions",
            "in pose +X the 100 °/s segments",
        ),
    ],
)
def test_station_limits_refuse_the_procedure(
    tmp_path: Path, station: Station, old: str, new: str, anchor: str, field: str, message: str
) -> None:
    text = FULL_TEXT.replace(old, new, 1)
    procedure = load_procedure(_write(tmp_path, text))
    with pytest.raises(ConfigError) as caught:
        check_against_station(procedure, station)
    error = caught.value
    assert (error.file, error.line, error.field) == (
        str(tmp_path / "procedure.yaml"),
        _line_of(text, anchor),
        field,
    )
    assert message in error.message, str(error)


def test_cabled_total_angle_is_refused_only_with_a_bound(tmp_path: Path, station: Station) -> None:
    # Default rates: the 100 °/s segment turns 500° (accel/decel) + 500° (settling) + 720° = 1720°.
    procedure = load_procedure(FULL)
    tight = station.model_copy(
        update={
            "table": station.table.model_copy(
                update={"limits": station.table.limits.model_copy(update={"max_total_angle_deg": 1700.0})}
            )
        }
    )
    with pytest.raises(
        ConfigError, match=r"revolutions: in pose \+X .* 1720° unwrapped, more than .*\(1700\)"
    ):
        check_against_station(procedure, tight)
    enough = tight.model_copy(
        update={
            "table": tight.table.model_copy(
                update={"limits": tight.table.limits.model_copy(update={"max_total_angle_deg": 1720.0})}
            )
        }
    )
    check_against_station(procedure, enough)
    slip_ring = tight.model_copy(
        update={
            "table": tight.table.model_copy(
                update={"limits": tight.table.limits.model_copy(update={"max_total_angle_deg": None})}
            )
        }
    )
    check_against_station(procedure.model_copy(update={"revolutions": 1000}), slip_ring)


def test_a_default_value_that_exceeds_a_limit_is_named_without_a_line(
    tmp_path: Path, station: Station
) -> None:
    procedure = load_procedure(_write(tmp_path, "name: short\nrates_dps: [10]\n"))
    limits = station.table.limits.model_copy(update={"max_total_angle_deg": 900.0})
    cramped = station.model_copy(update={"table": station.table.model_copy(update={"limits": limits})})
    # 10 °/s: 5° accel/decel + 360° settling + 2 × 360° = 1085°.
    with pytest.raises(ConfigError) as caught:
        check_against_station(procedure, cramped)
    assert (caught.value.line, caught.value.field) == (None, "revolutions")
    assert "the default" in caught.value.message and "1085°" in caught.value.message


# --- robustness: random damage to a valid file never escapes as anything but a ConfigError -------

_LINES = FULL_TEXT.splitlines()
_JUNK = st.sampled_from(
    [
        "",
        "-",
        ":",
        "[",
        "]",
        "{",
        "}",
        "null",
        "-1",
        "0",
        "1e400",
        ".nan",
        "'x'",
        "+Z",
        "- 3",
        "&a",
        "*a",
        "!!python/object:os.system",
        "  ",
        "\t",
        "yes",
        "2020-01-01",
        "[]",
        "{}",
        "1_000",
        "0x10",
    ]
)


@st.composite
def _mutated(draw: st.DrawFn) -> str:
    lines = list(_LINES)
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(lines) - 1))
        action = draw(st.sampled_from(["replace_value", "delete", "duplicate", "insert", "indent"]))
        if action == "replace_value" and ":" in lines[i]:
            key, _, _ = lines[i].partition(":")
            lines[i] = f"{key}: {draw(_JUNK)}"
        elif action == "delete":
            del lines[i]
        elif action == "duplicate":
            lines.insert(i, lines[i])
        elif action == "insert":
            lines.insert(i, draw(_JUNK))
        else:
            lines[i] = "  " + lines[i]
        if not lines:
            break
    return "\n".join(lines) + "\n"


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_mutated())
def test_mutated_procedure_files_raise_only_config_errors(tmp_path: Path, text: str) -> None:
    station = load_station(EXAMPLE_STATION)
    path = _write(tmp_path, text)
    try:
        procedure = load_procedure(path)
    except ConfigError as error:
        assert "\n" not in str(error)
        return
    try:
        check_against_station(procedure, station)
    except ConfigError as error:
        assert error.file == str(path)
    plan = build_plan(procedure)
    assert plan[0].id == "warmup" and plan[-1].id == "model"
    assert len({step.id for step in plan}) == len(plan)


@settings(max_examples=150, deadline=None)
@given(
    st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
        lambda children: (
            st.lists(children, max_size=3)
            | st.dictionaries(
                st.sampled_from(
                    [
                        "name",
                        "rates_dps",
                        "soak",
                        "window_min",
                        "rate_poses",
                        "temperatures_c",
                        "noise_record",
                        "point",
                        "acceptance",
                        "gyro.bias_dph",
                        "max_abs",
                        "static_hold",
                        "azimuths_deg",
                        "x",
                    ]
                ),
                children,
                max_size=4,
            )
        ),
        max_leaves=12,
    )
)
def test_random_yaml_documents_raise_only_config_errors(data: object) -> None:
    text = yaml.safe_dump(data)
    try:
        procedure = procedure_from_data(yaml.safe_load(text), "random.yaml")
    except ConfigError:
        return
    assert isinstance(procedure, Procedure)
    build_plan(procedure)


def test_a_procedure_that_only_adds_adaptive_mode_is_valid(tmp_path: Path) -> None:
    path = tmp_path / "adaptive.yaml"
    path.write_text("name: adaptive\nsoak:\n  mode: adaptive\nrestabilise:\n  mode: adaptive\n")
    procedure = load_procedure(path)
    assert (procedure.soak.mode, procedure.restabilise.mode) == ("adaptive", "adaptive")
    assert procedure.soak.adaptive_min_min < procedure.soak.min_after_setpoint_min
    assert procedure.restabilise.adaptive_min_min < procedure.restabilise.min_min
    path.write_text("name: adaptive\nsoak:\n  mode: sometimes\n")
    with pytest.raises(ConfigError, match=r"adaptive\.yaml:3: soak\.mode:"):
        load_procedure(path)


def test_production_is_the_seed_method_with_adaptive_waits_and_no_separate_warmup() -> None:
    production = load_procedure(builtin_procedure_path("production"))
    seed = load_procedure(builtin_procedure_path("full_temperature_tripartite"))
    assert (production.soak.mode, production.restabilise.mode) == ("adaptive", "adaptive")
    assert seed.soak.mode == seed.restabilise.mode == "fixed"
    assert (production.imu_warmup_min, seed.imu_warmup_min) == (0, 30)
    same = {"soak", "restabilise", "name", "description", "imu_warmup_min"}
    assert production.model_dump(exclude=same) == seed.model_dump(exclude=same)
    assert production.soak.model_dump(exclude={"mode"}) == seed.soak.model_dump(exclude={"mode"})
    assert production.restabilise.model_dump(exclude={"mode"}) == seed.restabilise.model_dump(
        exclude={"mode"}
    )
