import itertools
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.config import ConfigError
from drivers.frames import (
    _CRC_PAIR_MIN_ROWS,
    PROFILE_DIR,
    BlockDecoder,
    FrameLayout,
    crc8,
    crc32_mpeg2,
    encode_frames,
    load_can_layout,
    load_layout,
)
from tests.orchestrator.campaigns import run_fogcal

SIM = load_layout("fogcal_sim")
MOSTATECH = load_layout("mostatech")
BEWIS = load_layout("bewis_bw_imu720")


def as_rows(*messages: bytes) -> np.ndarray:
    return np.array([np.frombuffer(m, np.uint8) for m in messages])


def crc32_mpeg2_reference(data: bytes) -> int:
    """CRC-32/MPEG-2 by the bit-reversal identity with zlib's reflected CRC-32."""
    reflected = bytes(int(f"{b:08b}"[::-1], 2) for b in data)
    # zlib computes the reflected CRC with init/xorout 0xFFFFFFFF; undo the xorout, reverse the bits.
    crc = zlib.crc32(reflected) ^ 0xFFFFFFFF
    return int(f"{crc:032b}"[::-1], 2)


def test_crc32_mpeg2_check_value() -> None:
    assert int(crc32_mpeg2(as_rows(b"123456789"))[0]) == 0x0376E6E7


def test_crc8_check_values() -> None:
    assert int(crc8(as_rows(b"123456789"))[0]) == 0xF4  # CRC-8/SMBUS: poly 0x07, init 0
    assert int(crc8(as_rows(b"123456789"), poly=0x07, init=0x52)[0]) == 0x99


def test_crc32_matches_an_independent_implementation_row_by_row() -> None:
    rng = np.random.default_rng(3)
    rows = rng.integers(0, 256, (50, 32), np.uint8)
    expected = [crc32_mpeg2_reference(row.tobytes()) for row in rows]
    assert crc32_mpeg2(rows).tolist() == expected


@pytest.mark.parametrize("length", [2, 9, 36])
def test_crc_of_a_large_block_matches_the_row_by_row_value(length: int) -> None:
    # From _CRC_PAIR_MIN_ROWS rows on, the CRC goes two byte positions at a time.
    rng = np.random.default_rng(length)
    rows = rng.integers(0, 256, (_CRC_PAIR_MIN_ROWS + 3, length), np.uint8)
    expected = [crc32_mpeg2_reference(row.tobytes()) for row in rows]
    assert crc32_mpeg2(rows).tolist() == expected
    by_row = [int(crc8(row[None, :], poly=0x07, init=0x52)[0]) for row in rows]
    assert crc8(rows, poly=0x07, init=0x52).tolist() == by_row


def sim_samples(n: int, seed: int = 0) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    return (
        np.arange(n),
        rng.normal(0, 50, (n, 3)),
        rng.normal(0, 1, (n, 3)),
        rng.uniform(-40, 80, n),
        np.full(n, 0x77),
    )


def test_sim_layout_round_trip_within_its_resolution() -> None:
    seq, gyro, accel, temp, status = sim_samples(500)
    block = BlockDecoder(SIM).feed(encode_frames(SIM, seq, gyro, accel, temp, status))
    assert block.frames == 500 and block.rejected == 0 and block.resyncs == 0
    assert block.sequence.tolist() == seq.tolist()
    np.testing.assert_array_equal(block.gyro_dps, gyro.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(block.accel_g, accel.astype(np.float32).astype(np.float64))
    assert np.max(np.abs(block.temperature_c - temp)) <= 0.005 + 1e-9
    assert block.status.tolist() == status.tolist()


def test_sequence_is_masked_to_the_counter_width() -> None:
    _, gyro, accel, temp, status = sim_samples(3)
    seq = np.array([2**32 - 1, 2**32, 2**32 + 1])
    block = BlockDecoder(SIM).feed(encode_frames(SIM, seq, gyro, accel, temp, status))
    assert block.sequence.tolist() == [2**32 - 1, 0, 1]


def test_garbage_and_a_corrupt_frame_are_skipped_and_counted() -> None:
    seq, gyro, accel, temp, status = sim_samples(10)
    frames = encode_frames(SIM, seq, gyro, accel, temp, status)
    n = SIM.length
    corrupt = bytearray(frames[5 * n : 6 * n])
    corrupt[20] ^= 0x10
    stream = b"\x01\x02\x03" + frames[: 3 * n] + b"junk" + frames[3 * n : 5 * n] + corrupt + frames[6 * n :]
    decoder = BlockDecoder(SIM)
    block = decoder.feed(stream)
    assert block.sequence.tolist() == [0, 1, 2, 3, 4, 6, 7, 8, 9]
    assert (decoder.frames, decoder.rejected, decoder.resyncs, decoder.bytes) == (9, 1, 3, len(stream))


def test_a_truncated_frame_is_rejected_and_the_next_one_found() -> None:
    seq, gyro, accel, temp, status = sim_samples(4)
    frames = encode_frames(SIM, seq, gyro, accel, temp, status)
    n = SIM.length
    stream = frames[: n + 17] + frames[2 * n :]  # frame 1 cut after 17 bytes
    decoder = BlockDecoder(SIM)
    assert decoder.feed(stream).sequence.tolist() == [0, 2, 3]
    assert (decoder.rejected, decoder.resyncs) == (1, 1)


def test_incomplete_frame_at_the_end_waits_for_the_next_feed() -> None:
    seq, gyro, accel, temp, status = sim_samples(2)
    frames = encode_frames(SIM, seq, gyro, accel, temp, status)
    decoder = BlockDecoder(SIM)
    assert decoder.feed(frames[:-5]).frames == 1
    assert decoder.feed(frames[-5:]).sequence.tolist() == [1]
    assert (decoder.rejected, decoder.resyncs) == (0, 0)


def test_a_run_of_garbage_over_several_feeds_is_one_resync() -> None:
    seq, gyro, accel, temp, status = sim_samples(2)
    frames = encode_frames(SIM, seq, gyro, accel, temp, status)
    decoder = BlockDecoder(SIM)
    decoder.feed(frames[: SIM.length])
    for _ in range(5):
        decoder.feed(b"\x00" * 100)
    decoder.feed(frames[SIM.length :])
    assert (decoder.frames, decoder.resyncs) == (2, 1)


def run_in_chunks(
    layout: FrameLayout, stream: bytes, cuts: list[int]
) -> tuple[list[int], np.ndarray, tuple[int, ...]]:
    """Sequence numbers, gyro values and counters of ``stream`` fed in pieces cut at ``cuts``."""
    decoder = BlockDecoder(layout)
    seqs: list[int] = []
    gyros = []
    bounds = [0, *sorted(c % (len(stream) + 1) for c in cuts), len(stream)]
    for a, b in itertools.pairwise(bounds):
        block = decoder.feed(stream[a:b])
        seqs += block.sequence.tolist()
        gyros.append(block.gyro_dps)
    return seqs, np.concatenate(gyros), (decoder.frames, decoder.rejected, decoder.resyncs, decoder.bytes)


@settings(max_examples=60, deadline=None)
@given(
    cuts=st.lists(st.integers(0, 10_000), max_size=12),
    flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 7)), max_size=6),
    junk=st.lists(st.tuples(st.integers(0, 10_000), st.binary(min_size=1, max_size=60)), max_size=4),
)
def test_chunked_corrupted_streams_decode_the_same_and_only_to_true_frames(
    cuts: list[int], flips: list[tuple[int, int]], junk: list[tuple[int, bytes]]
) -> None:
    seq, gyro, accel, temp, status = sim_samples(60, seed=1)
    stream = bytearray(encode_frames(SIM, seq, gyro, accel, temp, status))
    for at, burst in junk:
        at %= len(stream)
        stream[at:at] = burst
    for at, bit in flips:
        stream[at % len(stream)] ^= 1 << bit
    whole = run_in_chunks(SIM, bytes(stream), [])
    chunked = run_in_chunks(SIM, bytes(stream), cuts)
    assert whole[0] == chunked[0]
    assert whole[2] == chunked[2]
    np.testing.assert_array_equal(whole[1], chunked[1])
    # Every frame that comes out is one that went in, unaltered.
    np.testing.assert_array_equal(whole[1], gyro[whole[0]].astype(np.float32).astype(np.float64))
    assert len(set(whole[0])) == len(whole[0])


@pytest.mark.parametrize("layout", [MOSTATECH, BEWIS], ids=lambda layout: layout.name)
@settings(max_examples=40, deadline=None)
@given(
    cuts=st.lists(st.integers(0, 5_000), max_size=12),
    junk=st.lists(st.tuples(st.integers(0, 5_000), st.binary(min_size=1, max_size=60)), max_size=4),
    invalid=st.sets(st.integers(0, 59), max_size=5),
)
def test_vendor_layout_streams_decode_the_same_in_any_chunks(
    layout: FrameLayout, cuts: list[int], junk: list[tuple[int, bytes]], invalid: set[int]
) -> None:
    seq, gyro, accel, temp, status = sim_samples(60, seed=2)
    status = np.where(np.isin(seq, sorted(invalid)), 0x00, layout.status_ok)
    clean = encode_frames(layout, seq, gyro, accel, temp, status)
    stream = bytearray(clean)
    for at, burst in junk:
        at %= len(stream)
        stream[at:at] = burst
    whole = run_in_chunks(layout, bytes(stream), [])
    chunked = run_in_chunks(layout, bytes(stream), cuts)
    assert whole[0] == chunked[0] and whole[2] == chunked[2]
    np.testing.assert_array_equal(whole[1], chunked[1])
    reference = BlockDecoder(layout).feed(clean)
    # A sample marked invalid never comes out (only Bewis has the status bits to mark one).
    expected_invalid = len(invalid) if layout.valid is not None else 0
    assert (reference.frames, reference.invalid) == (60 - expected_invalid, expected_invalid)
    kept = dict(zip(reference.sequence.tolist(), reference.gyro_dps.tolist(), strict=True))
    # Junk may hide frames or (weak checksums) pass a look-alike, but no good frame is altered.
    for number, values in zip(whole[0], whole[1].tolist(), strict=True):
        if number in kept:
            assert values == kept[number]


def field_layout(type_name: str, endian: str) -> FrameLayout:
    """A 16-byte frame whose gyro_x is a 24-bit field at offset 3 (scale 1: values are the raw counts)."""
    return FrameLayout.model_validate(
        {
            "transport": "serial",
            "name": f"{type_name}_{endian}",
            "length": 16,
            "endian": "little",
            "header": "A5",
            "gyro_units": "dps",
            "sequence_bits": 8,
            "fields": [
                {"meaning": "sequence", "offset": 1, "type": "u8"},
                {"meaning": "gyro_x", "offset": 3, "type": type_name, "endian": endian},
                {"meaning": "gyro_y", "offset": 6, "type": "i8"},
                {"meaning": "gyro_z", "offset": 7, "type": "i8"},
                {"meaning": "accel_x", "offset": 8, "type": "i8"},
                {"meaning": "accel_y", "offset": 9, "type": "i8"},
                {"meaning": "accel_z", "offset": 10, "type": "i8"},
                {"meaning": "temperature", "offset": 11, "type": "i16"},
            ],
            "checksum": {"kind": "sum", "start": 1, "end": 15, "offset": 15},
        }
    )


INT24_LAYOUTS = {(t, e): field_layout(t, e) for t in ("u24", "i24") for e in ("little", "big")}


def packed_24(value: int, type_name: str, endian: str) -> bytes:
    """A 24-bit field built with struct: three bytes of the 32-bit packing."""
    code = "i" if type_name == "i24" else "I"
    return struct.pack("<" + code, value)[:3] if endian == "little" else struct.pack(">" + code, value)[1:]


@pytest.mark.parametrize(("type_name", "endian"), list(INT24_LAYOUTS))
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_24_bit_fields_decode_struct_built_frames(type_name: str, endian: str, data: st.DataObject) -> None:
    low, high = (-(1 << 23), (1 << 23) - 1) if type_name == "i24" else (0, (1 << 24) - 1)
    values = data.draw(st.lists(st.integers(low, high), min_size=1, max_size=20))
    layout = INT24_LAYOUTS[(type_name, endian)]
    frames = []
    for k, value in enumerate(values):
        body = bytearray(16)
        body[0] = 0xA5
        body[1] = k
        body[3:6] = packed_24(value, type_name, endian)
        body[15] = sum(body[1:15]) & 0xFF
        frames.append(bytes(body))
    block = BlockDecoder(layout).feed(b"".join(frames))
    assert block.gyro_dps[:, 0].tolist() == [float(v) for v in values]
    # The encoder is the decoder's inverse, and clips what does not fit.
    gyro = np.zeros((len(values), 3))
    gyro[:, 0] = values
    zeros = np.zeros(len(values))
    assert encode_frames(layout, np.arange(len(values)), gyro, gyro * 0, zeros, zeros) == b"".join(frames)
    gyro[:, 0] = [high + 10.0] * len(values)
    clipped = BlockDecoder(layout).feed(
        encode_frames(layout, np.arange(len(values)), gyro, gyro * 0, zeros, zeros)
    )
    assert set(clipped.gyro_dps[:, 0].tolist()) == {float(high)}


INCREMENTS = """transport: serial
name: increments
length: 26
endian: big
header: "5A"
gyro_units: rad_s
gyro_output: increment
accel_output: increment
sequence_bits: 16
fields:
  - {meaning: sequence, offset: 1, type: u16}
  - {meaning: gyro_x, offset: 3, type: i24, scale: 1.0e-9}
  - {meaning: gyro_y, offset: 6, type: i24, scale: 1.0e-9}
  - {meaning: gyro_z, offset: 9, type: i24, scale: 1.0e-9}
  - {meaning: accel_x, offset: 12, type: i24, scale: 1.0e-7}
  - {meaning: accel_y, offset: 15, type: i24, scale: 1.0e-7}
  - {meaning: accel_z, offset: 18, type: i24, scale: 1.0e-7}
  - {meaning: temperature, offset: 21, type: i16, scale: 0.01}
checksum: {kind: crc8, start: 1, end: 23, offset: 23}
end_bytes: "0D 0A"
"""


def test_increments_become_rates_with_the_sample_rate(tmp_path: Path) -> None:
    layout = load_layout(write_layout(tmp_path, INCREMENTS))
    rate_hz = 400.0
    # Δθ of 2e-5 rad and Δv of 2.5e-3 g₀·s per sample at 400 Hz, built with struct (big-endian 24-bit).
    dtheta, dv = 20_000, 25_000
    body = struct.pack(">H", 7) + struct.pack(">i", dtheta)[1:] * 3 + struct.pack(">i", dv)[1:] * 3
    body += struct.pack(">h", 2512)
    frame = b"\x5a" + body + bytes([int(crc8(as_rows(body))[0])]) + b"\r\n"
    assert len(frame) == layout.length
    block = BlockDecoder(layout, rate_hz).feed(frame)
    np.testing.assert_allclose(block.gyro_dps[0], [np.degrees(2e-5) * rate_hz] * 3, rtol=1e-12)
    np.testing.assert_allclose(block.accel_g[0], [2.5e-3 * rate_hz] * 3, rtol=1e-12)
    assert block.temperature_c[0] == pytest.approx(25.12)
    assert (
        encode_frames(
            layout, np.array([7]), block.gyro_dps, block.accel_g, np.array([25.12]), np.zeros(1), rate_hz
        )
        == frame
    )
    with pytest.raises(ValueError, match="increments need the sample rate"):
        BlockDecoder(layout)


def test_several_temperatures_and_the_one_that_drives_the_model() -> None:
    assert BEWIS.temperature_channel == "gyro_x"
    assert BEWIS.resolution("temperature") == 0.0625
    frames = bytearray(
        encode_frames(
            BEWIS, np.arange(2), np.zeros((2, 3)), np.zeros((2, 3)), np.full(2, 30.0), np.full(2, 255)
        )
    )
    # The other channels read differently: only the gyro X temperature (offset 28) comes out.
    for offset in (30, 32, 34, 36, 38):
        frames[offset : offset + 2] = struct.pack("<h", -800)
        frames[42 + offset : 42 + offset + 2] = struct.pack("<h", -800)
    for start in (0, 42):
        frames[start + 40] = 0
        for b in frames[start + 4 : start + 40]:
            frames[start + 40] ^= b
    block = BlockDecoder(BEWIS).feed(bytes(frames))
    assert block.temperature_c.tolist() == [30.0, 30.0]


@settings(max_examples=100, deadline=None)
@given(data=st.binary(max_size=2000), headers=st.lists(st.integers(0, 2000), max_size=10))
def test_random_bytes_never_raise_and_never_yield_frames(data: bytes, headers: list[int]) -> None:
    stream = bytearray(data)
    for at in headers:
        stream[at % (len(stream) + 1) : at % (len(stream) + 1)] = SIM.header_bytes
    decoder = BlockDecoder(SIM)
    block = decoder.feed(bytes(stream))
    assert block.frames == 0 and decoder.frames == 0
    assert decoder.rejected <= len(headers) + len(stream) // SIM.length


@pytest.mark.parametrize("layout", [MOSTATECH, BEWIS], ids=lambda layout: layout.name)
@settings(max_examples=60, deadline=None)
@given(data=st.binary(max_size=2000), headers=st.lists(st.integers(0, 2000), max_size=10))
def test_random_bytes_through_a_vendor_layout_never_raise(
    layout: FrameLayout, data: bytes, headers: list[int]
) -> None:
    stream = bytearray(data)
    for at in headers:
        stream[at % (len(stream) + 1) : at % (len(stream) + 1)] = layout.header_bytes
    decoder = BlockDecoder(layout)
    block = decoder.feed(bytes(stream))
    # A one-byte header and a CRC-8 (MostaTech) let about 1 in 256 look-alikes through: what a
    # layout this weak cannot tell. Whatever comes out is well formed and within the counter's range.
    assert len(block.sequence) == block.frames == decoder.frames
    assert block.gyro_dps.shape == (block.frames, 3)
    assert np.all((block.sequence >= 0) & (block.sequence < layout.counter_modulus))
    assert decoder.invalid <= decoder.rejected
    # Each rejection is a header look-alike at a distinct offset.
    header = layout.header_bytes
    assert decoder.rejected <= sum(1 for i in range(len(stream)) if stream.startswith(header, i))


def write_layout(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "layout.yaml"
    path.write_text(text)
    return path


BEWIS_LIKE = """\
transport: serial
name: bewis_like
length: 28
endian: little
header: "AA AA"
gyro_units: rad_s
sequence_bits: 8
fields:
  - {meaning: sequence, offset: 2, type: u8}
  - {meaning: status, offset: 3, type: u8}
  - {meaning: gyro_x, offset: 4, type: i32, scale: 1.0e-8}
  - {meaning: gyro_y, offset: 8, type: i32, scale: 1.0e-8}
  - {meaning: gyro_z, offset: 12, type: i32, scale: 1.0e-8}
  - {meaning: accel_x, offset: 16, type: i16, scale: 1.0e-4}
  - {meaning: accel_y, offset: 18, type: i16, scale: 1.0e-4}
  - {meaning: accel_z, offset: 20, type: i16, scale: 1.0e-4}
  - {meaning: temperature, offset: 22, type: i16, scale: 0.0625, endian: big}
checksum: {kind: KIND, start: 2, end: 24, offset: 24, width_bytes: 2}
"""


@pytest.mark.parametrize("kind", ["xor", "sum", "crc8"])
def test_other_checksum_kinds_scales_and_rad_s(tmp_path: Path, kind: str) -> None:
    text = BEWIS_LIKE.replace("KIND", kind)
    if kind != "sum":
        text = text.replace(", width_bytes: 2", "")
    layout = load_layout(write_layout(tmp_path, text))
    seq = np.arange(5)
    gyro = np.array([[1.0, -2.0, 0.5]] * 5)
    accel = np.array([[0.0, 0.0, 1.0]] * 5)
    frames = bytearray(encode_frames(layout, seq, gyro, accel, np.full(5, 25.5), np.full(5, 3)))
    # The test writes the temperature field itself: big-endian int16 in 1/16 °C.
    assert struct.unpack_from(">h", frames, 22)[0] == round(25.5 * 16)
    frames[layout.length * 2 + 10] ^= 0x01
    decoder = BlockDecoder(layout)
    block = decoder.feed(bytes(frames))
    assert block.sequence.tolist() == [0, 1, 3, 4]
    np.testing.assert_allclose(block.gyro_dps, gyro[:4], atol=1e-6 * 180 / np.pi)
    np.testing.assert_allclose(block.accel_g, accel[:4], atol=1e-4)
    assert block.temperature_c.tolist() == [25.5] * 4
    assert decoder.rejected == 1


def test_builtin_layouts_load() -> None:
    kvh = load_layout("kvh1750")
    assert (kvh.length, kvh.header_bytes, kvh.sequence_bits) == (36, b"\xfe\x81\xff\x55", 7)
    assert (SIM.length, SIM.sequence_bits) == (40, 32)
    can_layout = load_can_layout("fogcal_sim_can")
    assert can_layout.record.length == can_layout.payload_bytes * len(can_layout.frame_ids)


@pytest.mark.parametrize(
    ("change", "where"),
    [
        (
            ("status, offset: 3", "status, offset: 2"),
            ":10: fields[1].offset: bytes 2..2 overlap fields[0] (sequence)",
        ),
        (
            ("  - {meaning: gyro_y, offset: 8, type: i32, scale: 1.0e-8}\n", ""),
            ":8: fields: a field with meaning gyro_y is required",
        ),
        (
            ("end: 24, offset: 24", "end: 30, offset: 24"),
            ":18: checksum.end: range 2..30 must lie within 0..28",
        ),
        (('header: "AA AA"', 'header: "AZ"'), ":5: header: must be hex bytes"),
        (("sequence_bits: 8", "sequence_bits: 9"), ":7: sequence_bits: 9 bits do not fit the u8"),
        (("type: i16, scale: 0.0625", "type: i16, scale: 0"), ":17: fields[8].scale: must not be 0"),
        (("gyro_units: rad_s", "gyro_units: rad_s\nbaud: 9600"), ":7: baud: unknown key"),
        (("meaning: status, offset: 3, type: u8", "meaning: status, offset: 3, type: f32"), "fields[1]"),
    ],
)
def test_bad_layouts_give_one_line_errors(tmp_path: Path, change: tuple[str, str], where: str) -> None:
    text = BEWIS_LIKE.replace("KIND", "sum")
    assert change[0] in text
    path = write_layout(tmp_path, text.replace(*change))
    with pytest.raises(ConfigError) as info:
        load_layout(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(path))
    assert where in message


@pytest.mark.parametrize(
    ("builtin", "change", "where"),
    [
        (
            "mostatech",
            ("accel_y, offset: 4, type: i24", "accel_y, offset: 3, type: i24"),
            ":26: fields[1].offset: bytes 3..5 overlap fields[0] (accel_x)",
        ),
        (
            "bewis_bw_imu720",
            ('end_bytes: "BB"', 'end_bytes: ""'),
            ":18: end_bytes: must have at least one byte",
        ),
        (
            "bewis_bw_imu720",
            ("end: 40, offset: 40", "end: 40, offset: 41"),
            ":40: checksum.offset: the checksum overlaps the end bytes",
        ),
        (
            "bewis_bw_imu720",
            ("channel: accel_z, offset: 38", "channel: accel_z, offset: 40"),
            ":39: fields[13].offset: bytes 40..41 overlap the end bytes",
        ),
        (
            "bewis_bw_imu720",
            ("sequence_modulus: 200", "sequence_modulus: 256"),
            ":22: sequence_modulus: counter values 1..256 do not fit the u8 sequence field (0..255)",
        ),
        ("bewis_bw_imu720", ("sequence_modulus: 200", "sequence_modulus: 1"), ":22: sequence_modulus:"),
        (
            "bewis_bw_imu720",
            ("sequence_first: 1", "sequence_first: 1\nsequence_bits: 8"),
            ":22: sequence_modulus: give exactly one of sequence_bits",
        ),
        ("bewis_bw_imu720", ('end_bytes: "BB"', 'end_byte: "BB"'), ":18: end_byte: unknown key"),
        (
            "bewis_bw_imu720",
            ("temperature_channel: gyro_x", "temperature_channel: gyro_w"),
            ":24: temperature_channel: must be the channel of a temperature field: one of gyro_x, gyro_y",
        ),
        (
            "bewis_bw_imu720",
            ("temperature_channel: gyro_x\n", ""),
            ":24: fields: with several temperature fields, temperature_channel must name the one",
        ),
        (
            "bewis_bw_imu720",
            ("valid: {mask: 0xFF, value: 0xFF}", "valid: {mask: 0x0F, value: 0xFF}"),
            ":21: valid.value: must have no bits outside mask 0xf",
        ),
        (
            "bewis_bw_imu720",
            ("status_ok: 0xFF", "status_ok: 0x7F"),
            ":20: status_ok: 0x7f is not valid by the layout's own rule",
        ),
    ],
)
def test_bad_vendor_layouts_give_one_line_errors(
    tmp_path: Path, builtin: str, change: tuple[str, str], where: str
) -> None:
    text = (PROFILE_DIR / f"{builtin}.yaml").read_text()
    assert change[0] in text
    path = write_layout(tmp_path, text.replace(*change))
    with pytest.raises(ConfigError) as info:
        load_layout(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(path))
    assert where in message


def test_a_bad_layout_given_to_a_dry_run_exits_2_before_anything_starts(tmp_path: Path) -> None:
    text = (
        (PROFILE_DIR / "mostatech.yaml").read_text().replace("offset: 4, type: i24", "offset: 3, type: i24")
    )
    path = write_layout(tmp_path, text)
    out = tmp_path / "campaign"
    done = run_fogcal("dry-run", "--procedure", "quick", "--imu-layout", path, "--out", out)
    assert done.returncode == 2
    assert (
        done.stderr.strip()
        .splitlines()[-1]
        .endswith(f"{path}:26: fields[1].offset: bytes 3..5 overlap fields[0] (accel_x)")
    )
    assert not out.exists()


def test_selecting_another_temperature_channel_reads_that_one() -> None:
    accel_z = BEWIS.model_copy(update={"temperature_channel": "accel_z"})
    frames = bytearray(
        encode_frames(
            BEWIS, np.arange(1), np.zeros((1, 3)), np.zeros((1, 3)), np.full(1, 30.0), np.full(1, 255)
        )
    )
    frames[38:40] = struct.pack("<h", -800)
    frames[40] = 0
    for b in frames[4:40]:
        frames[40] ^= b
    assert BlockDecoder(accel_z).feed(bytes(frames)).temperature_c.tolist() == [-50.0]
    assert BlockDecoder(BEWIS).feed(bytes(frames)).temperature_c.tolist() == [30.0]


def test_unknown_builtin_layout_names_the_built_in_ones() -> None:
    with pytest.raises(
        ConfigError, match="built in: bewis_bw_imu720, fogcal_sim, fogcal_sim_can, kvh1750, mostatech"
    ):
        load_layout("kvh9999")


def test_a_can_layout_is_not_a_serial_layout() -> None:
    with pytest.raises(ConfigError, match="transport"):
        load_layout("fogcal_sim_can")
