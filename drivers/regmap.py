"""Modbus register maps as data: YAML profiles loaded, validated and used to encode and decode fields.

A profile (``drivers/profiles/<kind>/<name>.yaml``) names every register a driver touches::

    name: watlow_f4t
    description: Watlow F4T, loop 1
    address_base: 0            # addresses below are PDU (0-based); 1 if copied from a 4xxxx-style manual
    defaults: {table: holding, word_order: little}
    fields:
      setpoint_c: {address: 2782, type: f32, writable: true, minimum: -70, maximum: 180}
      control_mode: {address: 2730, type: enum, enum: {auto: 10, manual: 54, off: 62}, writable: true}
    device: {...}              # free-form section the device driver validates (roles of the fields)

Loaded fields carry the 0-based protocol address whatever the file's ``address_base``. The driver and the
simulator both read the same file, so each register fact lives in one place.
"""

from __future__ import annotations

import itertools
import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, Field, ValidationError, field_validator, model_validator

from drivers.config import (
    ConfigError,
    PathKey,
    StrictModel,
    format_field,
    line_of,
    parse_yaml,
    read_yaml,
    validate_data,
    validation_to_config_error,
)

FieldType = Literal["u16", "i16", "u32", "i32", "u64", "i64", "f32", "f64", "enum", "bits"]
Table = Literal["holding", "input"]
Order = Literal["big", "little"]

PROFILES_DIR = Path(__file__).parent / "profiles"

# struct code and register count per type; enum and bits are raw u16 registers.
_LAYOUT: dict[str, tuple[str, int]] = {
    "u16": ("H", 1),
    "i16": ("h", 1),
    "enum": ("H", 1),
    "bits": ("H", 1),
    "u32": ("I", 2),
    "i32": ("i", 2),
    "f32": ("f", 2),
    "u64": ("Q", 4),
    "i64": ("q", 4),
    "f64": ("d", 4),
}
_INTEGER_RANGE: dict[str, tuple[int, int]] = {
    "u16": (0, 0xFFFF),
    "i16": (-0x8000, 0x7FFF),
    "enum": (0, 0xFFFF),
    "bits": (0, 0xFFFF),
    "u32": (0, 0xFFFF_FFFF),
    "i32": (-0x8000_0000, 0x7FFF_FFFF),
    "u64": (0, 0xFFFF_FFFF_FFFF_FFFF),
    "i64": (-0x8000_0000_0000_0000, 0x7FFF_FFFF_FFFF_FFFF),
}

ModelT = TypeVar("ModelT", bound=BaseModel)


@dataclass(frozen=True)
class RegisterField:
    """One value in a device's register space; ``address`` is the 0-based PDU address.

    ``value = raw * scale`` for numeric types; ``enum`` maps names to raw values; ``minimum``/``maximum``
    bound the engineering value accepted for writes.
    """

    name: str
    address: int
    table: Table
    type: str
    word_order: Order = "little"
    byte_order: Order = "big"
    scale: float = 1.0
    enum: Mapping[str, int] | None = None
    writable: bool = False
    minimum: float | None = None
    maximum: float | None = None

    @property
    def count(self) -> int:
        """Number of 16-bit registers the field occupies."""
        return _LAYOUT[self.type][1]

    @property
    def end(self) -> int:
        """One past the last register address."""
        return self.address + self.count


@dataclass(frozen=True)
class RegisterMap:
    """A validated profile: its fields by name, plus the free-form ``device`` section for the driver."""

    name: str
    description: str
    address_base: int
    fields: Mapping[str, RegisterField]
    source: str = ""
    device: Mapping[str, Any] = field(default_factory=dict)
    lines: Mapping[PathKey, int] = field(default_factory=dict, repr=False, compare=False)

    def field(self, name: str) -> RegisterField:
        """The field called ``name``; ``KeyError`` naming the profile if absent."""
        try:
            return self.fields[name]
        except KeyError:
            raise KeyError(f"register map {self.name!r} has no field {name!r}") from None

    def device_section(self, model: type[ModelT]) -> ModelT:
        """Validate the ``device`` section against ``model``; errors name the file, line and field."""
        try:
            return model.model_validate(dict(self.device))
        except ValidationError as exc:
            raise validation_to_config_error(exc, self.source, self.lines, ("device",)) from None
        except (ValueError, TypeError) as exc:
            raise ConfigError(self.source, line_of(self.lines, ("device",)), "device", str(exc)) from None

    def check_field(self, name: str, where: PathKey, *, writable: bool | None = None) -> RegisterField:
        """The field ``name`` referenced at ``where`` in the file; ConfigError if missing (or read-only)."""
        if name not in self.fields:
            raise ConfigError(
                self.source,
                line_of(self.lines, where),
                format_field(where),
                f"no field {name!r} in fields (known: {', '.join(sorted(self.fields))})",
            )
        found = self.fields[name]
        if writable and not found.writable:
            raise ConfigError(
                self.source,
                line_of(self.lines, where),
                format_field(where),
                f"field {name!r} must be writable",
            )
        return found


class _Defaults(StrictModel):
    table: Table = "holding"
    word_order: Order = "little"
    byte_order: Order = "big"


class _FieldModel(StrictModel):
    address: int = Field(ge=0, le=65535)
    type: FieldType
    table: Table | None = None
    word_order: Order | None = None
    byte_order: Order | None = None
    scale: float = 1.0
    enum: dict[str, int] | None = None
    writable: bool = False
    minimum: float | None = None
    maximum: float | None = None

    @field_validator("enum", mode="before")
    @classmethod
    def _names_are_strings(cls, value: Any) -> Any:
        # YAML 1.1 reads unquoted off/on/yes/no as booleans.
        if isinstance(value, dict):
            for name in value:
                if isinstance(name, bool):
                    raise ValueError(
                        f"enum name {name} was read as a YAML boolean: quote names like 'off' or 'on'"
                    )
        return value

    @model_validator(mode="after")
    def _consistent(self) -> _FieldModel:
        if self.scale == 0 or not math.isfinite(self.scale):
            raise ValueError("scale must be a finite non-zero number")
        if self.type == "enum":
            if not self.enum:
                raise ValueError("type enum needs an 'enum' table of name: raw value")
            for name, raw in self.enum.items():
                if not 0 <= raw <= 0xFFFF:
                    raise ValueError(f"enum value {name}: {raw} must be 0..65535")
            if len(set(self.enum.values())) != len(self.enum):
                raise ValueError("enum values must be distinct")
        elif self.enum is not None:
            raise ValueError(f"'enum' is only allowed with type enum (type is {self.type})")
        if self.minimum is not None and self.maximum is not None and self.minimum > self.maximum:
            raise ValueError(f"minimum {self.minimum} is above maximum {self.maximum}")
        return self


class _MapModel(StrictModel):
    name: str = Field(min_length=1)
    description: str = ""
    address_base: Literal[0, 1] = 0
    defaults: _Defaults = _Defaults()
    fields: dict[str, _FieldModel] = Field(min_length=1)
    device: dict[str, Any] = Field(default_factory=dict)


def profile_path(kind: str, name_or_path: str) -> Path:
    """``profiles/<kind>/<name>.yaml`` for a built-in name; anything with ``/`` or ``.yaml`` is a path."""
    if "/" in name_or_path or name_or_path.endswith((".yaml", ".yml")):
        return Path(name_or_path)
    return PROFILES_DIR / kind / f"{name_or_path}.yaml"


def builtin_profiles(kind: str) -> list[str]:
    """Names of the profiles shipped for ``kind`` ("chamber", "table")."""
    return sorted(p.stem for p in (PROFILES_DIR / kind).glob("*.yaml"))


def load_register_map(kind: str, name_or_path: str) -> RegisterMap:
    """Load and validate a register-map profile; a bad file raises a one-line :class:`ConfigError`."""
    path = profile_path(kind, name_or_path)
    if path.parent == PROFILES_DIR / kind and not path.exists():
        known = ", ".join(builtin_profiles(kind)) or "none"
        raise ConfigError(path, None, "", f"no built-in {kind} profile {name_or_path!r} (built in: {known})")
    data, lines = read_yaml(path)
    model = validate_data(_MapModel, data, path, lines)
    return build_register_map(model, str(path), lines)


def parse_register_map(text: str, *, name: str) -> RegisterMap:
    """Like :func:`load_register_map` for YAML ``text`` (reported as file ``name``)."""
    data, lines = parse_yaml(text, name=name)
    model = validate_data(_MapModel, data, name, lines)
    return build_register_map(model, name, lines)


def build_register_map(model: _MapModel, source: str, lines: Mapping[PathKey, int]) -> RegisterMap:
    fields: dict[str, RegisterField] = {}
    for name, spec in model.fields.items():
        where: PathKey = ("fields", name)
        table = spec.table or model.defaults.table
        address = spec.address - model.address_base
        if address < 0:
            raise ConfigError(
                source,
                line_of(lines, (*where, "address")),
                format_field((*where, "address")),
                f"must be >= {model.address_base} with address_base {model.address_base} "
                f"(got {spec.address})",
            )
        if spec.writable and table != "holding":
            raise ConfigError(
                source,
                line_of(lines, (*where, "writable")),
                format_field((*where, "writable")),
                "only holding registers can be writable",
            )
        built = RegisterField(
            name=name,
            address=address,
            table=table,
            type=spec.type,
            word_order=spec.word_order or model.defaults.word_order,
            byte_order=spec.byte_order or model.defaults.byte_order,
            scale=spec.scale,
            enum=dict(spec.enum) if spec.enum else None,
            writable=spec.writable,
            minimum=spec.minimum,
            maximum=spec.maximum,
        )
        if built.end > 0x10000:
            raise ConfigError(
                source,
                line_of(lines, (*where, "address")),
                format_field((*where, "address")),
                f"{spec.type} needs {built.count} registers, which runs past 65535",
            )
        fields[name] = built
    _reject_overlaps(fields, source, lines)
    return RegisterMap(
        name=model.name,
        description=model.description,
        address_base=model.address_base,
        fields=fields,
        source=source,
        device=dict(model.device),
        lines=dict(lines),
    )


def _reject_overlaps(fields: Mapping[str, RegisterField], source: str, lines: Mapping[PathKey, int]) -> None:
    for table in ("holding", "input"):
        ordered = sorted((f for f in fields.values() if f.table == table), key=lambda f: f.address)
        for before, after in itertools.pairwise(ordered):
            if after.address < before.end:
                where: PathKey = ("fields", after.name, "address")
                raise ConfigError(
                    source,
                    line_of(lines, where),
                    format_field(where),
                    f"{table} register {after.address} overlaps field {before.name!r} "
                    f"({before.address}..{before.end - 1})",
                )


def _to_registers(raw: bytes, field: RegisterField) -> list[int]:
    words = [raw[i : i + 2] for i in range(0, len(raw), 2)]
    if field.byte_order == "little":
        words = [w[::-1] for w in words]
    if field.word_order == "little":
        words.reverse()
    return [int.from_bytes(w, "big") for w in words]


def _from_registers(registers: Sequence[int], field: RegisterField) -> bytes:
    words = [int(r).to_bytes(2, "big") for r in registers]
    if field.word_order == "little":
        words.reverse()
    if field.byte_order == "little":
        words = [w[::-1] for w in words]
    return b"".join(words)


def raw_value(field: RegisterField, value: float | int | str) -> int | float:
    """The raw (unscaled) number that represents engineering ``value``; ValueError if it cannot."""
    if field.type == "enum":
        assert field.enum is not None
        if isinstance(value, str):
            if value not in field.enum:
                raise ValueError(f"{field.name}: {value!r} is not one of {', '.join(field.enum)}")
            return field.enum[value]
        if isinstance(value, bool) or value not in field.enum.values():
            raise ValueError(f"{field.name}: raw value {value!r} is not in its enum table")
        return int(value)
    if isinstance(value, str | bool):
        raise ValueError(f"{field.name}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{field.name}: {value!r} is not a finite number")
    if field.minimum is not None and value < field.minimum:
        raise ValueError(f"{field.name}: {value:g} is below the minimum {field.minimum:g}")
    if field.maximum is not None and value > field.maximum:
        raise ValueError(f"{field.name}: {value:g} is above the maximum {field.maximum:g}")
    if field.type in ("f32", "f64"):
        return float(_unscale(value, field.scale))
    # Integers stay integers: a u64 counter is beyond float precision.
    raw = value if isinstance(value, int) and field.scale == 1.0 else round(_unscale(value, field.scale))
    low, high = _INTEGER_RANGE[field.type]
    if not low <= raw <= high:
        raise ValueError(f"{field.name}: {value!r} does not fit a {field.type} (raw {raw})")
    return raw


def encode_field(field: RegisterField, value: float | int | str) -> list[int]:
    """Registers (in wire order) that write ``value`` to ``field``; ValueError if out of range or unknown."""
    raw = raw_value(field, value)
    code = _LAYOUT[field.type][0]
    try:
        packed = struct.pack(">" + code, raw)
    except (struct.error, OverflowError):
        raise ValueError(f"{field.name}: {value!r} does not fit a {field.type}") from None
    return _to_registers(packed, field)


def decode_raw(field: RegisterField, registers: Sequence[int]) -> int | float:
    """The raw number in ``registers`` (no scale, no enum lookup)."""
    if len(registers) != field.count:
        raise ValueError(f"{field.name}: expected {field.count} registers, got {len(registers)}")
    for register in registers:
        if not 0 <= register <= 0xFFFF:
            raise ValueError(f"{field.name}: register value {register} is not 16-bit")
    (raw,) = struct.unpack(">" + _LAYOUT[field.type][0], _from_registers(registers, field))
    return raw


def decode_field(field: RegisterField, registers: Sequence[int]) -> float | int | str:
    """Engineering value of ``field`` from its registers: enum name, scaled number or raw bits.

    An enum value outside the table raises ValueError (a controller state the profile does not know).
    """
    raw = decode_raw(field, registers)
    if field.type == "enum":
        assert field.enum is not None
        for name, value in field.enum.items():
            if value == raw:
                return name
        raise ValueError(f"{field.name}: raw value {raw} is not in its enum table")
    if field.type == "bits":
        return int(raw)
    if field.type not in ("f32", "f64") and field.scale == 1.0:
        return int(raw)
    return _scale(raw, field.scale)


def _decimal_divisor(scale: float) -> int | None:
    # Tenths, hundredths...: divide by 10**k instead of multiplying by 0.1 so that 235 reads 23.5, not
    # 23.500000000000004, and 23.5 encodes back to exactly 235.
    inverse = 1.0 / scale
    rounded = round(inverse)
    return rounded if rounded > 1 and abs(inverse - rounded) < 1e-9 * rounded else None


def _scale(raw: float, scale: float) -> float:
    divisor = _decimal_divisor(scale)
    return raw / divisor if divisor else raw * scale


def _unscale(value: float, scale: float) -> float:
    divisor = _decimal_divisor(scale)
    return value * divisor if divisor else value / scale
