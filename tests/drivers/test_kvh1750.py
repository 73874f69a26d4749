"""KVH 1750 basic message, built here from the published layout with ``struct`` (not the encoder)."""

import asyncio
import os
import struct
import tty

import numpy as np
import pytest

from drivers.clock import RealClock
from drivers.frames import BlockDecoder, load_layout
from drivers.imu import ImuBlock, SequenceUnwrapper, SerialImu

KVH = load_layout("kvh1750")
HEADER = bytes.fromhex("FE81FF55")


def crc32_mpeg2_bitwise(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte << 24
        for _ in range(8):
            crc = ((crc << 1) ^ 0x04C11DB7) & 0xFFFFFFFF if crc & 0x80000000 else (crc << 1) & 0xFFFFFFFF
    return crc


def kvh_frame(
    gyro: tuple[float, float, float], accel: tuple[float, float, float], status: int, seq: int, temp_c: int
) -> bytes:
    body = HEADER + struct.pack(">3f3fBBh", *gyro, *accel, status, seq, temp_c)
    assert len(body) == 32
    return body + struct.pack(">I", crc32_mpeg2_bitwise(body))


def stream(n: int, seq0: int = 0) -> tuple[bytes, list[tuple[float, ...]]]:
    frames = []
    values: list[tuple[float, ...]] = []
    for i in range(n):
        gyro = (0.001 * i, -0.5 + i, 100.0 + 0.25 * i)
        accel = (0.01, -0.02, 0.999 + 1e-4 * i)
        frames.append(kvh_frame(gyro, accel, 0x77, (seq0 + i) % 128, 20 + i % 3))
        values.append(gyro + accel)
    return b"".join(frames), values


def test_reference_crc_has_the_published_check_value() -> None:
    assert crc32_mpeg2_bitwise(b"123456789") == 0x0376E6E7


def test_decodes_struct_built_frames() -> None:
    data, values = stream(200, seq0=100)
    decoder = BlockDecoder(KVH)
    block = decoder.feed(data)
    assert block.frames == 200 and decoder.rejected == 0 and decoder.resyncs == 0
    assert block.sequence.tolist() == [(100 + i) % 128 for i in range(200)]
    expected = np.array(values, np.float32).astype(np.float64)
    np.testing.assert_array_equal(block.gyro_dps, expected[:, :3])
    np.testing.assert_array_equal(block.accel_g, expected[:, 3:])
    assert block.temperature_c.tolist() == [20.0 + i % 3 for i in range(200)]
    assert set(block.status.tolist()) == {0x77}


@pytest.mark.parametrize("status", [0x76, 0x75, 0x73, 0x67, 0x57, 0x37, 0x00])
def test_a_sample_with_a_sensor_marked_not_valid_is_rejected(status: int) -> None:
    good = kvh_frame((0.0, 0.0, 1.0), (0.0, 0.0, 1.0), 0x77, 1, 20)
    bad = kvh_frame((0.0, 0.0, 1.0), (0.0, 0.0, 1.0), status, 2, 20)
    # Bit 3 and bit 7 are not validity bits.
    spare = kvh_frame((0.0, 0.0, 1.0), (0.0, 0.0, 1.0), 0xFF, 3, 20)
    decoder = BlockDecoder(KVH)
    assert decoder.feed(good + bad + spare).sequence.tolist() == [1, 3]
    assert (decoder.frames, decoder.rejected, decoder.invalid) == (2, 1, 1)


def test_encoder_matches_the_struct_frames() -> None:
    from drivers.frames import encode_frames

    data, values = stream(5)
    v = np.array(values)
    ours = encode_frames(
        KVH, np.arange(5), v[:, :3], v[:, 3:], np.array([20, 21, 22, 20, 21.0]), np.full(5, 0x77)
    )
    assert ours == data


@pytest.mark.parametrize("corrupt_at", [0, 3, 4, 15, 28, 29, 31, 32, 35])
def test_a_corrupted_byte_anywhere_loses_exactly_that_frame(corrupt_at: int) -> None:
    data, _ = stream(6)
    broken = bytearray(data)
    broken[2 * 36 + corrupt_at] ^= 0x40
    decoder = BlockDecoder(KVH)
    block = decoder.feed(bytes(broken))
    assert block.sequence.tolist() == [0, 1, 3, 4, 5]
    # A hit in the header hides the frame (skipped as garbage); elsewhere its checksum rejects it.
    assert decoder.rejected == (0 if corrupt_at < 4 else 1)
    assert decoder.resyncs == 1


def test_truncated_frames_and_garbage_between_frames_resynchronise() -> None:
    data, _ = stream(8)
    f = [data[i * 36 : (i + 1) * 36] for i in range(8)]
    wire = (
        f[0]
        + f[1][:20]
        + f[2]
        + b"\xfe\x81\xff"
        + f[3]
        + b"\x00" * 50
        + HEADER
        + f[4]
        + f[5][:35]
        + f[6]
        + f[7]
    )
    decoder = BlockDecoder(KVH)
    assert decoder.feed(wire).sequence.tolist() == [0, 2, 3, 4, 6, 7]
    # f1 and f5 truncated, plus the lone header before f4 (followed by a frame) — all bad checksums.
    assert decoder.rejected == 3
    assert decoder.resyncs == 4


def test_seven_bit_sequence_unwraps_and_counts_a_lost_frame() -> None:
    unwrapper = SequenceUnwrapper(128, 1000.0)
    raw = np.array([125, 126, 127, 0, 1, 3, 4])  # 2 lost
    unwrapped, keep, lost = unwrapper.unwrap(raw, None)
    assert unwrapped.tolist() == [125, 126, 127, 128, 129, 131, 132]
    assert keep.all() and lost == 1
    more, _, lost = unwrapper.unwrap(np.array([5, 6]), None)
    assert more.tolist() == [133, 134] and lost == 0


def test_a_long_drop_out_is_resolved_by_arrival_times() -> None:
    rate = 1000.0
    unwrapper = SequenceUnwrapper(128, rate)
    t0 = 1_000_000_000
    _first, _, _ = unwrapper.unwrap(np.arange(0, 10), t0)
    # 1000 frames (7.8 wraps) go missing; the next block's counters alone would suggest a gap of 6.
    next_seq = 9 + 1001
    block = np.arange(next_seq, next_seq + 5)
    arrival = t0 + (1001 + 4) * 1_000_000 + 30_000_000  # late by 30 ms of scheduling delay
    unwrapped, _, lost = unwrapper.unwrap(block % 128, arrival)
    assert unwrapped.tolist() == block.tolist()
    assert lost == 1000


def test_a_block_read_late_adds_no_wraps() -> None:
    unwrapper = SequenceUnwrapper(128, 1000.0)
    unwrapper.unwrap(np.arange(0, 5), 0)
    # 500 frames arrive together, read 500 ms after the previous block: their own steps explain it.
    block = np.arange(5, 505)
    unwrapped, _, lost = unwrapper.unwrap(block % 128, 500_000_000)
    assert unwrapped.tolist() == block.tolist() and lost == 0


def test_duplicates_are_dropped_and_counted() -> None:
    unwrapper = SequenceUnwrapper(1 << 32, 200.0)
    unwrapped, keep, lost = unwrapper.unwrap(np.array([7, 8, 8, 9]), None)
    assert unwrapped.tolist() == [7, 8, 9] and keep.tolist() == [True, True, False, True] and lost == 0


async def test_serial_imu_reads_kvh_frames_from_a_pty_in_real_time() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    data, values = stream(300)
    imu = SerialImu(os.ttyname(slave), 921600, "kvh1750", 1000.0, RealClock())
    blocks: list[ImuBlock] = []
    raw: list[bytes] = []
    imu.add_listener(blocks.append)
    imu.add_raw_listener(raw.append)
    await imu.start()
    try:
        wire = data[: 27 * 36] + b"\x55" * 7 + data[27 * 36 :]
        for i in range(0, len(wire), 512):
            os.write(master, wire[i : i + 512])
            await asyncio.sleep(0.001)
        await asyncio.wait_for(imu.wait_for_bytes(len(wire)), 5)
    finally:
        await imu.stop()
        os.close(master)
        os.close(slave)
    seq = np.concatenate([b.seq for b in blocks])
    assert seq.tolist() == list(range(300))
    # Frames are written faster than 1 kHz here, so the fitted anchor moves between blocks; within a
    # block samples are one period apart, and times only ever increase.
    assert all(np.all(np.diff(b.t_ns) == 1_000_000) for b in blocks)
    assert np.all(np.diff(np.concatenate([b.t_ns for b in blocks])) > 0)
    gyro = np.concatenate([b.gyro_dps for b in blocks])
    np.testing.assert_array_equal(gyro, np.array(values, np.float32)[:, :3])
    assert b"".join(raw) == wire
    assert imu.counters.frames == 300 and imu.counters.lost == 0 and imu.counters.bytes == len(wire)
    assert imu.counters.resyncs == 1 and imu.counters.rejected == 0


def test_its_whole_degree_temperature_is_too_coarse_for_a_soak_slope() -> None:
    # The KVH reports whole degrees: the reader says so, and the engine's soak then relies on the air
    # and the floor (orchestrator.soak.slope_is_resolvable).
    imu = SerialImu("/dev/null", 921600, KVH, 1000.0, RealClock())
    assert imu.temperature_resolution_c == 1.0
    assert load_layout("fogcal_sim").resolution("temperature") == 0.01
