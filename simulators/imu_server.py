"""The simulated IMU: the world's samples as frames on a pty (serial) or a python-can virtual bus.

The servers encode blocks of samples with numpy (``drivers.frames.encode_frames``, the same layout
files the drivers read). ``produce_until(t_ns)`` sends every sample with time ≤ ``t_ns`` not yet sent
and returns the total sent so far (bytes), which the dry-run hands to the reader's ``wait_for_bytes``
barrier. Output depends only on the world, the layout and the faults, never on how ``produce_until``
is chunked: faults are keyed to sample times and to positions in the byte (or CAN frame) stream, and
their random draws are taken in stream order.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import tty
from dataclasses import dataclass, field

import can
import numpy as np
from numpy.typing import NDArray

from drivers.clock import Clock
from drivers.frames import (
    SIMULATED_LAYOUT,
    CanLayout,
    FrameLayout,
    encode_frames,
    load_can_layout,
    load_layout,
)
from simulators.world import ImuTruthSamples, World


@dataclass(frozen=True)
class GarbageBurst:
    """``n_bytes`` random bytes written just before the first sample at or after ``t_ns`` (serial)."""

    t_ns: int
    n_bytes: int


@dataclass(frozen=True)
class Dropout:
    """Samples with ``start_ns <= t < end_ns`` are not sent (the device's counter keeps counting)."""

    start_ns: int
    end_ns: int


@dataclass(frozen=True)
class SequenceJump:
    """From the first sample at or after ``t_ns`` on, the device's counter reads ``jump`` higher."""

    t_ns: int
    jump: int


@dataclass(frozen=True)
class ImuFaults:
    """Faults of the simulated IMU, reproducible from ``seed``.

    ``bit_error_rate`` (per byte, serial) flips one random bit of a byte; ``frame_drop_rate`` (per CAN
    frame) loses a CAN frame, so its sample arrives incomplete.
    """

    seed: int = 0
    bit_error_rate: float = 0.0
    garbage_bursts: tuple[GarbageBurst, ...] = ()
    dropouts: tuple[Dropout, ...] = ()
    sequence_jumps: tuple[SequenceJump, ...] = ()
    frame_drop_rate: float = 0.0

    def __post_init__(self) -> None:
        for name in ("bit_error_rate", "frame_drop_rate"):
            rate = getattr(self, name)
            if not 0.0 <= rate < 1.0:
                raise ValueError(f"{name} must be in [0, 1) (got {rate})")
        for burst in self.garbage_bursts:
            if burst.n_bytes <= 0:
                raise ValueError(f"garbage burst must have n_bytes > 0 (got {burst.n_bytes})")
        for dropout in self.dropouts:
            if dropout.end_ns <= dropout.start_ns:
                raise ValueError(f"dropout must end after it starts (got {dropout})")


@dataclass
class ImuServerCounters:
    """What the server sent and what its faults did (tests compare the reader's counters with these)."""

    samples: int = 0  # samples sent
    dropped_samples: int = 0  # left out by drop-outs
    bytes_sent: int = 0  # serial: bytes written; CAN: data bytes of the frames sent
    bytes_discarded: int = 0  # real-time mode: bytes the pty had no room for
    garbage_bytes: int = 0
    bit_error_offsets: list[int] = field(default_factory=list)  # stream offsets of the flipped bytes
    can_frames: int = 0
    can_frames_dropped: int = 0


class _SampleStream:
    """Samples the device emits, in order: which are sent and the counter value each carries."""

    def __init__(self, world: World, faults: ImuFaults) -> None:
        self.world = world
        self.faults = faults
        self.next_sample = 0

    def take_until(
        self, t_ns: int
    ) -> tuple[int, ImuTruthSamples, NDArray[np.bool_], NDArray[np.int64]] | None:
        """Samples up to ``t_ns`` not taken yet: (first index, samples, sent mask, counter values)."""
        end = self.world.sample_count_until(t_ns)
        if end <= self.next_sample:
            return None
        n0, self.next_sample = self.next_sample, end
        samples = self.world.imu_samples(n0, end)
        sequence = np.arange(n0, end, dtype=np.int64)
        for jump in self.faults.sequence_jumps:
            sequence[samples.t_ns >= jump.t_ns] += jump.jump
        sent = np.ones(end - n0, bool)
        for dropout in self.faults.dropouts:
            sent &= ~((samples.t_ns >= dropout.start_ns) & (samples.t_ns < dropout.end_ns))
        return n0, samples, sent, sequence


class SerialImuServer:
    """The simulated IMU behind a pty: a reader opens :attr:`slave_path` like a serial port."""

    def __init__(
        self, world: World, layout: FrameLayout | str = SIMULATED_LAYOUT, *, faults: ImuFaults | None = None
    ) -> None:
        self.layout = load_layout(layout) if isinstance(layout, str) else layout
        self.world = world
        self.faults = faults or ImuFaults()
        self.counters = ImuServerCounters()
        self._stream = _SampleStream(world, self.faults)
        self._bit_rng = np.random.default_rng([self.faults.seed, 1])
        self._next_bit_error = self._draw_bit_error_gap() - 1
        self._master_fd, self._slave_fd = os.openpty()
        # Raw mode: no echo, no line discipline, every byte passes as written.
        tty.setraw(self._slave_fd)
        os.set_blocking(self._master_fd, False)
        self.slave_path = os.ttyname(self._slave_fd)
        self._lock = asyncio.Lock()
        self._closed = False
        self._cut = False

    def cut(self) -> None:
        """The serial link is cut (a cable pulled): from now on nothing reaches the port, for good."""
        self._cut = True

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            with contextlib.suppress(ValueError, RuntimeError):
                asyncio.get_running_loop().remove_writer(self._master_fd)
            os.close(self._master_fd)
            os.close(self._slave_fd)

    async def __aenter__(self) -> SerialImuServer:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    async def produce_until(self, t_ns: int) -> int:
        """Write every sample with time ≤ ``t_ns`` not yet sent; return the bytes written so far.

        Writing waits for the reader (the pty holds only a few kB), so the reader must run meanwhile.
        """
        async with self._lock:
            if self._cut:
                return self.counters.bytes_sent
            data = self._generate(t_ns)
            if data:
                await self._write_all(data)
            return self.counters.bytes_sent

    async def run_realtime(
        self, clock: Clock, speed: float = 1.0, *, tick_s: float = 0.01, clock_origin_ns: int | None = None
    ) -> None:
        """Emit samples as time passes, until cancelled: world time is ``world.start_ns +
        (clock − clock_origin_ns)·speed`` (origin: the clock when called). Like a UART, the device does
        not wait for a reader: bytes the pty has no room for are discarded (and counted)."""
        if speed <= 0:
            raise ValueError(f"speed must be > 0 (got {speed})")
        origin_ns = clock.now_ns() if clock_origin_ns is None else clock_origin_ns
        while True:
            world_ns = self.world.start_ns + round((clock.now_ns() - origin_ns) * speed)
            async with self._lock:
                data = b"" if self._cut else self._generate(world_ns)
                if data:
                    self._write_or_discard(data)
            await clock.sleep(tick_s)

    def _generate(self, t_ns: int) -> bytes:
        taken = self._stream.take_until(t_ns)
        if taken is None:
            return b""
        n0, samples, sent, sequence = taken
        layout = self.layout
        frames = encode_frames(
            layout,
            sequence[sent],
            samples.gyro_dps[sent],
            samples.accel_g[sent],
            samples.temperature_c[sent],
            np.full(int(np.count_nonzero(sent)), layout.status_ok),
            self.world.rate_hz,
        )
        self.counters.samples += int(np.count_nonzero(sent))
        self.counters.dropped_samples += int(sent.size - np.count_nonzero(sent))
        data = self._insert_garbage(frames, n0, sent)
        return self._flip_bits(data)

    def _insert_garbage(self, frames: bytes, n0: int, sent: NDArray[np.bool_]) -> bytes:
        bursts = [
            (i, burst)
            for i, burst in enumerate(self.faults.garbage_bursts)
            if n0 <= self.world.sample_count_until(burst.t_ns - 1) < n0 + sent.size
        ]
        if not bursts:
            return frames
        sent_before = np.concatenate(([0], np.cumsum(sent)))
        pieces: list[bytes] = []
        position = 0
        for i, burst in sorted(bursts, key=lambda item: item[1].t_ns):
            sample = self.world.sample_count_until(burst.t_ns - 1) - n0
            cut = int(sent_before[sample]) * self.layout.length
            pieces.append(frames[position:cut])
            garbage = np.random.default_rng([self.faults.seed, 2, i]).integers(
                0, 256, burst.n_bytes, np.uint8
            )
            pieces.append(garbage.tobytes())
            self.counters.garbage_bytes += burst.n_bytes
            position = cut
        pieces.append(frames[position:])
        return b"".join(pieces)

    def _draw_bit_error_gap(self) -> int:
        rate = self.faults.bit_error_rate
        return int(self._bit_rng.geometric(rate)) if rate > 0 else 1 << 62

    def _flip_bits(self, data: bytes) -> bytes:
        start = self.counters.bytes_sent + self.counters.bytes_discarded
        end = start + len(data)
        if self._next_bit_error >= end:
            return data
        corrupted = bytearray(data)
        while self._next_bit_error < end:
            offset = self._next_bit_error
            corrupted[offset - start] ^= 1 << int(self._bit_rng.integers(8))
            self.counters.bit_error_offsets.append(offset)
            self._next_bit_error += self._draw_bit_error_gap()
        return bytes(corrupted)

    async def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        written = self._write_some(view)
        if written == len(view):
            return
        loop = asyncio.get_running_loop()
        done: asyncio.Future[None] = loop.create_future()
        remaining = view[written:]

        def on_writable() -> None:
            nonlocal remaining
            try:
                remaining = remaining[self._write_some(remaining) :]
            except OSError as exc:
                loop.remove_writer(self._master_fd)
                done.set_exception(exc)
                return
            if not remaining:
                loop.remove_writer(self._master_fd)
                done.set_result(None)

        loop.add_writer(self._master_fd, on_writable)
        try:
            await done
        finally:
            if not done.done():
                loop.remove_writer(self._master_fd)

    def _write_some(self, view: memoryview) -> int:
        total = 0
        while total < len(view):
            try:
                n = os.write(self._master_fd, view[total:])
            except BlockingIOError:
                break
            total += n
            self.counters.bytes_sent += n
        return total

    def _write_or_discard(self, data: bytes) -> None:
        written = self._write_some(memoryview(data))
        self.counters.bytes_discarded += len(data) - written


class CanImuServer:
    """The simulated IMU on a python-can virtual bus (in-process only): one TX bus of its own."""

    def __init__(
        self,
        world: World,
        bus_channel: str,
        layout: CanLayout | str = "fogcal_sim_can",
        *,
        faults: ImuFaults | None = None,
    ) -> None:
        self.layout = load_can_layout(layout) if isinstance(layout, str) else layout
        self.world = world
        self.faults = faults or ImuFaults()
        if self.faults.bit_error_rate or self.faults.garbage_bursts:
            raise ValueError("bit errors and garbage bursts are serial faults; CAN frames are lost whole")
        self.counters = ImuServerCounters()
        self._stream = _SampleStream(world, self.faults)
        self._drop_rng = np.random.default_rng([self.faults.seed, 3])
        self._bus = can.Bus(interface="virtual", channel=bus_channel)
        self._lock = asyncio.Lock()

    def close(self) -> None:
        self._bus.shutdown()

    async def __aenter__(self) -> CanImuServer:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    async def produce_until(self, t_ns: int) -> int:
        """Send every sample with time ≤ ``t_ns`` not yet sent; return the CAN data bytes sent so far."""
        async with self._lock:
            taken = self._stream.take_until(t_ns)
            if taken is None:
                return self.counters.bytes_sent
            _, samples, sent, sequence = taken
            layout = self.layout
            n = int(np.count_nonzero(sent))
            records = layout.record.encode_records(
                samples.gyro_dps[sent],
                samples.accel_g[sent],
                samples.temperature_c[sent],
                np.full(n, layout.record.status_ok),
                None,
                self.world.rate_hz,
            )
            count = len(layout.frame_ids)
            frames = np.empty((n, count, layout.frame_bytes), np.uint8)
            payload_columns = [c for c in range(layout.frame_bytes) if c != layout.tag_offset]
            frames[:, :, payload_columns] = records.reshape(n, count, layout.payload_bytes)
            frames[:, :, layout.tag_offset] = (sequence[sent] % layout.counter_modulus)[:, None]
            rate = self.faults.frame_drop_rate
            dropped = self._drop_rng.random((n, count)) < rate if rate > 0 else np.zeros((n, count), bool)
            for sample in range(n):
                for position, frame_id in enumerate(layout.frame_ids):
                    if dropped[sample, position]:
                        continue
                    data = frames[sample, position].tobytes()
                    self._bus.send(
                        can.Message(arbitration_id=frame_id, is_extended_id=layout.extended_id, data=data)
                    )
                    self.counters.bytes_sent += len(data)
            self.counters.samples += n
            self.counters.dropped_samples += int(sent.size) - n
            self.counters.can_frames += n * count - int(np.count_nonzero(dropped))
            self.counters.can_frames_dropped += int(np.count_nonzero(dropped))
            # Let the receiver's notifier thread pick the frames up before the caller waits on them.
            await asyncio.sleep(0)
            return self.counters.bytes_sent
