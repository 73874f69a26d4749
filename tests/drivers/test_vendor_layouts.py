"""The built-in MostaTech and Bewis BW-IMU720 layouts against frames built here with ``struct`` from
their published descriptions (../shared/reference/hardware-protocols.md §3.2), not by our encoder."""

from __future__ import annotations

import struct
from functools import reduce

import numpy as np
import pytest

from drivers.frames import BlockDecoder, encode_frames, load_layout
from drivers.imu import SequenceUnwrapper

MOSTATECH = load_layout("mostatech")
BEWIS = load_layout("bewis_bw_imu720")


def crc8_bitwise(data: bytes, init: int, poly: int = 0x07) -> int:
    """CRC-8, MSB first, no reflection, xorout 0: one bit at a time."""
    crc = init
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def int24_le(value: int) -> bytes:
    """24-bit two's complement, little-endian: the low three bytes of a little-endian int32."""
    return struct.pack("<i", value)[:3]


def mostatech_frame(accel: list[int], gyro: list[int], counter: int, temp_raw: int, init: int = 0) -> bytes:
    """0xDD | ax ay az wx wy wz (24-bit LE) | counter u8 | temperature u16 LE | CRC-8 over bytes 1..21."""
    body = b"".join(int24_le(v) for v in (*accel, *gyro)) + struct.pack("<BH", counter, temp_raw)
    return b"\xdd" + body + bytes([crc8_bitwise(body, init)])


def bewis_frame(
    count: int,
    gyro: list[int],
    accel: list[float],
    temps_raw: list[int],
    self_check: int = 255,
    end: int = 0xBB,
) -> bytes:
    """AA AA | count | self-check | gyro int32 LE ×3 | accel float32 LE ×3 | 6 × int16 LE | XOR(4..39) |
    BB."""
    payload = struct.pack("<3i3f6h", *gyro, *accel, *temps_raw)
    head = struct.pack("<2sBB", b"\xaa\xaa", count, self_check)
    checksum = reduce(lambda a, b: a ^ b, payload, 0)
    return head + payload + struct.pack("<BB", checksum, end)


def test_the_crc8_check_values_the_mostatech_note_disagrees_on() -> None:
    assert crc8_bitwise(b"123456789", 0x00) == 0xF4  # what the stated init 0 gives
    assert crc8_bitwise(b"123456789", 0x52) == 0x99  # what the stated check value needs
    # 0x99 is the catalogued check of CRC-8/MIFARE-MAD: where the note's value most likely came from.
    assert crc8_bitwise(b"123456789", 0xC7, poly=0x1D) == 0x99
    assert (MOSTATECH.checksum.poly, MOSTATECH.checksum.init) == (0x07, 0x00)


def test_mostatech_frames_decode_to_their_24_bit_values() -> None:
    rows = [
        ([0, -1, 8_388_607], [-8_388_608, 166_667, -83_333], 0, 29_315),
        ([833_333, -833_333, 12], [1, -1, 0], 255, 23_315),
    ]
    frames = [mostatech_frame(*row) for row in rows]
    assert all(len(f) == 23 for f in frames)
    decoder = BlockDecoder(MOSTATECH)
    block = decoder.feed(b"".join(frames))
    assert (decoder.frames, decoder.rejected) == (2, 0)
    assert block.sequence.tolist() == [0, 255]
    gyro_scale = MOSTATECH.resolution("gyro_x")
    accel_scale = MOSTATECH.resolution("accel_x")
    for k, (accel, gyro, _, temp_raw) in enumerate(rows):
        np.testing.assert_allclose(block.gyro_dps[k], np.array(gyro) * gyro_scale, rtol=1e-15)
        np.testing.assert_allclose(block.accel_g[k], np.array(accel) * accel_scale, rtol=1e-15)
        assert block.temperature_c[k] == pytest.approx(temp_raw * 0.01 - 273.15, abs=1e-9)


def test_mostatech_crc_init_is_a_layout_parameter() -> None:
    frame = mostatech_frame([1, 2, 3], [4, 5, 6], 7, 30_000, init=0x52)
    decoder = BlockDecoder(MOSTATECH)
    assert decoder.feed(frame).frames == 0 and decoder.rejected == 1
    init_52 = MOSTATECH.model_copy(update={"checksum": MOSTATECH.checksum.model_copy(update={"init": 0x52})})
    assert BlockDecoder(init_52).feed(frame).sequence.tolist() == [7]


def test_our_mostatech_encoder_writes_the_same_bytes() -> None:
    accel_raw, gyro_raw = [100, -200, 833_333], [-5, 166_667, 0]
    ours = encode_frames(
        MOSTATECH,
        np.array([300]),
        np.array([gyro_raw]) * MOSTATECH.resolution("gyro_x"),
        np.array([accel_raw]) * MOSTATECH.resolution("accel_x"),
        np.array([25.0]),
        np.zeros(1),
    )
    assert ours == mostatech_frame(accel_raw, gyro_raw, 300 % 256, round((25.0 + 273.15) / 0.01))


def test_bewis_frames_decode_with_the_gyro_x_temperature() -> None:
    temps = [400, 401, 402, 403, 404, 405]  # 25.0 … 25.3125 °C
    frames = [
        bewis_frame(1, [1_000_000, -2_500_000, 7], [0.01, -0.02, 0.999], temps),
        bewis_frame(2, [0, 1, -1], [0.0, 0.0, -1.0], [-160, 0, 0, 0, 0, 0]),
        bewis_frame(200, [5, 6, 7], [0.5, 0.25, 0.125], temps),
    ]
    assert all(len(f) == 42 for f in frames)
    decoder = BlockDecoder(BEWIS)
    block = decoder.feed(b"".join(frames))
    assert (decoder.frames, decoder.rejected, decoder.invalid) == (3, 0, 0)
    assert block.sequence.tolist() == [0, 1, 199]  # counts 1..200, from 0
    np.testing.assert_allclose(block.gyro_dps[0], [1.0, -2.5, 7e-6], rtol=1e-12)
    np.testing.assert_array_equal(block.accel_g[0], np.array([0.01, -0.02, 0.999], np.float32))
    assert block.temperature_c.tolist() == [25.0, -10.0, 25.0]
    assert block.status.tolist() == [255, 255, 255]


def test_bewis_self_check_count_and_end_byte_reject_a_frame() -> None:
    temps = [400] * 6
    good = bewis_frame(5, [1, 2, 3], [0.0, 0.0, 1.0], temps)
    stream = b"".join(
        [
            good,
            bewis_frame(6, [1, 2, 3], [0.0, 0.0, 1.0], temps, self_check=0xFE),  # a failed self-check
            bewis_frame(0, [1, 2, 3], [0.0, 0.0, 1.0], temps),  # counts start at 1
            bewis_frame(201, [1, 2, 3], [0.0, 0.0, 1.0], temps),  # and end at 200
            bewis_frame(9, [1, 2, 3], [0.0, 0.0, 1.0], temps, end=0xBC),  # no end byte
            bewis_frame(10, [1, 2, 3], [0.0, 0.0, 1.0], temps),
        ]
    )
    decoder = BlockDecoder(BEWIS)
    block = decoder.feed(stream)
    assert block.sequence.tolist() == [4, 9]
    # Invalid samples are rejected as a bad checksum is, and counted apart too.
    assert (decoder.frames, decoder.rejected, decoder.invalid) == (2, 4, 1)


def test_our_bewis_encoder_writes_the_same_bytes() -> None:
    ours = encode_frames(
        BEWIS,
        np.array([199, 200]),
        np.array([[1.0, -2.5, 0.000007]] * 2),
        np.array([[0.5, 0.25, 0.125]] * 2),
        np.array([25.0, 25.0]),
        np.full(2, 255),
    )
    expected = [
        bewis_frame(count, [1_000_000, -2_500_000, 7], [0.5, 0.25, 0.125], [400] * 6) for count in (200, 1)
    ]
    assert ours == b"".join(expected)


def test_a_count_of_1_to_200_unwraps_and_counts_gaps() -> None:
    unwrapper = SequenceUnwrapper(BEWIS.counter_modulus, 200.0)
    counts = np.array([198, 199, 200, 1, 2, 5])
    block = BlockDecoder(BEWIS).feed(
        b"".join(bewis_frame(int(c), [0, 0, 0], [0.0, 0.0, 1.0], [400] * 6) for c in counts)
    )
    unwrapped, keep, lost = unwrapper.unwrap(block.sequence, None)
    assert unwrapped.tolist() == [197, 198, 199, 200, 201, 204]
    assert keep.all() and lost == 2
