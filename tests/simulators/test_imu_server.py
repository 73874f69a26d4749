import asyncio
import itertools
import os

import can
import numpy as np
import pytest

from drivers.clock import NS_PER_S, RealClock
from drivers.frames import BlockDecoder, load_layout
from simulators.imu_server import (
    CanImuServer,
    Dropout,
    GarbageBurst,
    ImuFaults,
    ImuServerCounters,
    SequenceJump,
    SerialImuServer,
)
from simulators.truth import default_truth
from simulators.world import World

START_NS = 1_767_225_600 * NS_PER_S
FAULTS = ImuFaults(
    seed=9,
    bit_error_rate=5e-4,
    garbage_bursts=(GarbageBurst(START_NS + 700_000_000, 33),),
    dropouts=(Dropout(START_NS + 1_200_000_000, START_NS + 1_400_000_000),),
    sequence_jumps=(SequenceJump(START_NS + 1_700_000_000, 5),),
)
_channels = itertools.count()


def world() -> World:
    return World(default_truth(), 4, START_NS)


async def read_pty(server: SerialImuServer, steps_ns: list[int]) -> bytes:
    """Drive ``produce_until`` through ``steps_ns`` while reading the pty raw (no driver)."""
    fd = os.open(server.slave_path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
    received = bytearray()

    def on_readable() -> None:
        try:
            while chunk := os.read(fd, 1 << 16):
                received.extend(chunk)
        except BlockingIOError:
            pass

    loop = asyncio.get_running_loop()
    loop.add_reader(fd, on_readable)
    try:
        for t_ns in steps_ns:
            total = await server.produce_until(t_ns)
            while len(received) < total:
                await asyncio.sleep(0)
    finally:
        loop.remove_reader(fd)
        os.close(fd)
    return bytes(received)


async def test_serial_bytes_do_not_depend_on_how_production_is_chunked() -> None:
    end = START_NS + 2 * NS_PER_S
    async with SerialImuServer(world(), faults=FAULTS) as one:
        whole = await read_pty(one, [end])
    steps = sorted({*np.random.default_rng(1).integers(START_NS - NS_PER_S, end, 40).tolist(), end})
    async with SerialImuServer(world(), faults=FAULTS) as many:
        chunked = await read_pty(many, steps)
    assert whole == chunked
    assert one.counters == many.counters
    assert one.counters.dropped_samples == 40 and one.counters.bit_error_offsets


async def test_serial_frames_follow_the_world_and_the_faults() -> None:
    async with SerialImuServer(
        world(), faults=ImuFaults(sequence_jumps=FAULTS.sequence_jumps, dropouts=FAULTS.dropouts)
    ) as server:
        data = await read_pty(server, [START_NS + 2 * NS_PER_S])
    block = BlockDecoder(load_layout("fogcal_sim")).feed(data)
    expected = np.concatenate([np.arange(0, 240), np.arange(280, 340), np.arange(340, 401) + 5])
    assert block.sequence.tolist() == expected.tolist()
    truth = world().imu_samples(0, 401)
    index = np.concatenate([np.arange(0, 240), np.arange(280, 401)])
    np.testing.assert_array_equal(block.gyro_dps, truth.gyro_dps[index].astype(np.float32))
    assert len(data) == server.counters.bytes_sent == 40 * index.size


async def test_kvh_layout_server_wraps_its_seven_bit_counter() -> None:
    async with SerialImuServer(world(), "kvh1750") as server:
        data = await read_pty(server, [START_NS + NS_PER_S])
    block = BlockDecoder(load_layout("kvh1750")).feed(data)
    assert block.sequence.tolist() == [n % 128 for n in range(201)]


async def test_real_time_mode_emits_as_time_passes_and_discards_what_nobody_reads() -> None:
    async with SerialImuServer(world()) as server:
        task = asyncio.create_task(server.run_realtime(RealClock(), speed=2000.0))
        while server.counters.bytes_discarded == 0:
            await asyncio.sleep(0.01)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    c = server.counters
    assert c.samples * 40 == c.bytes_sent + c.bytes_discarded
    assert c.bytes_sent > 0


def test_serial_only_faults_are_refused_on_can() -> None:
    with pytest.raises(ValueError, match="serial faults"):
        CanImuServer(world(), f"imu-server-{next(_channels)}", faults=ImuFaults(bit_error_rate=1e-4))


def test_fault_values_are_checked() -> None:
    with pytest.raises(ValueError, match="bit_error_rate"):
        ImuFaults(bit_error_rate=1.5)
    with pytest.raises(ValueError, match="end after it starts"):
        ImuFaults(dropouts=(Dropout(5, 5),))


async def capture_can(
    steps_ns: list[int], faults: ImuFaults
) -> tuple[list[tuple[int, bytes]], ImuServerCounters]:
    channel = f"imu-server-{next(_channels)}"
    receiver = can.Bus(interface="virtual", channel=channel)
    try:
        async with CanImuServer(world(), channel, faults=faults) as server:
            for t_ns in steps_ns:
                await server.produce_until(t_ns)
        frames = []
        while (message := receiver.recv(timeout=0)) is not None:
            frames.append((message.arbitration_id, bytes(message.data)))
    finally:
        receiver.shutdown()
    return frames, server.counters


async def test_can_frames_do_not_depend_on_how_production_is_chunked() -> None:
    faults = ImuFaults(
        seed=2, frame_drop_rate=0.02, dropouts=FAULTS.dropouts, sequence_jumps=FAULTS.sequence_jumps
    )
    end = START_NS + 2 * NS_PER_S
    whole, counters = await capture_can([end], faults)
    chunked, chunked_counters = await capture_can([*range(START_NS, end + 1, 37_000_000), end], faults)
    assert whole == chunked and counters == chunked_counters
    assert [i for i, _ in whole[:4]] == [0x180, 0x181, 0x182, 0x183]
    assert len(whole) == counters.can_frames
    assert counters.can_frames_dropped > 0
