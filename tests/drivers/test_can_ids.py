"""The station's CAN ``arbitration_ids`` are the ids the driver listens on: on a python-can virtual bus
shared with two other IMUs (the layout's own ids, and the station's ids in the other id format), the
reader hands on exactly the samples sent on its ids."""

from __future__ import annotations

import asyncio

import numpy as np

from drivers.clock import NS_PER_S, VirtualClock
from drivers.frames import load_can_layout
from drivers.imu import CanImu, ImuBlock
from simulators.imu_server import CanImuServer
from simulators.truth import default_truth
from simulators.world import World

START_NS = 1_767_225_600 * NS_PER_S
STATION_IDS = (0x1A0, 0x1A1, 0x1A2, 0x1A3)


async def test_frames_on_other_ids_or_the_other_id_format_are_ignored() -> None:
    layout = load_can_layout("fogcal_sim_can")
    channel = "can-ids-test"
    ours = World(default_truth(), 1, START_NS)
    servers = [
        CanImuServer(ours, channel, layout.model_copy(update={"frame_ids": STATION_IDS})),
        CanImuServer(World(default_truth(), 2, START_NS), channel, layout),
        CanImuServer(
            World(default_truth(), 3, START_NS),
            channel,
            layout.model_copy(update={"frame_ids": STATION_IDS, "extended_id": True}),
        ),
    ]
    clock = VirtualClock(START_NS)
    reader = CanImu(
        {"interface": "virtual", "channel": channel},
        layout,
        ours.rate_hz,
        clock,
        frame_ids=list(STATION_IDS),
        extended_id=False,
    )
    blocks: list[ImuBlock] = []
    reader.add_listener(blocks.append)
    reader.set_anchor(START_NS, 0)
    await reader.start()
    try:
        until_ns = START_NS + NS_PER_S // 4
        sent = [await server.produce_until(until_ns) for server in servers]
        # The reader counts the data bytes of every frame it saw, its own or not.
        await asyncio.wait_for(reader.wait_for_bytes(sum(sent)), 10)
    finally:
        await reader.stop()
        for server in servers:
            server.close()
    n = ours.sample_count_until(until_ns)
    seq = np.concatenate([b.seq for b in blocks])
    assert seq.tolist() == list(range(n))
    expected = ours.imu_samples(0, n).gyro_dps.astype(np.float32)
    np.testing.assert_array_equal(np.concatenate([b.gyro_dps for b in blocks]), expected)
    assert (reader.counters.frames, reader.counters.rejected, reader.counters.lost) == (n, 0, 0)
