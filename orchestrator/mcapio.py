"""Reading segment files back as the fitter's input, reading report channels, and recovering torn files.

``fogcal fit DIR`` needs only ``DIR/data/*.mcap`` (docs/mcap-format.md): whichever way a recorder split its
files, a segment's samples are the ``/imu`` samples and ``/table/state`` polls between its ``start_ns``
and ``end_ns`` (inclusive), so the :class:`~procedures.estimate.segment.Segment` objects built here
equal the ones the engine built in memory. Files under ``data/incomplete/`` and ``data/superseded/``
are never read.
"""

from __future__ import annotations

import heapq
import os
from array import array
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from itertools import chain
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from drivers.errors import BadInput
from orchestrator.campaign_dir import SEGMENT_SUFFIX
from orchestrator.mcapwriter import McapWriter
from orchestrator.recorder import RAW_MESSAGE_ENCODING, table_window
from procedures.estimate.segment import (
    TRACE_KINDS,
    ImuArrays,
    Segment,
    SegmentRecord,
    StationInfo,
    TableArrays,
    TraceArrays,
)


class McapReadError(BadInput):
    """A segment file is unreadable or breaks the format; ``str()`` is one line naming file and field."""


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover_mcap` kept: messages copied, source bytes not carried over, what stopped it."""

    messages_kept: int
    bytes_lost: int
    error: str | None


def segment_files(data_dir: str | os.PathLike[str]) -> list[Path]:
    """The completed segment files of a campaign: ``data_dir/*.mcap`` in name order."""
    return sorted(path for path in Path(data_dir).glob(f"*{SEGMENT_SUFFIX}") if path.is_file())


def _open_reader(path: Path, stream: IO[bytes]) -> Any:
    reader = make_reader(stream)
    try:
        reader.get_summary()
    except (McapError, ValueError, OSError) as error:
        raise McapReadError(
            f"{path}: not a complete MCAP file ({type(error).__name__}: {error}); "
            "recover it with orchestrator.mcapio.recover_mcap"
        ) from error
    return reader


def _decode(path: Path, channel: Channel, message: Message) -> Any:
    if channel.message_encoding == RAW_MESSAGE_ENCODING:
        return message.data
    if channel.message_encoding != "json":
        raise McapReadError(
            f"{path}: {channel.topic}: message encoding {channel.message_encoding!r} (allowed: json, "
            f"{RAW_MESSAGE_ENCODING})"
        )
    try:
        return orjson.loads(message.data)
    except orjson.JSONDecodeError as error:
        raise McapReadError(
            f"{path}: {channel.topic} at log_time {message.log_time}: bad JSON: {error}"
        ) from error


def _extend_numbers(target: array[Any], values: Iterable[Any]) -> None:
    """Append numbers to a typed array (not tracked by the garbage collector, unlike lists of lists);
    JSON ``null`` becomes NaN."""
    before = len(target)
    try:
        target.extend(values)
    except TypeError:
        del target[before:]
        target.extend(_NAN if value is None else value for value in values)


_NAN = float("nan")


class _ImuCollector:
    """Gathers ``/imu`` blocks in flat typed arrays; times are rebuilt from ``t0_ns`` and ``period_ns``."""

    def __init__(self) -> None:
        self.t0_ns: list[int] = []
        self.period_ns: list[int] = []
        self.lengths: list[int] = []
        self.seq = array("q")
        self.gyro = array("d")
        self.accel = array("d")
        self.temperature = array("d")

    def add(self, path: Path, log_time: int, block: Any) -> None:
        where = f"{path}: /imu at log_time {log_time}"
        try:
            t0_ns = int(block["t0_ns"])
            period_ns = int(block["period_ns"])
            seq = block["seq"]
            gyro = block["gyro_dps"]
            accel = block["accel_g"]
            temperature = block["temperature_c"]
            count = len(seq)
            if not (len(gyro) == len(accel) == len(temperature) == count):
                raise ValueError("seq, gyro_dps, accel_g and temperature_c must have the same length")
            if (set(map(len, gyro)) | set(map(len, accel))) - {3}:
                raise ValueError("gyro_dps and accel_g must be [[x,y,z], …]")
            self.seq.extend(seq)
            _extend_numbers(self.gyro, list(chain.from_iterable(gyro)))
            _extend_numbers(self.accel, list(chain.from_iterable(accel)))
            _extend_numbers(self.temperature, temperature)
        except (KeyError, TypeError, ValueError, OverflowError) as error:
            raise McapReadError(f"{where}: missing or bad field ({type(error).__name__}: {error})") from error
        self.t0_ns.append(t0_ns)
        self.period_ns.append(period_ns)
        self.lengths.append(count)

    def arrays(self) -> ImuArrays:
        if not self.lengths:
            return ImuArrays()
        lengths = np.array(self.lengths, dtype=np.int64)
        starts = np.cumsum(lengths) - lengths
        index_in_block = np.arange(int(lengths.sum()), dtype=np.int64) - np.repeat(starts, lengths)
        periods = np.repeat(np.array(self.period_ns, dtype=np.int64), lengths)
        t_ns = np.repeat(np.array(self.t0_ns, dtype=np.int64), lengths) + index_in_block * periods
        return ImuArrays(
            t_ns,
            np.frombuffer(self.seq, dtype=np.int64),
            np.frombuffer(self.gyro, dtype=np.float64).reshape(-1, 3),
            np.frombuffer(self.accel, dtype=np.float64).reshape(-1, 3),
            np.frombuffer(self.temperature, dtype=np.float64),
        )


class _TraceCollector:
    """Gathers ``/imu/trace`` one-second means; ``null`` (a missing value) reads as NaN."""

    def __init__(self) -> None:
        self.t_ns = array("q")
        self.gyro = array("d")
        self.accel = array("d")
        self.temperature = array("d")
        self.n = array("q")

    def add(self, path: Path, log_time: int, obj: Any) -> None:
        try:
            gyro, accel = obj["gyro_dps"], obj["accel_g"]
            if len(gyro) != 3 or len(accel) != 3:
                raise ValueError("gyro_dps and accel_g must be [x, y, z]")
            values = [_float_or_nan(v) for v in (*gyro, *accel, obj["temperature_c"])]
            n = int(obj["n"])
        except (KeyError, TypeError, ValueError, OverflowError) as error:
            where = f"{path}: /imu/trace at log_time {log_time}"
            raise McapReadError(f"{where}: missing or bad field ({type(error).__name__}: {error})") from error
        self.t_ns.append(log_time)
        self.gyro.extend(values[:3])
        self.accel.extend(values[3:6])
        self.temperature.append(values[6])
        self.n.append(n)

    def arrays(self) -> TraceArrays:
        t_ns = np.frombuffer(self.t_ns, dtype=np.int64)
        n = np.frombuffer(self.n, dtype=np.int64)
        # Time order; a second stored twice keeps its fuller mean.
        order = np.lexsort((-n, t_ns))
        keep = np.ones(order.size, dtype=bool)
        keep[1:] = t_ns[order][1:] != t_ns[order][:-1]
        selected = order[keep]
        return TraceArrays(
            t_ns[selected],
            np.frombuffer(self.gyro, dtype=np.float64).reshape(-1, 3)[selected],
            np.frombuffer(self.accel, dtype=np.float64).reshape(-1, 3)[selected],
            np.frombuffer(self.temperature, dtype=np.float64)[selected],
            n[selected],
        )


def _sorted_unique(imu: ImuArrays) -> ImuArrays:
    """Time order; a sample stored twice (same time and sequence number) is kept once."""
    order = np.lexsort((imu.seq, imu.t_ns))
    t_ns = imu.t_ns[order]
    seq = imu.seq[order]
    keep = np.ones(t_ns.shape[0], dtype=bool)
    keep[1:] = (t_ns[1:] != t_ns[:-1]) | (seq[1:] != seq[:-1])
    selected = order[keep]
    return ImuArrays(
        t_ns[keep], seq[keep], imu.gyro_dps[selected], imu.accel_g[selected], imu.temperature_c[selected]
    )


def _float_or_nan(value: Any) -> float:
    return float("nan") if value is None else float(value)


def _station_info(metadata: dict[str, str], source: str) -> StationInfo:
    try:
        return StationInfo(
            latitude_deg=float(metadata["latitude_deg"]),
            height_m=float(metadata["height_m"]),
            gravity_mps2=float(metadata["gravity_mps2"]),
        )
    except (KeyError, ValueError) as error:
        raise McapReadError(
            f"{source}: metadata 'station': latitude_deg, height_m and gravity_mps2 must be numbers ({error})"
        ) from error


def read_campaign_segments(
    data_dir: str | os.PathLike[str],
) -> tuple[StationInfo | None, dict[str, dict[str, str]], list[Segment]]:
    """Every segment of ``data_dir/*.mcap`` as the fitter's input, in start-time order.

    Returns the station (``None`` when no file carries ``station`` metadata), the metadata records by
    name (``station``, ``procedure``, …; the files must agree) and the segments.
    """
    imu = _ImuCollector()
    traces = _TraceCollector()
    table_t_ns = array("q")
    table_angle_deg = array("d")
    table_rate_dps = array("d")
    table_t_uncertainty_ns = array("q")
    records: dict[str, tuple[SegmentRecord, Path]] = {}
    metadata: dict[str, dict[str, str]] = {}
    metadata_source: dict[str, Path] = {}
    files = segment_files(data_dir)
    for path in files:
        with open(path, "rb") as stream:
            reader = _open_reader(path, stream)
            try:
                for record in reader.iter_metadata():
                    known = metadata.get(record.name)
                    if known is not None and known != record.metadata:
                        raise McapReadError(
                            f"{path}: metadata {record.name!r} differs from {metadata_source[record.name]}"
                        )
                    metadata[record.name] = dict(record.metadata)
                    metadata_source[record.name] = path
                for _schema, channel, message in reader.iter_messages(
                    topics=["/imu", "/imu/trace", "/table/state", "/campaign/segment"], log_time_order=False
                ):
                    obj = _decode(path, channel, message)
                    if channel.topic == "/imu":
                        imu.add(path, message.log_time, obj)
                    elif channel.topic == "/imu/trace":
                        traces.add(path, message.log_time, obj)
                    elif channel.topic == "/table/state":
                        try:
                            angle_deg = _float_or_nan(obj["angle_deg"])
                            rate_dps = _float_or_nan(obj["rate_dps"])
                            t_uncertainty_ns = int(obj.get("t_uncertainty_ns", 0))
                        except (KeyError, TypeError, ValueError) as error:
                            raise McapReadError(
                                f"{path}: /table/state at log_time {message.log_time}: angle_deg and "
                                f"rate_dps must be numbers or null, t_uncertainty_ns an integer ({error})"
                            ) from error
                        table_t_ns.append(message.log_time)
                        table_angle_deg.append(angle_deg)
                        table_rate_dps.append(rate_dps)
                        table_t_uncertainty_ns.append(t_uncertainty_ns)
                    else:
                        _add_record(records, path, message.log_time, obj)
            except McapError as error:
                raise McapReadError(f"{path}: damaged MCAP file: {error}") from error
    station = (
        _station_info(metadata["station"], str(metadata_source["station"])) if "station" in metadata else None
    )
    samples = _sorted_unique(imu.arrays())
    table = TableArrays(
        np.frombuffer(table_t_ns, dtype=np.int64),
        np.frombuffer(table_angle_deg, dtype=np.float64),
        np.frombuffer(table_rate_dps, dtype=np.float64),
        np.frombuffer(table_t_uncertainty_ns, dtype=np.int64),
    )
    ordered = sorted((record for record, _path in records.values()), key=lambda r: (r.start_ns, r.segment_id))
    trace = traces.arrays()
    segments = [
        Segment(
            record,
            samples.window(record.start_ns, record.end_ns),
            table_window(table, record),
            # Soaks and waits are recorded as one-second means only (docs/mcap-format.md).
            trace.window(record.start_ns, record.end_ns) if record.kind in TRACE_KINDS else TraceArrays(),
        )
        for record in ordered
    ]
    return station, metadata, segments


def _add_record(records: dict[str, tuple[SegmentRecord, Path]], path: Path, log_time: int, obj: Any) -> None:
    try:
        record = SegmentRecord.from_json(obj)
    except (KeyError, TypeError, ValueError) as error:
        raise McapReadError(
            f"{path}: /campaign/segment at log_time {log_time}: missing or bad field {error}"
        ) from error
    known = records.get(record.segment_id)
    if known is not None and known[0] != record:
        raise McapReadError(
            f"{path}: /campaign/segment {record.segment_id!r} differs from the one in {known[1]}"
        )
    records[record.segment_id] = (record, path)


def _iter_file(path: Path, topic: str) -> Iterator[tuple[int, Any]]:
    with open(path, "rb") as stream:
        reader = _open_reader(path, stream)
        try:
            for _schema, channel, message in reader.iter_messages(topics=[topic], log_time_order=True):
                yield message.log_time, _decode(path, channel, message)
        except McapError as error:
            raise McapReadError(f"{path}: damaged MCAP file: {error}") from error


def read_channel(path_or_dir: str | os.PathLike[str], topic: str) -> Iterator[tuple[int, Any]]:
    """``(log_time_ns, message)`` of one topic in log-time order, from a file or every ``*.mcap`` of a
    directory. JSON messages are decoded; ``/imu/raw`` messages are the bytes."""
    path = Path(path_or_dir)
    if path.is_dir():
        streams = [_iter_file(file, topic) for file in segment_files(path)]
        yield from heapq.merge(*streams, key=lambda item: item[0])
    else:
        yield from _iter_file(path, topic)


def read_channels(
    path_or_dir: str | os.PathLike[str], topics: Sequence[str]
) -> dict[str, list[tuple[int, Any]]]:
    """Like :func:`read_channel` for several topics at once: each file is read once (chunks hold every
    topic, so one pass per topic would decompress and parse the whole campaign again)."""
    path = Path(path_or_dir)
    files = segment_files(path) if path.is_dir() else [path]
    found: dict[str, list[tuple[int, Any]]] = {topic: [] for topic in topics}
    for file in files:
        with open(file, "rb") as stream:
            reader = _open_reader(file, stream)
            try:
                # In file order, sorted below: the reader's log-time merge costs more than one sort.
                messages = reader.iter_messages(topics=list(topics), log_time_order=False)
                for _schema, channel, message in messages:
                    found[channel.topic].append((message.log_time, _decode(file, channel, message)))
            except McapError as error:
                raise McapReadError(f"{file}: damaged MCAP file: {error}") from error
    for messages in found.values():
        messages.sort(key=lambda item: item[0])
    return found


class RecordCopier:
    """Copies the records of an MCAP file, as a linear reader yields them, onto a new writer: schemas and
    channels under the new writer's ids, messages, metadata and attachments as they are, a chunk's records
    one by one (its CRC checked). A channel naming a schema, or a message naming a channel, that ``source``
    has not defined before it raises McapReadError."""

    def __init__(self, writer: McapWriter, source: Path) -> None:
        self.writer = writer
        self.source = source
        self.schema_ids: dict[int, int] = {0: 0}
        self.channel_ids: dict[int, int] = {}
        self.messages_copied = 0

    def add(self, record: Any) -> None:
        if isinstance(record, Chunk):
            for inner in breakup_chunk(record, validate_crc=True):
                self.add(inner)
        elif isinstance(record, Schema):
            if record.id not in self.schema_ids:
                self.schema_ids[record.id] = self.writer.register_schema(
                    record.name, record.encoding, record.data
                )
        elif isinstance(record, Channel):
            if record.id not in self.channel_ids:
                self.channel_ids[record.id] = self.add_channel(record)
        elif isinstance(record, Message):
            self.add_message(record)
        elif isinstance(record, Metadata):
            self.writer.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            self.writer.add_attachment(
                record.create_time, record.log_time, record.name, record.media_type, record.data
            )

    def add_channel(self, record: Channel) -> int:
        """Register a channel of the source on the new writer; returns its id there."""
        if record.schema_id not in self.schema_ids:
            raise McapReadError(
                f"{self.source}: channel {record.topic} names unknown schema {record.schema_id}"
            )
        return self.writer.register_channel(
            record.topic, record.message_encoding, self.schema_ids[record.schema_id], dict(record.metadata)
        )

    def add_message(self, record: Message) -> None:
        channel_id = self.channel_ids.get(record.channel_id)
        if channel_id is None:
            raise McapReadError(f"{self.source}: message on unknown channel {record.channel_id}")
        self.writer.add_message(
            channel_id, record.log_time, record.data, record.publish_time, record.sequence
        )
        self.messages_copied += 1


class _CountingReader:
    """A read-only stream that knows how many bytes it has handed out."""

    def __init__(self, stream: IO[bytes]) -> None:
        self.stream = stream
        self.position = 0

    def read(self, size: int = -1) -> bytes:
        data = self.stream.read(size)
        self.position += len(data)
        return data


def recover_mcap(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> RecoveryReport:
    """Copy every message of a torn MCAP file's intact chunks into a new, complete file.

    Reads ``src`` linearly, keeps schemas, channels, metadata, attachments and the messages of every
    chunk that decodes and passes its CRC, and stops at the first damaged record. ``dst`` is always a
    valid MCAP file. Never raises on damaged input; ``error`` says what stopped the copy (``None``: the
    file was complete) and ``bytes_lost`` how much of ``src`` lay beyond the last intact record.
    """
    src_path = Path(src)
    size = src_path.stat().st_size
    error: str | None = None
    consumed = 0
    with open(src_path, "rb") as raw, open(dst, "wb") as out:
        writer = McapWriter(out)
        writer.start(profile="fogcal", library="fogcal recover")
        copier = RecordCopier(writer, src_path)
        counting = _CountingReader(raw)
        # No record can be longer than the file: a torn length field must not become a huge allocation.
        reader = StreamReader(counting, emit_chunks=True, validate_crcs=True, record_size_limit=size)  # type: ignore[arg-type]
        try:
            completed = False
            for record in reader.records:
                copier.add(record)
                consumed = counting.position
                if isinstance(record, Footer):
                    completed = True
            if completed:
                consumed = counting.position
        except Exception as failure:
            # A torn file fails in many ways (EndOfFile, struct.error, zstd errors, CRC mismatch, bad UTF-8,
            # MemoryError): each one only marks where the intact part ends.
            error = f"{type(failure).__name__} after byte {consumed} of {size}: {failure}".rstrip(": ")
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    return RecoveryReport(messages_kept=copier.messages_copied, bytes_lost=size - consumed, error=error)
