"""IMU sources: frames from a serial port (pyserial) or a CAN bus (python-can), decoded per block.

Sample times come from the device's sequence counter, never from host arrival times alone (a pty or a
loaded host delivers bytes with tens-of-ms outliers, see docs/conventions.md, "Times"):

    t = anchor_ns + (unwrapped seq − anchor_seq) · period_ns,   period_ns = round(1e9 / rate_hz)

In a default dry-run the anchor is exact (:meth:`set_anchor`); in a lab run (and ``fogcal dry-run
--lab-timing``) it is fitted from arrival times as the minimum of ``arrival − (seq − seq₀)·period``
over the last ``anchor_window_s`` (a frame can arrive late, never early, so the minimum rejects
scheduling outliers while following the slow drift between the IMU's oscillator and the host clock). A
short counter (the KVH 1750's 7 bits wrap every 128 samples) is unwrapped with arrival times: a gap in
arrival time longer than the sequence steps explain means whole wraps were lost, and they are counted as
lost frames.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import errno
import logging
import os
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import can
import numpy as np
import serial
from numpy.typing import NDArray

from drivers.clock import NS_PER_S, Clock
from drivers.frames import BlockDecoder, CanLayout, FrameLayout, load_can_layout, load_layout

log = logging.getLogger(__name__)

I64 = NDArray[np.int64]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class ImuBlock:
    """Consecutive decoded samples (gaps possible where frames were lost)."""

    t_ns: I64
    seq: I64  # unwrapped
    gyro_dps: F64  # (N, 3)
    accel_g: F64  # (N, 3)
    temperature_c: F64
    status: I64

    def __len__(self) -> int:
        return int(self.seq.size)


@dataclass
class ImuCounters:
    """Cumulative: good ``frames``, ``rejected`` (checksum, truncated, incomplete, duplicate, or marked
    invalid by its status bits), ``invalid`` (of the rejected, those the status marked), ``lost``
    (sequence gaps: a rejected frame leaves one), ``resyncs`` (runs of skipped bytes), ``bytes`` read."""

    frames: int = 0
    rejected: int = 0
    invalid: int = 0
    lost: int = 0
    resyncs: int = 0
    bytes: int = 0


BlockListener = Callable[[ImuBlock], None]
RawListener = Callable[[bytes], None]


@dataclass(frozen=True)
class ReadPolicy:
    """How an IMU source reads its transport and what its arrival times are worth.

    The default is the lab's: a serial port is drained at each readiness event and what was read is
    decoded at once (an arrival time is only as fresh as the bytes behind it), and arrival times tell
    the whole wraps a short counter lost. Where time stands still while bytes move (the simulated lab's
    byte barrier on a virtual clock) arrival times say nothing: ``arrival_times=False``, and
    ``hold_bytes`` > 0 makes a serial source read once per event and holds up to that many bytes until a
    :meth:`ImuSource.wait_for_bytes` barrier needs them.
    """

    arrival_times: bool = True
    hold_bytes: int = 0

    def __post_init__(self) -> None:
        if self.hold_bytes < 0:
            raise ValueError(f"hold_bytes must be >= 0 (got {self.hold_bytes})")


LAB_READ_POLICY = ReadPolicy()


class ImuSource(Protocol):
    """A stream of IMU samples handed to listeners in blocks.

    ``wait_for_bytes(n)`` is the dry-run's barrier: it returns once ``n`` bytes of the stream have been
    read, decoded and handed to the listeners (it raises if the source stops or fails first). With
    ``newest_ns`` the writer also says that those bytes hold every sample timed up to ``newest_ns`` and
    none later: the only arrival time a virtual clock has, used to catch a counter that jumped.
    """

    rate_hz: float
    counters: ImuCounters
    # The step of the reported internal temperature (a coarse one cannot show a soak's slope).
    temperature_resolution_c: float

    @property
    def bytes_received(self) -> int: ...

    async def start(self) -> None: ...

    async def stop(self) -> None: ...

    def add_listener(self, fn: BlockListener) -> None: ...

    def add_raw_listener(self, fn: RawListener) -> None: ...

    def set_anchor(self, t_ns: int, seq: int) -> None: ...

    async def wait_for_bytes(self, n: int, *, newest_ns: int | None = None) -> None: ...


class SequenceUnwrapper:
    """Unwraps a counter of ``modulus`` values (from 0) block by block; counts gaps and drops duplicates."""

    def __init__(self, modulus: int, rate_hz: float) -> None:
        self.modulus = modulus
        self.rate_hz = rate_hz
        self._last_raw: int | None = None
        self._last_unwrapped = 0
        self._last_arrival_ns: int | None = None

    def unwrap(self, raw: I64, arrival_ns: int | None) -> tuple[I64, NDArray[np.bool_], int]:
        """Unwrapped counters of the kept samples, which samples are kept (not duplicates), lost count.

        ``arrival_ns`` is when the block's newest sample arrived; ``None`` (arrival times that say
        nothing, see :class:`ReadPolicy`) assumes no whole wrap was lost.
        """
        raw = np.asarray(raw, np.int64)
        if raw.size == 0:
            return raw, np.ones(0, bool), 0
        previous = np.empty_like(raw)
        previous[1:] = raw[:-1]
        if self._last_raw is None:
            previous[0] = raw[0] - 1
            base = int(raw[0]) - 1
        else:
            previous[0] = self._last_raw
            base = self._last_unwrapped
        steps = (raw - previous) % self.modulus
        keep = steps != 0
        steps = steps[keep]
        wraps = 0
        if arrival_ns is not None and self._last_arrival_ns is not None and steps.size:
            expected = (arrival_ns - self._last_arrival_ns) * self.rate_hz / NS_PER_S
            wraps = max(0, round((expected - int(steps.sum())) / self.modulus))
        unwrapped = base + wraps * self.modulus + np.cumsum(steps)
        lost = int(steps.sum()) - int(steps.size) + wraps * self.modulus
        self._last_raw = int(raw[-1])
        if unwrapped.size:
            self._last_unwrapped = int(unwrapped[-1])
            self._last_arrival_ns = arrival_ns
        return unwrapped, keep, lost


class SampleTimebase:
    """Sample times from unwrapped counters: exact anchor, or fitted from arrival times."""

    def __init__(self, rate_hz: float, *, anchor_window_s: float = 30.0) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0 (got {rate_hz})")
        self.period_ns = round(NS_PER_S / rate_hz)
        self._window_ns = round(anchor_window_s * NS_PER_S)
        self._anchor: tuple[int, int] | None = None
        self._exact = False
        self._minima: collections.deque[tuple[int, int]] = collections.deque()
        self._last_t_ns: int | None = None
        self._last_seq: int | None = None
        self.counter_jumps = 0

    def set_anchor(self, t_ns: int, seq: int) -> None:
        self._anchor = (t_ns, seq)
        self._exact = True
        self._last_seq = None

    def times(
        self,
        unwrapped: I64,
        arrival_ns: int,
        *,
        newest_ns: int | None = None,
        silent_gap: NDArray[np.bool_] | None = None,
    ) -> I64:
        """Times of a non-empty block of unwrapped counters whose newest sample arrived at ``arrival_ns``
        (``newest_ns`` and ``silent_gap``: see :meth:`_exact_times`)."""
        if self._exact:
            return self._exact_times(unwrapped, newest_ns, silent_gap)
        self._fit(int(unwrapped[-1]), arrival_ns)
        assert self._anchor is not None
        anchor_ns, anchor_seq = self._anchor
        if self._last_t_ns is not None:
            # A newly found smaller latency moves the anchor earlier; never so far that time runs back.
            anchor_ns = max(
                anchor_ns, self._last_t_ns + 1 - (int(unwrapped[0]) - anchor_seq) * self.period_ns
            )
        t_ns = anchor_ns + (unwrapped - anchor_seq) * self.period_ns
        self._last_t_ns = int(t_ns[-1])
        return t_ns

    def _exact_times(
        self, unwrapped: I64, newest_ns: int | None, silent_gap: NDArray[np.bool_] | None
    ) -> I64:
        """Times from the exact anchor. A counter that jumped forward by J (a firmware glitch: no sample
        is missing) would put every later sample J periods late; the writer's bound ``newest_ns`` shows
        it. The jump is the latest counter step beyond the overrun with no bytes before it
        (``silent_gap``; frames lost to corruption left their bytes, and their time passed), else the
        block's largest step; from there on the anchor moves back."""
        assert self._anchor is not None
        anchor_ns, anchor_seq = self._anchor
        t_ns = anchor_ns + (unwrapped - anchor_seq) * self.period_ns
        if newest_ns is not None and t_ns[-1] > newest_ns:
            jump = -(-(int(t_ns[-1]) - newest_ns) // self.period_ns)
            previous = unwrapped[0] - 1 if self._last_seq is None else self._last_seq
            steps = np.diff(unwrapped, prepend=previous)
            if silent_gap is not None and (candidates := silent_gap & (steps > jump)).any():
                # No frame was sent in that gap: the whole step beyond 1 is the jump (the bound alone
                # may show less, when the block's last frames were lost).
                at = int(np.flatnonzero(candidates)[-1])
                jump = int(steps[at]) - 1
            else:
                at = int(steps.size - 1 - np.argmax(steps[::-1]))
            t_ns[at:] -= jump * self.period_ns
            self._anchor = (anchor_ns - jump * self.period_ns, anchor_seq)
            self.counter_jumps += 1
            log.warning("IMU counter %d samples ahead of time at seq %d: re-anchored", jump, unwrapped[at])
        self._last_seq = int(unwrapped[-1])
        return t_ns

    def _fit(self, newest_seq: int, arrival_ns: int) -> None:
        reference_seq = newest_seq if self._anchor is None else self._anchor[1]
        offset_ns = arrival_ns - (newest_seq - reference_seq) * self.period_ns
        minima = self._minima
        while minima and minima[-1][1] >= offset_ns:
            minima.pop()
        minima.append((arrival_ns, offset_ns))
        while minima[0][0] < arrival_ns - self._window_ns:
            minima.popleft()
        self._anchor = (minima[0][1], reference_seq)


class _StreamCore:
    """What both transports share: counters, unwrapping, times, listeners, the byte barrier."""

    def __init__(self, rate_hz: float, counter_modulus: int, clock: Clock, read_policy: ReadPolicy) -> None:
        self.rate_hz = rate_hz
        self.counters = ImuCounters()
        self._clock = clock
        self._read_policy = read_policy
        self._unwrapper = SequenceUnwrapper(counter_modulus, rate_hz)
        self._timebase = SampleTimebase(rate_hz)
        self._listeners: list[BlockListener] = []
        self._raw_listeners: list[RawListener] = []
        self._handed_bytes = 0
        self._waiters: list[tuple[int, asyncio.Future[None]]] = []
        self._failure: BaseException | None = None
        self._newest_ns: int | None = None

    @property
    def bytes_received(self) -> int:
        return self._handed_bytes

    def add_listener(self, fn: BlockListener) -> None:
        self._listeners.append(fn)

    def add_raw_listener(self, fn: RawListener) -> None:
        self._raw_listeners.append(fn)

    def set_anchor(self, t_ns: int, seq: int) -> None:
        """Exact sample times from now on: sample ``seq`` (unwrapped) is at ``t_ns``."""
        self._timebase.set_anchor(t_ns, seq)

    async def wait_for_bytes(self, n: int, *, newest_ns: int | None = None) -> None:
        self._newest_ns = newest_ns
        try:
            self._hand_on_held(n)
            await self._wait_for_bytes(n)
        finally:
            self._newest_ns = None

    def _hand_on_held(self, n: int) -> None:
        """A transport that holds read bytes back hands them on here when the barrier needs them."""

    async def _wait_for_bytes(self, n: int) -> None:
        if self._handed_bytes >= n:
            return
        if self._failure is not None:
            raise self._failure
        future: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._waiters.append((n, future))
        await future

    def _deliver(
        self,
        raw: bytes,
        sequence: I64,
        gyro_dps: F64,
        accel_g: F64,
        temperature_c: F64,
        status: I64,
        n_bytes: int,
        silent_gap: NDArray[np.bool_] | None = None,
    ) -> None:
        """``silent_gap[i]``: no bytes came between sample i and the one before (a serial stream)."""
        if self._failure is not None:
            return
        arrival_ns = self._clock.now_ns()
        unwrapped, keep, lost = self._unwrapper.unwrap(
            sequence, arrival_ns if self._read_policy.arrival_times else None
        )
        self.counters.lost += lost
        self.counters.rejected += int(keep.size - np.count_nonzero(keep))
        self.counters.frames += int(unwrapped.size)
        self.counters.bytes += n_bytes
        try:
            for raw_fn in self._raw_listeners:
                raw_fn(raw)
            if unwrapped.size:
                # Nearly always every sample is kept: no copies then.
                if unwrapped.size < keep.size:
                    gyro_dps, accel_g = gyro_dps[keep], accel_g[keep]
                    temperature_c, status = temperature_c[keep], status[keep]
                    silent_gap = None if silent_gap is None else silent_gap[keep]
                block = ImuBlock(
                    t_ns=self._timebase.times(
                        unwrapped, arrival_ns, newest_ns=self._newest_ns, silent_gap=silent_gap
                    ),
                    seq=unwrapped,
                    gyro_dps=gyro_dps,
                    accel_g=accel_g,
                    temperature_c=temperature_c,
                    status=status,
                )
                for fn in self._listeners:
                    fn(block)
        except Exception as exc:
            # A failing listener (the recorder, say) ends the stream; the barrier reports why.
            self._fail(exc)
            return
        self._handed_bytes += n_bytes
        self._release_waiters()

    def _release_waiters(self) -> None:
        still: list[tuple[int, asyncio.Future[None]]] = []
        for n, future in self._waiters:
            if future.done():
                continue
            if self._handed_bytes >= n:
                future.set_result(None)
            else:
                still.append((n, future))
        self._waiters = still

    def _fail(self, exc: BaseException) -> None:
        if self._failure is None:
            self._failure = exc
        for _, future in self._waiters:
            if not future.done():
                future.set_exception(self._failure)
        self._waiters = []


class SerialImu(_StreamCore):
    """Frames from a serial port, read through the asyncio loop (``add_reader`` on the port's fd).

    Bytes are decoded as they come under the lab's read policy; one that holds bytes gathers them
    (up to its ``hold_bytes``) until a :meth:`wait_for_bytes` barrier needs them, because a pty hands
    them over a few kB at a time and decoding per read would cost more than the decoding itself.
    """

    def __init__(
        self,
        port_path: str,
        baudrate: int,
        layout: FrameLayout | str,
        rate_hz: float,
        clock: Clock,
        *,
        read_policy: ReadPolicy = LAB_READ_POLICY,
    ) -> None:
        self.layout = load_layout(layout) if isinstance(layout, str) else layout
        super().__init__(rate_hz, self.layout.counter_modulus, clock, read_policy)
        self.temperature_resolution_c = self.layout.resolution("temperature")
        self.port_path = port_path
        self.baudrate = baudrate
        self._decoder = BlockDecoder(self.layout, rate_hz)
        self._serial: serial.Serial | None = None
        self._pending: list[bytes] = []
        self._pending_bytes = 0
        self._read_bytes = 0
        self._last_offset: int | None = None

    async def start(self) -> None:
        # pyserial opens the port O_NONBLOCK and puts it in raw mode; timeout=0 keeps reads non-blocking.
        self._serial = serial.Serial(self.port_path, self.baudrate, timeout=0)
        # Bytes that waited in the port before it was opened have no arrival time worth fitting.
        self._serial.reset_input_buffer()
        asyncio.get_running_loop().add_reader(self._serial.fileno(), self._on_readable)

    async def stop(self) -> None:
        if self._serial is None:
            return
        port, self._serial = self._serial, None
        with contextlib.suppress(ValueError, OSError):
            asyncio.get_running_loop().remove_reader(port.fileno())
        self._flush()
        port.close()
        self._fail(ConnectionError(f"{self.port_path}: IMU source stopped"))

    def _hand_on_held(self, n: int) -> None:
        if self._read_bytes >= n > self._handed_bytes:
            self._flush()

    def _on_readable(self) -> None:
        assert self._serial is not None
        fd = self._serial.fileno()
        hold_bytes = self._read_policy.hold_bytes
        while True:
            try:
                chunk = os.read(fd, 1 << 16)
            except BlockingIOError:
                break
            except OSError as exc:
                # EIO: the other end of a pty went away; the port is gone for good.
                asyncio.get_running_loop().remove_reader(fd)
                self._flush()
                reason = "closed by the device" if exc.errno == errno.EIO else exc.strerror
                self._fail(ConnectionError(f"{self.port_path}: {reason}"))
                return
            if not chunk:
                break
            self._pending.append(chunk)
            self._pending_bytes += len(chunk)
            self._read_bytes += len(chunk)
            if hold_bytes:
                # One read per event (the loop calls again while bytes remain): on a pty, a read that
                # finds the line discipline empty first waits for the kernel's flush work, a third of a
                # dry-run's IMU transfer. Sample times fitted from arrival times need the freshest
                # bytes, so the lab's policy drains the port.
                break
        waiting = any(self._read_bytes >= n for n, _ in self._waiters)
        if not hold_bytes or waiting or self._pending_bytes >= hold_bytes:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        data = b"".join(self._pending)
        self._pending = []
        self._pending_bytes = 0
        decoded = self._decoder.feed(data)
        self.counters.rejected += decoded.rejected
        self.counters.invalid += decoded.invalid
        self.counters.resyncs += decoded.resyncs
        offsets = decoded.stream_offset
        if offsets.size:
            previous = np.empty_like(offsets)
            previous[0] = offsets[0] if self._last_offset is None else self._last_offset + self.layout.length
            previous[1:] = offsets[:-1] + self.layout.length
            silent_gap = offsets - previous < self.layout.length
            self._last_offset = int(offsets[-1])
        else:
            silent_gap = np.ones(0, bool)
        self._deliver(
            data,
            decoded.sequence,
            decoded.gyro_dps,
            decoded.accel_g,
            decoded.temperature_c,
            decoded.status,
            len(data),
            silent_gap,
        )


class CanAssembler:
    """Reassembles samples from CAN frames (vectorised per batch of frames).

    A sample is complete when its frames arrive in id order with the same tag; frames of other ids (or
    of the other id format, 11-bit or 29-bit) are ignored; any other run of the IMU's frames is one
    rejected (incomplete) sample. A trailing partial sample waits for the next batch. ``frame_ids`` and
    ``extended_id`` stand in for the layout's (the station's ``arbitration_ids``).
    """

    def __init__(
        self, layout: CanLayout, frame_ids: Sequence[int] | None = None, extended_id: bool | None = None
    ) -> None:
        ids = tuple(layout.frame_ids if frame_ids is None else frame_ids)
        if len(ids) != len(layout.frame_ids) or len(set(ids)) != len(ids):
            raise ValueError(f"{layout.name}: needs {len(layout.frame_ids)} distinct CAN ids (got {ids})")
        self.layout = layout
        self.extended_id = layout.extended_id if extended_id is None else extended_id
        self._id_position = {frame_id: i for i, frame_id in enumerate(ids)}
        self._held_positions = np.empty(0, np.int64)
        self._held_data = np.empty((0, layout.frame_bytes), np.uint8)

    def feed(
        self, frame_ids: list[int], payloads: list[bytes], extended: list[bool] | None = None
    ) -> tuple[NDArray[np.uint8], NDArray[np.int64], int]:
        """Records (N × record length), their tags, and the number of incomplete samples rejected.
        ``extended``: each frame's id format (default: all the layout's)."""
        layout = self.layout
        width = layout.frame_bytes
        count = len(layout.frame_ids)
        formats = [self.extended_id] * len(frame_ids) if extended is None else extended
        positions = np.array(
            [
                self._id_position.get(i, -1) if is_extended == self.extended_id else -1
                for i, is_extended in zip(frame_ids, formats, strict=True)
            ],
            np.int64,
        )
        ours = positions >= 0
        lengths = np.array([len(p) for p in payloads], np.int64)[ours]
        data = np.zeros((int(np.count_nonzero(ours)), width), np.uint8)
        for row, payload in enumerate(p for p, mine in zip(payloads, ours.tolist(), strict=True) if mine):
            data[row, : min(len(payload), width)] = np.frombuffer(payload[:width], np.uint8)
        # A short frame can never be part of a sample.
        positions = np.concatenate((self._held_positions, np.where(lengths == width, positions[ours], -2)))
        data = np.concatenate((self._held_data, data))
        tags = data[:, layout.tag_offset].astype(np.int64)

        k = positions.size
        starts = np.flatnonzero(positions[: max(k - count + 1, 0)] == 0)
        for offset in range(1, count):
            good = (positions[starts + offset] == offset) & (tags[starts + offset] == tags[starts])
            starts = starts[good]
        in_sample = np.zeros(k, bool)
        for offset in range(count):
            in_sample[starts + offset] = True

        # Hold back a trailing attempt that more frames could still extend (same tag, ids in order,
        # last id not yet seen) so that a sample split across batches is judged once, when whole.
        held_from = k
        if k and not in_sample[k - 1] and 0 <= positions[k - 1] < count - 1:
            held_from = k - 1
            while (
                held_from > 0
                and not in_sample[held_from - 1]
                and 0 <= positions[held_from - 1] < positions[held_from]
                and tags[held_from - 1] == tags[held_from]
            ):
                held_from -= 1
        self._held_positions = positions[held_from:]
        self._held_data = data[held_from:]

        leftover = ~in_sample[:held_from]
        left_pos = positions[:held_from]
        left_tags = tags[:held_from]
        # Leftover frames group into attempted samples: a new attempt begins where the tag changes or
        # the id order goes back, or after a complete sample.
        new_attempt = np.ones(held_from, bool)
        new_attempt[1:] = (left_tags[1:] != left_tags[:-1]) | (left_pos[1:] <= left_pos[:-1]) | ~leftover[:-1]
        rejected = int(np.count_nonzero(new_attempt & leftover))

        rows = starts[:, None] + np.arange(count)
        payload_columns = [c for c in range(width) if c != layout.tag_offset]
        records = data[rows][:, :, payload_columns].reshape(starts.size, layout.record.length)
        return records, tags[starts], rejected


class CanImu(_StreamCore):
    """Samples from a python-can bus; the frames of a sample are reassembled per :class:`CanLayout`.

    ``bus`` is a ``can.BusABC`` (not shut down by :meth:`stop`) or the keyword arguments of
    ``can.Bus`` (the bus is created by :meth:`start` and shut down by :meth:`stop`). ``bytes`` count CAN
    data bytes; raw listeners get, per frame, ``id`` (4 bytes big-endian, bit 31 set for an extended
    id), ``dlc`` (1 byte) and the data bytes. ``frame_ids``/``extended_id`` replace the layout's ids
    (the station's ``arbitration_ids``); frames on any other id are ignored.
    """

    def __init__(
        self,
        bus: can.BusABC | Mapping[str, Any],
        layout: CanLayout | str,
        rate_hz: float,
        clock: Clock,
        *,
        read_policy: ReadPolicy = LAB_READ_POLICY,
        frame_ids: Sequence[int] | None = None,
        extended_id: bool | None = None,
    ) -> None:
        self.layout = load_can_layout(layout) if isinstance(layout, str) else layout
        super().__init__(rate_hz, self.layout.counter_modulus, clock, read_policy)
        self.temperature_resolution_c = self.layout.record.resolution("temperature")
        self._bus_arg = bus
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._assembler = CanAssembler(self.layout, frame_ids, extended_id)
        self._inbox: collections.deque[can.Message] = collections.deque()
        self._lock = threading.Lock()
        self._drain_scheduled = False
        self._loop: asyncio.AbstractEventLoop | None = None

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._bus = self._bus_arg if isinstance(self._bus_arg, can.BusABC) else can.Bus(**self._bus_arg)
        # The notifier's thread only queues messages; they are decoded on the loop, many at a time. Its
        # short receive timeout bounds how long stop() waits for the thread.
        self._notifier = can.Notifier(self._bus, [self._on_message], timeout=0.05)

    async def stop(self) -> None:
        if self._notifier is None:
            return
        # Stop the notifier before the bus shuts down (python-can #1812).
        self._notifier.stop()
        self._notifier = None
        self._drain()
        if self._bus is not None and not isinstance(self._bus_arg, can.BusABC):
            self._bus.shutdown()
        self._bus = None
        self._fail(ConnectionError("CAN IMU source stopped"))

    def _on_message(self, message: can.Message) -> None:
        with self._lock:
            self._inbox.append(message)
            if self._drain_scheduled:
                return
            self._drain_scheduled = True
        assert self._loop is not None
        with contextlib.suppress(RuntimeError):  # the loop closed while the notifier was running
            self._loop.call_soon_threadsafe(self._drain)

    def _drain(self) -> None:
        with self._lock:
            messages = list(self._inbox)
            self._inbox.clear()
            self._drain_scheduled = False
        if not messages:
            return
        ids = [m.arbitration_id for m in messages]
        payloads = [bytes(m.data) for m in messages]
        raw = b"".join(
            (
                (m.arbitration_id | (1 << 31 if m.is_extended_id else 0)).to_bytes(4, "big")
                + bytes([m.dlc])
                + p
            )
            for m, p in zip(messages, payloads, strict=True)
        )
        records, tags, rejected = self._assembler.feed(ids, payloads, [m.is_extended_id for m in messages])
        decoded = self.layout.record.decode_records(records, self.rate_hz)
        valid = decoded["valid"]
        invalid = int(valid.size - np.count_nonzero(valid))
        self.counters.rejected += rejected + invalid
        self.counters.invalid += invalid
        self._deliver(
            raw,
            tags[valid],
            decoded["gyro_dps"][valid],
            decoded["accel_g"][valid],
            decoded["temperature_c"][valid],
            decoded["status"][valid],
            sum(len(p) for p in payloads),
        )
