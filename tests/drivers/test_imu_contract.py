"""One contract for every ImuSource: SerialImu over a real pty (with the simulated IMU's own layout and
with the built-in vendor layouts) and CanImu over the python-can virtual bus, each against its
simulated server, on both clocks: driven like a dry-run (virtual clock, byte barrier, the barrier's read
policy) and like a lab (real clock, the server sending as time passes, the lab's read policy). Sample
times use the exact anchor on both, so every sample's time can be checked."""

import asyncio
import contextlib
import itertools
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass

import numpy as np
import pytest

from drivers.clock import NS_PER_S, Clock, RealClock, VirtualClock
from drivers.frames import RecordLayout, load_can_layout, load_layout
from drivers.imu import LAB_READ_POLICY, CanImu, ImuBlock, ImuSource, SampleTimebase, SerialImu
from simulators.imu_server import (
    CanImuServer,
    Dropout,
    GarbageBurst,
    ImuFaults,
    SequenceJump,
    SerialImuServer,
)
from simulators.link import BARRIER_READ_POLICY, attach_barrier
from simulators.truth import default_truth
from simulators.world import World

START_NS = 1_767_225_600 * NS_PER_S
SEED = 11
# On the real clock the server sends what the world has produced this often, like a device's bursts.
REAL_TICK_S = 0.01
_channels = itertools.count()


# (transport, layout): the simulated IMU's own serial and CAN layouts, and vendor layouts on a pty.
KINDS = {
    "serial": ("serial", "fogcal_sim"),
    "can": ("can", "fogcal_sim_can"),
    "mostatech": ("serial", "mostatech"),
    "bewis_bw_imu720": ("serial", "bewis_bw_imu720"),
}


@dataclass
class Rig:
    kind: str
    layout: RecordLayout
    clock: Clock
    world: World
    server: SerialImuServer | CanImuServer
    source: ImuSource
    blocks: list[ImuBlock]
    raw: list[bytes]
    sender: asyncio.Task[None] | None = None
    until_ns: int = START_NS

    async def run(self, seconds: float) -> None:
        """Let ``seconds`` of world time pass; return once every sample up to then has been handed on."""
        self.until_ns += round(seconds * NS_PER_S)
        await self.clock.sleep_until(self.until_ns)
        if not isinstance(self.clock, VirtualClock):
            # The last burst, up to the end exactly (on the virtual clock the barrier sends it).
            await self.source.wait_for_bytes(await self.server.produce_until(self.until_ns))

    async def send_as_time_passes(self) -> None:
        while True:
            await self.server.produce_until(min(self.clock.now_ns(), self.until_ns))
            await self.clock.sleep(REAL_TICK_S)

    async def close(self) -> None:
        if self.sender is not None:
            self.sender.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self.sender
        await self.source.stop()
        self.server.close()

    def joined(self, name: str) -> np.ndarray:
        return np.concatenate([getattr(b, name) for b in self.blocks])


async def make_rig(kind: str, clock_kind: str, faults: ImuFaults | None = None) -> Rig:
    transport, layout_name = KINDS[kind]
    world = World(default_truth(), SEED, START_NS)
    virtual = clock_kind == "virtual"
    clock: Clock = VirtualClock(START_NS) if virtual else RealClock(START_NS - time.time_ns())
    policy = BARRIER_READ_POLICY if virtual else LAB_READ_POLICY
    source: ImuSource
    server: SerialImuServer | CanImuServer
    layout: RecordLayout
    if transport == "serial":
        layout = load_layout(layout_name)
        server = SerialImuServer(world, layout, faults=faults)
        source = SerialImu(server.slave_path, 921600, layout, world.rate_hz, clock, read_policy=policy)
    else:
        layout = load_can_layout(layout_name).record
        channel = f"imu-contract-{next(_channels)}"
        server = CanImuServer(world, channel, faults=faults)
        source = CanImu(
            {"interface": "virtual", "channel": channel},
            "fogcal_sim_can",
            world.rate_hz,
            clock,
            read_policy=policy,
        )
    source.set_anchor(START_NS, 0)
    rig = Rig(kind, layout, clock, world, server, source, [], [])
    source.add_listener(rig.blocks.append)
    source.add_raw_listener(rig.raw.append)
    await source.start()
    if isinstance(clock, VirtualClock):
        attach_barrier(clock, server, source)
    else:
        rig.sender = asyncio.get_running_loop().create_task(rig.send_as_time_passes())
    return rig


@pytest.fixture(params=list(KINDS))
def kind(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture(params=["virtual", "real"])
def clock_kind(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture
async def rig(kind: str, clock_kind: str) -> AsyncIterator[Rig]:
    made = await make_rig(kind, clock_kind)
    yield made
    await made.close()


def truth(n: int) -> object:
    return World(default_truth(), SEED, START_NS).imu_samples(0, n)


def assert_values_match(rig: Rig, seq: np.ndarray) -> None:
    """Each sample is the truth as its layout carries it: to within half a count of an integer field
    (float32 rounding of a float one), and bit for bit what the layout's own codec makes of it."""
    expected = truth(int(seq.max()) + 1)
    layout = rig.layout
    np.testing.assert_array_equal(rig.joined("t_ns"), expected.t_ns[seq])  # type: ignore[attr-defined]
    carried = layout.decode_records(
        layout.encode_records(
            expected.gyro_dps[seq],  # type: ignore[attr-defined]
            expected.accel_g[seq],  # type: ignore[attr-defined]
            expected.temperature_c[seq],  # type: ignore[attr-defined]
            np.full(seq.size, layout.status_ok),
            np.zeros(seq.size, np.int64),
            rig.world.rate_hz,
        ),
        rig.world.rate_hz,
    )
    for name, meaning in (("gyro_dps", "gyro_x"), ("accel_g", "accel_x"), ("temperature_c", "temperature")):
        got = rig.joined(name)
        np.testing.assert_array_equal(got, carried[name])
        true = getattr(expected, name)[seq]
        # float32 rounding, or half a count (in °/s for a gyro in rad/s)
        step = layout.resolution(meaning) * (
            180 / np.pi if name == "gyro_dps" and layout.gyro_units == "rad_s" else 1
        )
        assert np.all(np.abs(got - true) <= step / 2 + np.abs(true) * 2.0**-24 + 1e-9)
    assert set(rig.joined("status").tolist()) == {layout.status_ok}


async def test_every_sample_arrives_in_order_with_its_values_and_time(rig: Rig) -> None:
    await rig.run(3.0)
    seq = rig.joined("seq")
    n = rig.world.sample_count_until(START_NS + 3 * NS_PER_S)
    assert seq.tolist() == list(range(n))
    assert_values_match(rig, seq)
    c = rig.source.counters
    assert (c.frames, c.rejected, c.lost, c.resyncs) == (n, 0, 0, 0)
    assert c.bytes == rig.source.bytes_received == rig.server.counters.bytes_sent


async def test_raw_bytes_reach_the_raw_listeners(rig: Rig) -> None:
    await rig.run(0.5)
    raw = b"".join(rig.raw)
    frames = rig.source.counters.frames
    if isinstance(rig.server, SerialImuServer):
        layout = rig.server.layout
        assert len(raw) == rig.server.counters.bytes_sent == frames * layout.length
        assert raw.startswith(layout.header_bytes)
        assert raw[layout.length - len(layout.trailer_bytes) : layout.length] == layout.trailer_bytes
    else:
        assert len(raw) == frames * 4 * (4 + 1 + 8)
        assert raw[:5] == bytes.fromhex("0000018008")


async def test_the_barrier_fails_once_the_source_stops(rig: Rig) -> None:
    await rig.run(0.1)
    await rig.source.stop()
    with pytest.raises(ConnectionError):
        await rig.source.wait_for_bytes(rig.source.bytes_received + 1)


@pytest.mark.parametrize(
    "faults",
    [
        ImuFaults(dropouts=(Dropout(START_NS + NS_PER_S, START_NS + NS_PER_S + 300_000_000),)),
        ImuFaults(sequence_jumps=(SequenceJump(START_NS + NS_PER_S, 17),)),
    ],
    ids=["dropout", "sequence-jump"],
)
async def test_counters_under_drop_outs_and_counter_jumps(
    kind: str, clock_kind: str, faults: ImuFaults
) -> None:
    rig = await make_rig(kind, clock_kind, faults)
    try:
        await rig.run(2.0)
    finally:
        await rig.close()
    total = rig.world.sample_count_until(START_NS + 2 * NS_PER_S)
    c = rig.source.counters
    seq = rig.joined("seq")
    if faults.dropouts:
        assert rig.server.counters.dropped_samples == 60
        assert (c.frames, c.lost, c.rejected) == (total - 60, 60, 0)
        sent = np.concatenate([np.arange(200), np.arange(260, total)])
        assert seq.tolist() == sent.tolist()
        assert_values_match(rig, seq)
    else:
        # The reader cannot tell a counter jump from lost frames: it counts them lost and its times
        # after the jump are late by the jump.
        assert (c.frames, c.lost, c.rejected) == (total, 17, 0)
        assert seq[-1] == total - 1 + 17


async def test_serial_counters_under_bit_errors_and_garbage(clock_kind: str) -> None:
    bursts = {100: 97, 301: 13}  # first sample at or after the burst time: garbage bytes before it
    faults = ImuFaults(
        seed=5,
        bit_error_rate=1e-3,
        garbage_bursts=(GarbageBurst(START_NS + 500_000_000, 97), GarbageBurst(START_NS + 1_500_000_001, 13)),
    )
    rig = await make_rig("serial", clock_kind, faults)
    try:
        await rig.run(3.0)
    finally:
        await rig.close()
    total = rig.world.sample_count_until(START_NS + 3 * NS_PER_S)
    server = rig.server.counters
    assert server.garbage_bytes == 110 and len(server.bit_error_offsets) > 10

    # The stream as items in order — ("garbage", first offset, size) or ("frame", k, offset) — and
    # which bytes of which frame the server flipped.
    items: list[tuple[str, int, int]] = []
    offset = 0
    for k in range(total):
        if k in bursts:
            items.append(("garbage", offset, bursts[k]))
            offset += bursts[k]
        items.append(("frame", k, offset))
        offset += 40
    hits: dict[int, list[int]] = {}
    for flipped in server.bit_error_offsets:
        for what, k, at in items:
            if what == "frame" and at <= flipped < at + 40:
                hits.setdefault(k, []).append(flipped - at)
    skipped = [what == "garbage" or k in hits for what, k, _ in items]
    runs = sum(1 for i, s in enumerate(skipped) if s and (i == 0 or not skipped[i - 1]))

    c = rig.source.counters
    assert (c.frames, c.lost) == (total - len(hits), len(hits))
    # A flip in a header hides the frame (skipped bytes); anywhere else the checksum rejects it.
    assert c.rejected == sum(1 for where in hits.values() if min(where) >= 4)
    assert c.resyncs == runs
    seq = rig.joined("seq")
    assert sorted(set(range(total)) - set(seq.tolist())) == sorted(hits)
    assert_values_match(rig, seq)


async def test_can_incomplete_samples_are_rejected_and_counted(clock_kind: str) -> None:
    rig = await make_rig("can", clock_kind, ImuFaults(seed=3, frame_drop_rate=0.01))
    try:
        await rig.run(3.0)
    finally:
        await rig.close()
    total = rig.world.sample_count_until(START_NS + 3 * NS_PER_S)
    dropped_frames = rig.server.counters.can_frames_dropped
    assert dropped_frames > 5
    c = rig.source.counters
    seq = rig.joined("seq")
    incomplete = total - seq.size
    assert 0 < incomplete <= dropped_frames
    assert (c.frames, c.lost) == (total - incomplete, incomplete)
    # A sample that lost its every frame is lost without trace; any other incomplete one is rejected.
    assert c.rejected == incomplete
    assert_values_match(rig, seq)


def test_fitted_anchor_ignores_late_arrivals() -> None:
    base = SampleTimebase(200.0)
    period = 5_000_000
    t0 = 10 * NS_PER_S
    latencies = [3_000_000, 40_000_000, 1_000_000, 25_000_000, 2_000_000]
    times = []
    for k, latency in enumerate(latencies):
        seq = np.arange(k * 20, (k + 1) * 20)
        times.append(base.times(seq, t0 + int(seq[-1]) * period + latency))
    # After the 1 ms arrival the anchor sits 1 ms after the true time, and stays there.
    assert times[2][0] == t0 + 40 * period + 1_000_000
    assert times[4][0] == t0 + 80 * period + 1_000_000
    assert all(np.all(np.diff(t) == period) for t in times)


def test_exact_anchor_recovers_from_a_counter_jump_at_the_writers_bound() -> None:
    base = SampleTimebase(200.0)
    period = 5_000_000
    t0 = 10 * NS_PER_S
    base.set_anchor(t0, 0)
    # Block 1: samples 0..99, every one sent up to t0 + 99 periods.
    first = base.times(np.arange(100), 0, newest_ns=t0 + 99 * period + 1)
    assert first[-1] == t0 + 99 * period
    # Block 2: 100 more samples; frame 130 was lost on the line (its time passed), and at the 161st the
    # counter jumped by 3 (no time passed). True times: the writer's bound is the last sample's.
    counters = np.concatenate((np.arange(100, 130), np.arange(131, 161), np.arange(164, 205)))
    true_times = t0 + np.concatenate((np.arange(100, 130), np.arange(131, 161), np.arange(161, 202))) * period
    got = base.times(counters, 0, newest_ns=int(true_times[-1]))
    assert np.array_equal(got, true_times)
    assert base.counter_jumps == 1
    # Later blocks follow the moved anchor without a bound.
    assert base.times(np.array([205]), 0)[0] == t0 + 202 * period
    # Without the bound the jump goes unnoticed (what a dry-run did before): later samples are late.
    blind = SampleTimebase(200.0)
    blind.set_anchor(t0, 0)
    assert blind.times(np.array([164]), 0)[0] == t0 + 164 * period


def test_a_jump_is_told_from_lost_frames_by_the_bytes_between() -> None:
    base = SampleTimebase(200.0)
    period = 5_000_000
    t0 = 10 * NS_PER_S
    base.set_anchor(t0, 0)
    # Samples 0..99; 20 frames lost to garbage after sample 49 (their bytes came, their time passed);
    # the counter jumps by 3 after sample 79 (no bytes, no time); the last 2 frames are lost too, so the
    # writer's bound shows only 1 period of overrun.
    true_index = np.concatenate((np.arange(0, 50), np.arange(70, 80), np.arange(80, 98)))
    counters = np.concatenate((np.arange(0, 50), np.arange(70, 80), np.arange(83, 101)))
    silent = np.ones(counters.size, bool)
    silent[50] = False  # garbage bytes before the first sample after the loss
    got = base.times(counters, 0, newest_ns=t0 + 99 * period, silent_gap=silent)
    assert np.array_equal(got, t0 + true_index * period)
