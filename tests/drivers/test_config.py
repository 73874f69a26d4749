"""YAML loading with line numbers and pydantic errors turned into one-line ConfigErrors."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import Field, model_validator

from drivers.config import (
    ConfigError,
    FieldValueError,
    StrictModel,
    format_field,
    load_model,
    parse_yaml,
    validate_data,
)


class _Serial(StrictModel):
    kind: Literal["serial"]
    port: Annotated[str, Field(min_length=1)]


class _Tcp(StrictModel):
    kind: Literal["tcp"]
    host: str
    port: Annotated[int, Field(ge=1, le=65535)]


class _Limits(StrictModel):
    low: float
    high: float

    @model_validator(mode="after")
    def _ordered(self) -> _Limits:
        if self.low >= self.high:
            raise FieldValueError(("high",), "must be > low")
        return self


class _Device(StrictModel):
    name: Annotated[str, Field(min_length=1)]
    rate_hz: Annotated[float, Field(gt=0)]
    enabled: bool = True
    count: int = 1
    transport: Annotated[_Serial | _Tcp, Field(discriminator="kind")]
    limits: _Limits | None = None
    ids: list[int] = Field(default_factory=list)


GOOD = """\
name: imu
rate_hz: 200
transport:
  kind: tcp
  host: 127.0.0.1
  port: 502
limits:
  low: 1
  high: 2
ids: [1, 2, 3]
"""


def _error(text: str) -> ConfigError:
    data, index = parse_yaml(text, name="dev.yaml")
    with pytest.raises(ConfigError) as caught:
        validate_data(_Device, data, "dev.yaml", index)
    return caught.value


def test_good_file_validates(tmp_path: Path) -> None:
    path = tmp_path / "dev.yaml"
    path.write_text(GOOD)
    device = load_model(_Device, path)
    assert device.transport == _Tcp(kind="tcp", host="127.0.0.1", port=502)
    assert device.ids == [1, 2, 3]


@pytest.mark.parametrize(
    ("old", "new", "line", "field", "message"),
    [
        ("rate_hz: 200", "rate_hz: 200\nrate: 3", 3, "rate", "unknown key"),
        ("rate_hz: 200", "rate_hz: fast", 2, "rate_hz", "must be a number (got 'fast')"),
        ("rate_hz: 200", "rate_hz: -5", 2, "rate_hz", "must be > 0 (got -5)"),
        ("rate_hz: 200", "rate_hz: .nan", 2, "rate_hz", "must be a finite number"),
        ("  port: 502", "  port: 70000", 6, "transport.port", "must be <= 65535 (got 70000)"),
        ("  port: 502\n", "", 3, "transport.port", "required key is missing"),
        ("  kind: tcp", "  kind: usb", 4, "transport.kind", "must be one of 'serial', 'tcp' (got 'usb')"),
        ("  kind: tcp\n", "", 3, "transport.kind", "required key is missing"),
        ("  high: 2", "  high: 0", 9, "limits.high", "must be > low"),
        ("ids: [1, 2, 3]", "ids: [1, x, 3]", 10, "ids[1]", "must be an integer (got 'x')"),
        ("ids: [1, 2, 3]", "ids: [1, 2.5]", 10, "ids[1]", "must be a whole number (got 2.5)"),
        ("ids: [1, 2, 3]", "ids: 7", 10, "ids", "must be a list (got 7)"),
        ("limits:\n  low: 1\n  high: 2", "limits: 3", 7, "limits", "must be a mapping of keys to values"),
        ("name: imu", "name: ''", 1, "name", "must not be empty"),
    ],
)
def test_bad_values_name_line_and_field(old: str, new: str, line: int, field: str, message: str) -> None:
    assert old in GOOD
    error = _error(GOOD.replace(old, new, 1))
    assert (error.file, error.line, error.field) == ("dev.yaml", line, field)
    assert error.message.startswith(message)
    assert "\n" not in str(error)
    assert str(error).startswith(f"dev.yaml:{line}: {field}: ")


def test_missing_top_level_key_counts_the_other_problems() -> None:
    error = _error("rate_hz: 1\n")
    assert error.field == "name"
    assert error.message == "required key is missing (and 1 more problem)"


def test_syntax_error_names_the_line() -> None:
    with pytest.raises(ConfigError) as caught:
        parse_yaml("name: imu\nids: [1, 2\nrate_hz: 3\n", name="dev.yaml")
    assert caught.value.line == 3
    assert "YAML syntax error" in caught.value.message


def test_duplicate_key_is_an_error() -> None:
    with pytest.raises(ConfigError, match=r"dev.yaml:2: name: duplicate key"):
        parse_yaml("name: a\nname: b\n", name="dev.yaml")


def test_top_level_must_be_a_mapping() -> None:
    data, index = parse_yaml("- 1\n- 2\n", name="dev.yaml")
    with pytest.raises(ConfigError, match="expected a mapping"):
        validate_data(_Device, data, "dev.yaml", index)


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="file not found"):
        load_model(_Device, tmp_path / "absent.yaml")
    with pytest.raises(ConfigError, match="is a directory"):
        load_model(_Device, tmp_path)
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"name: \xff\xfe\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_model(_Device, binary)


def test_format_field() -> None:
    assert format_field(("table", "limits", "max_rate_dps")) == "table.limits.max_rate_dps"
    assert format_field(("rates_dps", 2)) == "rates_dps[2]"


@pytest.mark.parametrize(
    ("text", "line", "value"),
    [("0b_", 1, "'0b_'"), ("a: 1\nb: 2026-13-01\n", 2, "'2026-13-01'"), ("x: [1, 0x_]", 1, "'0x_'")],
)
def test_a_scalar_yaml_resolves_but_cannot_build_is_a_config_error(text: str, line: int, value: str) -> None:
    with pytest.raises(ConfigError) as caught:
        parse_yaml(text, name="dev.yaml")
    assert str(caught.value).startswith(f"dev.yaml:{line}: {value} cannot be read")


_YAMLISH = st.text(
    alphabet=st.sampled_from(list("abnmeiport_:-[]{},.'\"#&*!|>%@`0123456789 \n\t")), max_size=120
)


@settings(max_examples=300, deadline=None)
@given(_YAMLISH)
def test_random_yamlish_text_raises_only_config_errors(text: str) -> None:
    try:
        data, index = parse_yaml(text, name="dev.yaml")
        validate_data(_Device, data, "dev.yaml", index)
    except ConfigError as error:
        assert "\n" not in str(error)


def test_a_key_with_control_characters_still_gives_one_line(tmp_path: Path) -> None:
    path = tmp_path / "odd.yaml"
    path.write_text('low: 0\nhigh: 1\n"bad\\x85key\\nmore": 1\n', encoding="utf-8")
    with pytest.raises(ConfigError) as caught:
        load_model(_Limits, path)
    text = str(caught.value)
    assert len(text.splitlines()) == 1
    assert "bad\\x85key\\nmore: unknown key" in text
