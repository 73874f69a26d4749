"""IMU frame layouts as data, their checksums, and the vectorised block decoder and encoder.

A *frame layout* (``profiles/imu/*.yaml``, see ``docs/frame-layouts.md``) says where each quantity sits
in one binary frame of a serial IMU: header bytes, total length, fields (offset, type, endianness,
scale, meaning), the gyro unit, the sequence counter's width and the checksum. A *CAN layout* says how
one sample is spread over several CAN frames. Both the drivers and the simulated IMU read the same
files, so a layout is written once.

Decoding is per block, never per frame: a 22-hour dry-run pushes ~16 million frames through a pty.
:class:`BlockDecoder` finds headers with numpy, checks every candidate's checksum at once (one numpy
operation per byte position), and decodes the good frames with ``numpy.frombuffer``-style views of a
structured dtype. :func:`encode_frames` is its inverse, used by the simulator and the tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, field_validator

from drivers.config import ConfigError, PathKey, StrictModel, format_field, line_of, read_yaml, validate_data

PROFILE_DIR = Path(__file__).parent / "profiles" / "imu"
# The simulated IMU's own layout: what a dry-run and ``fogcal simulate`` send unless told otherwise.
SIMULATED_LAYOUT = "fogcal_sim"

FieldType = Literal["u8", "i8", "u16", "i16", "u24", "i24", "u32", "i32", "f32", "f64"]
Meaning = Literal[
    "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z", "temperature", "status", "sequence"
]
Endian = Literal["big", "little"]

_TYPE_CODES: dict[str, str] = {
    "u8": "u1",
    "i8": "i1",
    "u16": "u2",
    "i16": "i2",
    "u24": "u4",  # read and written byte by byte (numpy has no 3-byte integer); bounds below
    "i24": "i4",
    "u32": "u4",
    "i32": "i4",
    "f32": "f4",
    "f64": "f8",
}
GYRO_MEANINGS = ("gyro_x", "gyro_y", "gyro_z")
ACCEL_MEANINGS = ("accel_x", "accel_y", "accel_z")
_RECORD_REQUIRED = (*GYRO_MEANINGS, *ACCEL_MEANINGS, "temperature")
_CHECKSUM_WIDTH = {"crc32_mpeg2": 4, "crc8": 1, "xor": 1, "none": 0}

U8 = NDArray[np.uint8]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


_INT24 = ("u24", "i24")


def _type_size(type_name: str) -> int:
    return 3 if type_name in _INT24 else int(_TYPE_CODES[type_name][1])


def _integer_bounds(type_name: str) -> tuple[int, int]:
    if type_name == "u24":
        return 0, (1 << 24) - 1
    if type_name == "i24":
        return -(1 << 23), (1 << 23) - 1
    info = np.iinfo(_TYPE_CODES[type_name])
    return int(info.min), int(info.max)


def _is_integer_type(type_name: str) -> bool:
    return not type_name.startswith("f")


def _parse_hex(text: str) -> bytes:
    try:
        return bytes.fromhex(text)
    except ValueError:
        raise ValueError(f"must be hex bytes such as 'FE 81 FF 55' (got {text!r})") from None


class FieldSpec(StrictModel):
    """One quantity in a record: ``value = raw · scale + bias`` (gyro then converted from
    ``gyro_units``).

    ``channel`` names a temperature field when a record has several (the layout's
    ``temperature_channel`` picks the one that drives the temperature model)."""

    meaning: Meaning
    offset: int = Field(ge=0)
    type: FieldType
    endian: Endian | None = None
    scale: float = 1.0
    bias: float = 0.0
    channel: str | None = Field(default=None, min_length=1)

    @field_validator("scale")
    @classmethod
    def _nonzero(cls, value: float) -> float:
        if value == 0:
            raise ValueError("must not be 0")
        return value

    @property
    def key(self) -> str:
        """The field's name in decoded columns: its meaning, with the channel of a named temperature."""
        return self.meaning if self.channel is None else f"{self.meaning}.{self.channel}"


class ChecksumSpec(StrictModel):
    """Checksum ``kind`` over bytes ``start``..``end``-1, stored at ``offset``.

    ``crc32_mpeg2``: poly 0x04C11DB7, init 0xFFFFFFFF, no reflection, xorout 0 (4 bytes).
    ``crc8``: ``poly``/``init`` configurable, no reflection, xorout 0 (1 byte).
    ``xor``: XOR of the bytes (1 byte). ``sum``: sum of the bytes modulo 256^``width_bytes``.
    """

    kind: Literal["crc32_mpeg2", "crc8", "xor", "sum", "none"]
    start: int = Field(default=0, ge=0)
    end: int = Field(default=0, ge=0)
    offset: int = Field(default=0, ge=0)
    endian: Endian | None = None
    poly: int = Field(default=0x07, ge=1, le=0xFF)
    init: int = Field(default=0x00, ge=0, le=0xFF)
    width_bytes: Literal[1, 2] = 1

    @property
    def width(self) -> int:
        return self.width_bytes if self.kind == "sum" else _CHECKSUM_WIDTH[self.kind]


class ValiditySpec(StrictModel):
    """A sample is valid when ``status & mask == value``; an invalid one is rejected like a bad checksum."""

    mask: int = Field(ge=1)
    value: int = Field(ge=0)


class RecordLayout(StrictModel):
    """Fields of one fixed-length binary record (a serial frame, or a reassembled CAN sample).

    ``gyro_output``/``accel_output``: ``rate`` (°/s or rad/s, g₀) or ``increment`` per sample (Δθ in
    ° or rad, Δv in g₀·s), turned into rates by multiplying with the sample rate on decoding.
    """

    name: str
    description: str = ""
    length: int = Field(gt=0, le=4096)
    endian: Endian
    gyro_units: Literal["dps", "rad_s"]
    gyro_output: Literal["rate", "increment"] = "rate"
    accel_output: Literal["rate", "increment"] = "rate"
    fields: tuple[FieldSpec, ...]
    status_ok: int = Field(default=0, ge=0)  # the status word of a healthy sample (what the simulator sends)
    valid: ValiditySpec | None = None
    temperature_channel: str | None = None

    def field(self, meaning: str) -> FieldSpec | None:
        """The field of ``meaning``; for ``temperature``, the one that drives the model."""
        if meaning == "temperature" and self.temperature_channel is not None:
            return next((f for f in self.fields if f.channel == self.temperature_channel), None)
        return next((f for f in self.fields if f.meaning == meaning), None)

    @property
    def needs_rate(self) -> bool:
        """Increments are turned into rates with the sample rate, which the decoder must then be given."""
        return "increment" in (self.gyro_output, self.accel_output)

    def resolution(self, meaning: str) -> float:
        """The smallest step a field can report: one count of an integer field, 0 for a float one."""
        spec = self.field(meaning)
        if spec is None:
            raise KeyError(f"{self.name}: no {meaning} field")
        return abs(spec.scale) if _is_integer_type(spec.type) else 0.0

    def decode_records(self, records: U8, rate_hz: float | None = None) -> dict[str, NDArray[Any]]:
        """Decode an (N, length) uint8 array: physical gyro_dps, accel_g, temperature_c, status, and
        ``valid`` (the status passes ``valid``). ``rate_hz`` (samples/s) turns increments into rates."""
        plan = _record_plan(self)
        per_sample = _per_sample_factor(self, rate_hz)
        records = np.ascontiguousarray(records)
        n = records.shape[0]
        view = records.reshape(-1).view(plan.dtype)
        gyro = np.empty((n, 3))
        accel = np.empty((n, 3))
        for target, scales, factor in (
            (gyro, plan.gyro_scales, per_sample[0]),
            (accel, plan.accel_scales, per_sample[1]),
        ):
            for axis, (key, scale, bias) in enumerate(scales):
                np.multiply(_column(plan, records, view, key), scale * factor, out=target[:, axis])
                if bias:
                    target[:, axis] += bias * factor
        temperature = _column(plan, records, view, plan.temperature_key) * plan.temperature_scale
        if plan.temperature_bias:
            temperature += plan.temperature_bias
        if plan.status_scale is None:
            status = np.zeros(n, np.int64)
        else:
            status = np.round(_column(plan, records, view, "status") * plan.status_scale).astype(np.int64)
        valid = np.ones(n, bool) if self.valid is None else (status & self.valid.mask) == self.valid.value
        out: dict[str, NDArray[Any]] = {
            "gyro_dps": gyro,
            "accel_g": accel,
            "temperature_c": temperature,
            "status": status,
            "valid": valid,
        }
        if plan.has_sequence:
            out["sequence"] = _column(plan, records, view, "sequence").astype(np.int64)
        return out

    def encode_records(
        self,
        gyro_dps: F64,
        accel_g: F64,
        temperature_c: F64,
        status: NDArray[Any],
        sequence: I64 | None,
        rate_hz: float | None = None,
    ) -> U8:
        """Inverse of :meth:`decode_records`: an (N, length) uint8 array, other bytes zero. Every
        temperature channel carries ``temperature_c``."""
        plan = _record_plan(self)
        per_sample = _per_sample_factor(self, rate_hz)
        n = len(temperature_c)
        records = np.zeros(n, plan.dtype)
        gyro = np.asarray(gyro_dps, np.float64) * (plan.from_dps / per_sample[0])
        accel = np.asarray(accel_g, np.float64) / per_sample[1]
        temperature = np.asarray(temperature_c, np.float64)
        columns: dict[str, NDArray[Any]] = {}
        for axis, meaning in enumerate(GYRO_MEANINGS):
            columns[meaning] = gyro[:, axis]
        for axis, meaning in enumerate(ACCEL_MEANINGS):
            columns[meaning] = accel[:, axis]
        if plan.status_scale is not None:
            columns["status"] = np.asarray(status, np.float64)
        wide: list[tuple[_Column, NDArray[Any]]] = []
        for column in plan.columns.values():
            if column.meaning == "sequence":
                assert sequence is not None
                raw: NDArray[Any] = np.asarray(sequence)
            else:
                value = temperature if column.meaning == "temperature" else columns[column.meaning]
                scaled = (value - column.bias) / column.scale
                raw = scaled if column.bounds is None else np.clip(np.round(scaled), *column.bounds)
            if column.type in _INT24:
                wide.append((column, raw))
            else:
                records[column.key] = raw
        out = records.view(np.uint8).reshape(n, self.length)
        for column, raw in wide:
            word = raw.astype(np.int64) & 0xFFFFFF
            shifts = (16, 8, 0) if column.big else (0, 8, 16)
            for k, shift in enumerate(shifts):
                out[:, column.offset + k] = (word >> shift) & 0xFF
        return out


def _per_sample_factor(layout: RecordLayout, rate_hz: float | None) -> tuple[float, float]:
    """What multiplies a decoded gyro and accel value to make it a rate: the sample rate for an
    increment, 1 for a rate."""
    if layout.needs_rate and (rate_hz is None or rate_hz <= 0):
        raise ValueError(f"{layout.name}: increments need the sample rate to become rates (got {rate_hz})")
    gyro = float(rate_hz) if layout.gyro_output == "increment" and rate_hz else 1.0
    accel = float(rate_hz) if layout.accel_output == "increment" and rate_hz else 1.0
    return gyro, accel


@dataclass(frozen=True)
class _Column:
    """One field as decoding and encoding see it."""

    key: str
    meaning: str
    offset: int
    type: str
    big: bool
    scale: float
    bias: float
    bounds: tuple[int, int] | None  # integer range, None for a float


@dataclass(frozen=True)
class _RecordPlan:
    """What decoding and encoding a record layout needs, worked out once per layout object."""

    dtype: np.dtype[Any]  # every field but the 24-bit ones, which are read byte by byte
    columns: dict[str, _Column]
    gyro_scales: tuple[tuple[str, float, float], ...]  # (key, scale, bias): raw → °/s, or ° per sample
    accel_scales: tuple[tuple[str, float, float], ...]
    temperature_key: str
    temperature_scale: float
    temperature_bias: float
    status_scale: float | None
    has_sequence: bool
    from_dps: float


def _column(plan: _RecordPlan, records: U8, view: NDArray[Any], key: str) -> NDArray[Any]:
    """The raw values of one field of every record (24-bit integers assembled from their bytes)."""
    column = plan.columns[key]
    if column.type not in _INT24:
        return np.asarray(view[key])
    part = records[:, column.offset : column.offset + 3].astype(np.int64)
    high, low = (part[:, 0], part[:, 2]) if column.big else (part[:, 2], part[:, 0])
    word = (high << 16) | (part[:, 1] << 8) | low
    return (word ^ 0x800000) - 0x800000 if column.type == "i24" else word


# Keyed by id() with the layout kept alive in the value, so an id is never reused while cached: hashing
# a pydantic model on every block would cost more than decoding the block.
_PLANS: dict[int, tuple[RecordLayout, _RecordPlan]] = {}


def _record_plan(layout: RecordLayout) -> _RecordPlan:
    cached = _PLANS.get(id(layout))
    if cached is not None and cached[0] is layout:
        return cached[1]
    to_dps = math.degrees(1.0) if layout.gyro_units == "rad_s" else 1.0

    def spec_of(meaning: str) -> FieldSpec:
        spec = layout.field(meaning)
        assert spec is not None
        return spec

    columns = {
        spec.key: _Column(
            key=spec.key,
            meaning=spec.meaning,
            offset=spec.offset,
            type=spec.type,
            big=(spec.endian or layout.endian) == "big",
            scale=spec.scale,
            bias=spec.bias,
            bounds=_integer_bounds(spec.type) if _is_integer_type(spec.type) else None,
        )
        for spec in layout.fields
    }
    status_spec = layout.field("status")
    temperature = spec_of("temperature")
    plan = _RecordPlan(
        dtype=_record_dtype(layout),
        columns=columns,
        gyro_scales=tuple((m, spec_of(m).scale * to_dps, spec_of(m).bias * to_dps) for m in GYRO_MEANINGS),
        accel_scales=tuple((m, spec_of(m).scale, spec_of(m).bias) for m in ACCEL_MEANINGS),
        temperature_key=temperature.key,
        temperature_scale=temperature.scale,
        temperature_bias=temperature.bias,
        status_scale=None if status_spec is None else status_spec.scale,
        has_sequence=layout.field("sequence") is not None,
        from_dps=math.radians(1.0) if layout.gyro_units == "rad_s" else 1.0,
    )
    _PLANS[id(layout)] = (layout, plan)
    return plan


class FrameLayout(RecordLayout):
    """A serial IMU frame: header, fields, sequence counter, checksum and optional end bytes.

    The counter wraps at 2^``sequence_bits``, or counts ``sequence_first`` … ``sequence_first`` +
    ``sequence_modulus`` − 1 and then starts again (Bewis: 1 … 200).
    """

    transport: Literal["serial"]
    header: str
    sequence_bits: int | None = Field(default=None, ge=1, le=32)
    sequence_modulus: int | None = Field(default=None, ge=2, le=1 << 32)
    sequence_first: int = Field(default=0, ge=0)
    checksum: ChecksumSpec
    end_bytes: str | None = None

    @field_validator("header", "end_bytes")
    @classmethod
    def _hex_bytes(cls, value: str | None) -> str | None:
        if value is not None and not _parse_hex(value):
            raise ValueError("must have at least one byte")
        return value

    @property
    def header_bytes(self) -> bytes:
        return _parse_hex(self.header)

    @property
    def trailer_bytes(self) -> bytes:
        return b"" if self.end_bytes is None else _parse_hex(self.end_bytes)

    @property
    def counter_modulus(self) -> int:
        """How many counter values there are before the counter starts again."""
        if self.sequence_modulus is not None:
            return self.sequence_modulus
        assert self.sequence_bits is not None
        return 1 << self.sequence_bits


class CanLayout(StrictModel):
    """One sample over several CAN frames (``frame_ids``, sent in this order).

    Every frame carries the sample's sequence counter (its low ``tag_bits`` bits) at byte ``tag_offset``;
    the other ``payload_bytes`` bytes of the frames, concatenated in id order, form the ``record``.
    """

    transport: Literal["can"]
    name: str
    description: str = ""
    frame_ids: tuple[int, ...] = Field(min_length=1)
    extended_id: bool = False
    tag_offset: int = Field(ge=0, le=7)
    tag_bits: Literal[8] = 8
    payload_bytes: int = Field(ge=1, le=7)
    record: RecordLayout

    @property
    def frame_bytes(self) -> int:
        return self.payload_bytes + 1

    @property
    def counter_modulus(self) -> int:
        return 1 << self.tag_bits


def _record_dtype(layout: RecordLayout) -> np.dtype[Any]:
    specs = [f for f in layout.fields if f.type not in _INT24]
    codes = []
    for spec in specs:
        order = ">" if (spec.endian or layout.endian) == "big" else "<"
        codes.append(order + _TYPE_CODES[spec.type])
    return np.dtype(
        {
            "names": [f.key for f in specs],
            "formats": codes,
            "offsets": [f.offset for f in specs],
            "itemsize": layout.length,
        }
    )


# --- checksums -----------------------------------------------------------------------------------


@cache
def _crc_byte_table(width: int, poly: int) -> NDArray[np.uint64]:
    """Classic MSB-first table: CRC of one byte ``b`` with init 0."""
    mask = (1 << width) - 1
    top = 1 << (width - 1)
    table = np.zeros(256, np.uint64)
    for byte in range(256):
        crc = byte << (width - 8)
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & mask if crc & top else (crc << 1) & mask
        table[byte] = crc
    return table


@cache
def _crc_position_tables(width: int, poly: int, init: int, length: int) -> tuple[NDArray[Any], int]:
    """Per-position tables for a message of ``length`` bytes, and the init term.

    A non-reflected CRC with xorout 0 is affine over GF(2): crc(m) = crc_init(length) ⊕ ⨁_j T_j[m_j],
    where T_j[b] is the CRC (init 0) of byte b at position j followed by length-1-j zero bytes. So the
    CRC of many messages is one table lookup and one XOR per byte position, with no carried state.
    """
    mask = (1 << width) - 1
    table = _crc_byte_table(width, poly)
    shift = np.uint64(width - 8)

    def through_zero_byte(crc: NDArray[np.uint64]) -> NDArray[np.uint64]:
        return ((crc << np.uint64(8)) & np.uint64(mask)) ^ table[(crc >> shift) & np.uint64(0xFF)]

    dtype = np.uint32 if width == 32 else np.uint8
    positions = np.empty((length, 256), dtype)
    current = table.copy()
    for j in range(length - 1, -1, -1):
        positions[j] = current
        current = through_zero_byte(current)
    init_term = np.array([init], np.uint64)
    for _ in range(length):
        init_term = through_zero_byte(init_term)
    return positions, int(init_term[0])


_CRC_ROWS_PER_GATHER = 4096


@cache
def _crc_flat_tables(width: int, poly: int, init: int, length: int) -> tuple[NDArray[Any], NDArray[Any], int]:
    """The position tables as one flat array, each position's offset into it, and the init term."""
    tables, init_term = _crc_position_tables(width, poly, init, length)
    offset_type = np.uint16 if length * 256 <= 1 << 16 else np.intp
    offsets = (np.arange(length, dtype=np.intp) * 256).astype(offset_type)
    return np.ascontiguousarray(tables).reshape(-1), offsets[:, None], init_term


# From this many rows on, a CRC is worked out a position pair at a time (see _crc_pair_tables).
_CRC_PAIR_MIN_ROWS = 1024


@cache
def _crc_pair_tables(
    width: int, poly: int, init: int, length: int
) -> tuple[NDArray[Any], NDArray[Any] | None, int]:
    """Tables of two adjacent positions at once: P_k[(a << 8) | b] = T_2k[a] ⊕ T_2k+1[b] (65536 entries
    each), an odd length's last position table, and the init term (see :func:`_crc_position_tables`)."""
    tables, init_term = _crc_position_tables(width, poly, init, length)
    pairs = length // 2
    paired = tables[0 : 2 * pairs : 2, :, None] ^ tables[1 : 2 * pairs : 2, None, :]
    last = tables[-1] if length % 2 else None
    return np.ascontiguousarray(paired.reshape(pairs, 65536)), last, init_term


def _crc_by_pairs(messages: U8, width: int, poly: int, init: int) -> NDArray[Any]:
    # Half the lookups of the byte tables, each a take() from one position's table along a contiguous
    # row of the transposed messages: about a third of the cost per row for a minute of IMU frames.
    length = messages.shape[1]
    paired, last, init_term = _crc_pair_tables(width, poly, init, length)
    words = np.ascontiguousarray(messages[:, : 2 * paired.shape[0]]).view(">u2").T.copy()
    crc = paired[0].take(words[0])
    for k in range(1, paired.shape[0]):
        crc ^= paired[k].take(words[k])
    if last is not None:
        crc ^= last.take(messages[:, -1])
    crc ^= crc.dtype.type(init_term)
    return crc


def _crc(messages: U8, width: int, poly: int, init: int) -> NDArray[Any]:
    rows = messages.shape[0]
    if rows >= _CRC_PAIR_MIN_ROWS and messages.shape[1] >= 2:
        return _crc_by_pairs(messages, width, poly, init)
    flat, offsets, init_term = _crc_flat_tables(width, poly, init, messages.shape[1])
    crc = np.empty(rows, flat.dtype)
    # One gather of every (position, byte) term and one XOR reduction across positions per batch of rows:
    # a few numpy calls per block instead of two per byte position.
    for start in range(0, rows, _CRC_ROWS_PER_GATHER):
        batch = messages[start : start + _CRC_ROWS_PER_GATHER]
        terms = flat[batch.T + offsets]
        np.bitwise_xor.reduce(terms, axis=0, out=crc[start : start + batch.shape[0]])
    crc ^= flat.dtype.type(init_term)
    return crc


def crc32_mpeg2(messages: U8) -> NDArray[np.uint32]:
    """CRC-32/MPEG-2 of each row of an (N, M) uint8 array."""
    return _crc(messages, 32, 0x04C11DB7, 0xFFFFFFFF)


def crc8(messages: U8, poly: int = 0x07, init: int = 0x00) -> NDArray[np.uint8]:
    """CRC-8 (no reflection, xorout 0) of each row of an (N, M) uint8 array."""
    return _crc(messages, 8, poly, init)


def compute_checksums(spec: ChecksumSpec, frames: U8) -> NDArray[Any]:
    """The checksum of each frame (rows of ``frames``) per ``spec``, as unsigned integers."""
    covered = frames[:, spec.start : spec.end]
    if spec.kind == "crc32_mpeg2":
        return crc32_mpeg2(covered)
    if spec.kind == "crc8":
        return crc8(covered, spec.poly, spec.init)
    if spec.kind == "xor":
        return np.bitwise_xor.reduce(covered, axis=1)
    if spec.kind == "sum":
        total = covered.sum(axis=1, dtype=np.uint64)
        return total & np.uint64((1 << (8 * spec.width_bytes)) - 1)
    raise ValueError(f"checksum kind {spec.kind!r} has no value")


def _checksum_dtype(spec: ChecksumSpec, layout_endian: str) -> np.dtype[Any]:
    order = ">" if (spec.endian or layout_endian) == "big" else "<"
    return np.dtype(f"{order}u{spec.width}")


def _stored_checksums(layout: FrameLayout, frames: U8) -> NDArray[Any]:
    spec = layout.checksum
    raw = np.ascontiguousarray(frames[:, spec.offset : spec.offset + spec.width])
    return raw.reshape(-1).view(_checksum_dtype(spec, layout.endian)).astype(np.uint64)


def checksum_ok(layout: FrameLayout, frames: U8) -> NDArray[np.bool_]:
    """Which rows of ``frames`` (N × layout.length) carry a correct checksum."""
    if layout.checksum.kind == "none":
        return np.ones(frames.shape[0], bool)
    computed = compute_checksums(layout.checksum, frames).astype(np.uint64)
    return np.asarray(computed == _stored_checksums(layout, frames))


def frame_ok(layout: FrameLayout, frames: U8) -> NDArray[np.bool_]:
    """Which rows of ``frames`` are whole frames: a correct checksum and the end bytes in place."""
    ok = checksum_ok(layout, frames)
    trailer = layout.trailer_bytes
    if trailer:
        ok &= (frames[:, layout.length - len(trailer) :] == np.frombuffer(trailer, np.uint8)).all(axis=1)
    return ok


# --- loading and checking layouts ----------------------------------------------------------------


def _resolve(name_or_path: str | Path) -> Path:
    text = str(name_or_path)
    if "/" in text or text.endswith((".yaml", ".yml")):
        return Path(text)
    path = PROFILE_DIR / f"{text}.yaml"
    if not path.exists():
        known = ", ".join(sorted(p.stem for p in PROFILE_DIR.glob("*.yaml")))
        raise ConfigError(text, None, "", f"no built-in IMU layout of that name (built in: {known})")
    return path


def _fail(path: Path, index: dict[PathKey, int], key: PathKey, message: str) -> ConfigError:
    return ConfigError(path, line_of(index, key), format_field(key), message)


def _check_record(
    layout: RecordLayout,
    path: Path,
    index: dict[PathKey, int],
    prefix: PathKey,
    reserved: list[tuple[int, int, str]],
    required: tuple[str, ...],
) -> None:
    """Fields inside the record, no overlaps, each required meaning exactly once (temperature once per
    channel), the validity rule and the model's temperature channel."""
    seen: dict[str, int] = {}
    spans = list(reserved)
    for i, spec in enumerate(layout.fields):
        key: PathKey = (*prefix, "fields", i)
        if spec.channel is not None and spec.meaning != "temperature":
            raise _fail(path, index, (*key, "channel"), "only a temperature field has a channel")
        if spec.key in seen:
            raise _fail(
                path,
                index,
                (*key, "meaning" if spec.channel is None else "channel"),
                f"{spec.key} appears twice (also fields[{seen[spec.key]}])",
            )
        seen[spec.key] = i
        size = _type_size(spec.type)
        if spec.offset + size > layout.length:
            raise _fail(
                path,
                index,
                (*key, "offset"),
                f"{spec.type} at {spec.offset} ends at {spec.offset + size}, past the length {layout.length}",
            )
        for start, end, what in spans:
            if spec.offset < end and start < spec.offset + size:
                raise _fail(
                    path,
                    index,
                    (*key, "offset"),
                    f"bytes {spec.offset}..{spec.offset + size - 1} overlap {what}",
                )
        spans.append((spec.offset, spec.offset + size, f"fields[{i}] ({spec.key})"))
        if spec.meaning in ("status", "sequence") and not _is_integer_type(spec.type):
            raise _fail(path, index, (*key, "type"), f"{spec.meaning} must be an integer type")
    meanings = {spec.meaning for spec in layout.fields}
    for meaning in required:
        if meaning not in meanings:
            raise _fail(path, index, (*prefix, "fields"), f"a field with meaning {meaning} is required")
    _check_temperatures(layout, path, index, prefix)
    _check_validity(layout, path, index, prefix)


def _check_temperatures(layout: RecordLayout, path: Path, index: dict[PathKey, int], prefix: PathKey) -> None:
    temperatures = [(i, f) for i, f in enumerate(layout.fields) if f.meaning == "temperature"]
    channels = [f.channel for _, f in temperatures]
    if len(temperatures) > 1:
        for i, spec in temperatures:
            if spec.channel is None:
                raise _fail(
                    path,
                    index,
                    (*prefix, "fields", i, "meaning"),
                    "with several temperature fields each needs a channel (a name)",
                )
        if layout.temperature_channel is None:
            raise _fail(
                path,
                index,
                (*prefix, "fields"),
                f"with several temperature fields, temperature_channel must name the one that drives the "
                f"model: one of {', '.join(map(str, channels))}",
            )
    if layout.temperature_channel is not None and layout.temperature_channel not in channels:
        raise _fail(
            path,
            index,
            (*prefix, "temperature_channel"),
            f"must be the channel of a temperature field: one of {', '.join(str(c) for c in channels if c)}"
            if any(channels)
            else "no temperature field has a channel",
        )


def _check_validity(layout: RecordLayout, path: Path, index: dict[PathKey, int], prefix: PathKey) -> None:
    valid = layout.valid
    if valid is None:
        return
    if layout.field("status") is None:
        raise _fail(path, index, (*prefix, "valid"), "needs a field with meaning status")
    if valid.value & ~valid.mask:
        raise _fail(
            path, index, (*prefix, "valid", "value"), f"must have no bits outside mask {valid.mask:#x}"
        )
    if layout.status_ok & valid.mask != valid.value:
        raise _fail(
            path,
            index,
            (*prefix, "status_ok"),
            f"{layout.status_ok:#x} is not valid by the layout's own rule (status & {valid.mask:#x} == "
            f"{valid.value:#x})",
        )


def _check_frame(layout: FrameLayout, path: Path, index: dict[PathKey, int]) -> None:
    header = layout.header_bytes
    trailer = layout.trailer_bytes
    if len(header) + len(trailer) >= layout.length:
        raise _fail(
            path,
            index,
            ("header",),
            f"{len(header)} header and {len(trailer)} end bytes leave no room in a "
            f"{layout.length}-byte frame",
        )
    spec = layout.checksum
    reserved = [(0, len(header), "the header")]
    if trailer:
        reserved.append((layout.length - len(trailer), layout.length, "the end bytes"))
    if spec.kind != "none":
        if not 0 <= spec.start < spec.end <= layout.length:
            raise _fail(
                path,
                index,
                ("checksum", "end"),
                f"range {spec.start}..{spec.end} must lie within 0..{layout.length}",
            )
        if spec.offset + spec.width > layout.length:
            raise _fail(
                path,
                index,
                ("checksum", "offset"),
                f"a {spec.width}-byte checksum at {spec.offset} ends past the frame",
            )
        if spec.offset < spec.end and spec.start < spec.offset + spec.width:
            raise _fail(
                path, index, ("checksum", "offset"), "the checksum must not lie inside the bytes it covers"
            )
        for start, end, what in reserved[1:]:
            if spec.offset < end and start < spec.offset + spec.width:
                raise _fail(path, index, ("checksum", "offset"), f"the checksum overlaps {what}")
        reserved.append((spec.offset, spec.offset + spec.width, "the checksum"))
    _check_record(layout, path, index, (), reserved, (*_RECORD_REQUIRED, "sequence"))
    _check_counter(layout, path, index)


def _check_counter(layout: FrameLayout, path: Path, index: dict[PathKey, int]) -> None:
    seq = layout.field("sequence")
    assert seq is not None
    if (layout.sequence_bits is None) == (layout.sequence_modulus is None):
        raise _fail(
            path,
            index,
            ("sequence_modulus" if layout.sequence_modulus is not None else "sequence_bits",),
            "give exactly one of sequence_bits (a counter wrapping at 2^bits) and sequence_modulus "
            "(one counting sequence_first … sequence_first + sequence_modulus − 1)",
        )
    low, high = _integer_bounds(seq.type)
    if layout.sequence_bits is not None:
        if layout.sequence_first:
            raise _fail(
                path, index, ("sequence_first",), "goes with sequence_modulus (a 2^bits counter starts at 0)"
            )
        if layout.sequence_bits > 8 * _type_size(seq.type):
            raise _fail(
                path,
                index,
                ("sequence_bits",),
                f"{layout.sequence_bits} bits do not fit the {seq.type} sequence field",
            )
        return
    last = layout.sequence_first + layout.counter_modulus - 1
    if last > high or layout.sequence_first < low:
        raise _fail(
            path,
            index,
            ("sequence_modulus",),
            f"counter values {layout.sequence_first}..{last} do not fit the {seq.type} sequence field "
            f"({low}..{high})",
        )


def _check_can(layout: CanLayout, path: Path, index: dict[PathKey, int]) -> None:
    if len(set(layout.frame_ids)) != len(layout.frame_ids):
        raise _fail(path, index, ("frame_ids",), "ids must be distinct")
    id_limit = 1 << (29 if layout.extended_id else 11)
    for i, frame_id in enumerate(layout.frame_ids):
        if not 0 <= frame_id < id_limit:
            raise _fail(path, index, ("frame_ids", i), f"must be in 0..{id_limit - 1:#x}")
    if layout.tag_offset > layout.payload_bytes:
        raise _fail(
            path,
            index,
            ("tag_offset",),
            f"must be in 0..{layout.payload_bytes} (one byte of a {layout.frame_bytes}-byte frame)",
        )
    expected = layout.payload_bytes * len(layout.frame_ids)
    if layout.record.length != expected:
        raise _fail(
            path,
            index,
            ("record", "length"),
            f"must be payload_bytes × frames = {expected}",
        )
    _check_record(layout.record, path, index, ("record",), [], _RECORD_REQUIRED)
    if layout.record.field("sequence") is not None:
        raise _fail(
            path, index, ("record", "fields"), "the sequence comes from the tag byte, not a record field"
        )


def _read_transport(name_or_path: str | Path, transport: str) -> tuple[Path, Any, dict[PathKey, int]]:
    path = _resolve(name_or_path)
    data, index = read_yaml(path)
    found = data.get("transport") if isinstance(data, dict) else None
    if isinstance(data, dict) and found != transport:
        loader = "load_can_layout" if found == "can" else "load_layout"
        hint = f"; a {found!r} layout is read by {loader}" if found in ("serial", "can") else ""
        raise _fail(path, index, ("transport",), f"must be {transport!r} here (got {found!r}){hint}")
    return path, data, index


def load_layout(name_or_path: str | Path) -> FrameLayout:
    """A serial frame layout: a built-in name (``kvh1750``, ``fogcal_sim``) or a YAML file path."""
    path, data, index = _read_transport(name_or_path, "serial")
    layout = validate_data(FrameLayout, data, path, index)
    _check_frame(layout, path, index)
    return layout


def load_can_layout(name_or_path: str | Path) -> CanLayout:
    """A CAN layout: a built-in name (``fogcal_sim_can``) or a YAML file path."""
    path, data, index = _read_transport(name_or_path, "can")
    layout = validate_data(CanLayout, data, path, index)
    _check_can(layout, path, index)
    return layout


# --- encoding and decoding -----------------------------------------------------------------------


def encode_frames(
    layout: FrameLayout,
    seq: NDArray[Any],
    gyro: F64,
    accel: F64,
    temperature_c: F64,
    status: NDArray[Any],
    rate_hz: float | None = None,
) -> bytes:
    """Frames for N samples (gyro in °/s, accel in g; ``rate_hz`` for a layout of increments), the
    sample count ``seq`` as the layout's counter (wrapped, from ``sequence_first``)."""
    sequence = np.asarray(seq, np.int64) % layout.counter_modulus + layout.sequence_first
    frames = layout.encode_records(gyro, accel, temperature_c, status, sequence, rate_hz)
    header = layout.header_bytes
    frames[:, : len(header)] = np.frombuffer(header, np.uint8)
    trailer = layout.trailer_bytes
    if trailer:
        frames[:, layout.length - len(trailer) :] = np.frombuffer(trailer, np.uint8)
    spec = layout.checksum
    if spec.kind != "none":
        values = compute_checksums(spec, frames).astype(_checksum_dtype(spec, layout.endian))
        frames[:, spec.offset : spec.offset + spec.width] = values.view(np.uint8).reshape(-1, spec.width)
    return frames.tobytes()


@dataclass(frozen=True)
class DecodedBlock:
    """The good frames of one :meth:`BlockDecoder.feed`, in stream order, and what it rejected."""

    sequence: I64  # counter values from 0 (masked to the layout's width, or less sequence_first)
    gyro_dps: F64  # (N, 3)
    accel_g: F64  # (N, 3)
    temperature_c: F64
    status: I64
    frames: int
    rejected: int  # invalid samples included
    invalid: int
    resyncs: int
    stream_offset: I64  # where each good frame starts in the whole stream fed so far (bytes)

    def __len__(self) -> int:
        return self.frames


class BlockDecoder:
    """Stateful, chunking-invariant decoder of a serial frame stream.

    Counters (cumulative): ``frames`` good, ``rejected`` (a header followed by a bad checksum or end
    bytes, which is also how a truncated frame shows; a whole frame whose status marks it invalid or
    whose counter is out of its range), ``invalid`` (of those, the ones the status marked), ``resyncs``
    (runs of bytes skipped to find the next frame; one run may span several feeds), ``bytes`` fed.
    ``rate_hz`` (samples/s) is needed by a layout of increments.
    """

    def __init__(self, layout: FrameLayout, rate_hz: float | None = None) -> None:
        _per_sample_factor(layout, rate_hz)
        self.layout = layout
        self.rate_hz = rate_hz
        self._header = np.frombuffer(layout.header_bytes, np.uint8)
        self._tail = b""
        self._skipping = False
        self.frames = 0
        self.rejected = 0
        self.invalid = 0
        self.resyncs = 0
        self.bytes = 0

    def feed(self, data: bytes) -> DecodedBlock:
        self.bytes += len(data)
        buf = self._tail + data if self._tail else bytes(data)
        arr = np.frombuffer(buf, np.uint8)
        n = arr.size
        length = self.layout.length
        base = self.bytes - n
        clean = self._clean_run(arr)
        if clean is not None:
            offsets = base + np.arange(clean.shape[0], dtype=np.int64) * length
            return self._decoded(clean, frames=clean.shape[0], rejected=0, resyncs=0, offsets=offsets)
        candidates = self._find_headers(arr)
        complete = candidates[candidates + length <= n]
        windows = (
            np.lib.stride_tricks.sliding_window_view(arr, length)[complete]
            if complete.size
            else np.empty((0, length), np.uint8)
        )
        ok = frame_ok(self.layout, windows)
        accepted_rows = self._non_overlapping(complete, ok)
        accepted = complete[accepted_rows]

        end_of_frames = int(accepted[-1]) + length if accepted.size else 0
        tail_start = self._tail_start(arr, candidates, end_of_frames)
        self._tail = buf[tail_start:]

        # Candidates that start inside an accepted frame are payload bytes that happen to look like a
        # header; every other complete candidate that was not accepted is a rejected frame.
        unaccepted = np.ones(complete.size, bool)
        unaccepted[accepted_rows] = False
        not_accepted = complete[unaccepted]
        if accepted.size and not_accepted.size:
            k = np.searchsorted(accepted, not_accepted, side="right") - 1
            inside = (k >= 0) & (not_accepted < accepted[np.maximum(k, 0)] + length)
            rejected = int(np.count_nonzero(~inside))
        else:
            rejected = int(not_accepted.size)

        resyncs = self._count_skips(accepted, length, tail_start)
        good = windows if accepted_rows.size == windows.shape[0] else windows[accepted_rows]
        offsets = base + accepted.astype(np.int64)
        return self._decoded(
            good, frames=int(accepted.size), rejected=rejected, resyncs=resyncs, offsets=offsets
        )

    def _clean_run(self, arr: U8) -> U8 | None:
        """``arr`` as (N, length) frames if it is nothing but whole, good frames back to back, else None.

        The common case (a healthy stream read up to a frame boundary) then skips the header search:
        the general path would accept exactly these frames (earliest first, non-overlapping), count no
        rejects (every other header look-alike lies inside an accepted frame) and keep no tail.
        """
        length = self.layout.length
        if arr.size == 0 or arr.size % length:
            return None
        frames = arr.reshape(-1, length)
        if not (frames[:, : self._header.size] == self._header).all():
            return None
        if not frame_ok(self.layout, frames).all():
            return None
        self._tail = b""
        self._skipping = False
        return frames

    def _decoded(self, good: U8, *, frames: int, rejected: int, resyncs: int, offsets: I64) -> DecodedBlock:
        layout = self.layout
        decoded = layout.decode_records(good, self.rate_hz)
        if layout.sequence_bits is not None:
            sequence = decoded["sequence"] & (layout.counter_modulus - 1)
            usable = decoded["valid"]
        else:
            sequence = decoded["sequence"] - layout.sequence_first
            usable = decoded["valid"] & (sequence >= 0) & (sequence < layout.counter_modulus)
        invalid = int(usable.size - np.count_nonzero(decoded["valid"]))
        unusable = int(usable.size - np.count_nonzero(usable))
        if unusable:
            sequence, offsets = sequence[usable], offsets[usable]
            decoded = {key: value[usable] for key, value in decoded.items() if key != "sequence"}
        block = DecodedBlock(
            sequence=sequence,
            gyro_dps=decoded["gyro_dps"],
            accel_g=decoded["accel_g"],
            temperature_c=decoded["temperature_c"],
            status=decoded["status"],
            frames=frames - unusable,
            rejected=rejected + unusable,
            invalid=invalid,
            resyncs=resyncs,
            stream_offset=offsets,
        )
        self.frames += block.frames
        self.rejected += block.rejected
        self.invalid += invalid
        self.resyncs += resyncs
        return block

    def _find_headers(self, arr: U8) -> NDArray[np.intp]:
        hlen = self._header.size
        if arr.size < hlen:
            return np.empty(0, np.intp)
        positions = np.flatnonzero(arr[: arr.size - hlen + 1] == self._header[0])
        for k in range(1, hlen):
            positions = positions[arr[positions + k] == self._header[k]]
        return positions

    def _non_overlapping(self, complete: NDArray[np.intp], ok: NDArray[np.bool_]) -> NDArray[np.intp]:
        """Rows of ``complete`` to accept: good checksum, earliest first, not overlapping."""
        rows = np.flatnonzero(ok)
        length = self.layout.length
        if rows.size < 2 or np.all(np.diff(complete[rows]) >= length):
            return rows
        # A weak checksum (xor, sum, crc8) can pass by chance on a header look-alike; keep the
        # earliest frame and drop any that would overlap it.
        kept: list[int] = []
        next_free = -1
        for row, start in zip(rows.tolist(), complete[rows].tolist(), strict=True):
            if start >= next_free:
                kept.append(row)
                next_free = start + length
        return np.asarray(kept, np.intp)

    def _tail_start(self, arr: U8, candidates: NDArray[np.intp], end_of_frames: int) -> int:
        """Where the bytes to keep for the next feed begin: an incomplete frame or a partial header."""
        n = arr.size
        length = self.layout.length
        pending = candidates[(candidates >= end_of_frames) & (candidates + length > n)]
        if pending.size:
            return int(pending[0])
        hlen = self._header.size
        for start in range(max(end_of_frames, n - hlen + 1), n):
            if np.array_equal(arr[start:], self._header[: n - start]):
                return start
        return n

    def _count_skips(self, accepted: NDArray[np.intp], length: int, tail_start: int) -> int:
        """Runs of skipped bytes in [0, tail_start) outside the accepted frames."""
        starts = np.concatenate(([0], accepted + length))
        ends = np.concatenate((accepted, [tail_start]))
        gaps = ends > starts
        count = int(np.count_nonzero(gaps))
        if gaps[0] and self._skipping:
            count -= 1  # the same run of garbage as at the end of the previous feed
        self._skipping = bool(gaps[-1]) or (self._skipping and accepted.size == 0 and tail_start == 0)
        return count
