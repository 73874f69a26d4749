"""``fogcal fit`` and ``fogcal compensate``: a campaign refitted from its files, an MCAP file compensated.

:func:`refit_directory` needs only ``DIR/data/*.mcap`` (docs/mcap-format.md): the station comes from the
files' ``station`` metadata (or ``DIR/station.yaml``), each point's segments from their
``/campaign/segment`` records, and the fitter gets the same
:class:`~procedures.estimate.segment.Segment` objects the engine gave it in memory, so the points come
out identical. ``DIR/procedure.yaml`` and
``DIR/station.yaml``, when present, add their settings (fit options, validation points, temperature
model, acceptance limits, systematic budget); without them the defaults apply.

:func:`compensate_mcap` copies every record of a file and adds ``/imu/compensated`` in the ``/imu`` block
format, corrected with the calibration's temperature model at each sample's temperature.
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from drivers.config import ConfigError
from drivers.errors import UsageError
from drivers.station import Station, load_station
from orchestrator.campaign_dir import CampaignDir, write_atomic
from orchestrator.commands import (
    load_procedure_text,
    read_text,
    sha256_text,
    software_version,
    station_info,
)
from orchestrator.mcapio import McapReadError, RecordCopier, read_campaign_segments, segment_files
from orchestrator.mcapwriter import McapWriter
from orchestrator.outcome import Outcome
from procedures.estimate.fit import FitError, fit_point
from procedures.estimate.noise import noise_from_segments
from procedures.estimate.segment import TRACE_KINDS, Segment
from procedures.measure.plan import build_plan
from procedures.measure.schema import Procedure
from procedures.model.calibration import assemble_calibration
from procedures.model.calibration_json import Calibration
from procedures.model.compensate import Compensator
from procedures.settings import assembler_kwargs, fit_options

IMU_TOPIC = "/imu"
COMPENSATED_TOPIC = "/imu/compensated"
FITTED_KINDS = ("rate", "static")
UNKNOWN = "unknown"


def _optional_procedure(campaign_dir: Path) -> tuple[Procedure | None, str | None]:
    path = CampaignDir(campaign_dir).procedure
    if not path.is_file():
        return None, None
    text = read_text(path)
    return load_procedure_text(text, str(path)), text


def _optional_station(campaign_dir: Path) -> Station | None:
    path = CampaignDir(campaign_dir).station
    return load_station(path) if path.is_file() else None


def _validation_points(procedure: Procedure | None) -> set[int]:
    if procedure is None:
        return set()
    plan = build_plan(procedure)
    return {s.point for s in plan if s.kind == "fit" and s.validation and s.point is not None}


def _noise_record_s(procedure: Procedure | None) -> float | None:
    if procedure is None or procedure.noise_record is None:
        return None
    return procedure.noise_record.duration_min * 60.0


def _points(segments: Sequence[Segment]) -> dict[int, list[Segment]]:
    """The fitted segments of each point, in recording (start-time) order, as the engine hands them over."""
    by_point: dict[int, list[Segment]] = defaultdict(list)
    for segment in segments:
        # The long static record (Allan deviation) is not one of the point's fitted segments.
        is_noise = segment.record.segment_id.endswith("/noise")
        # Soak and settle traces feed the point's thermal-rate estimate (procedures.estimate.thermal_rate).
        used = segment.record.kind in FITTED_KINDS or segment.record.kind in TRACE_KINDS
        if segment.record.point >= 0 and used and not is_noise:
            by_point[segment.record.point].append(segment)
    # A point whose measurement never started (only its soak on disk) is no point to fit.
    measured = {i: s for i, s in by_point.items() if any(x.record.kind in FITTED_KINDS for x in s)}
    return dict(sorted(measured.items()))


def _setpoint_c(campaign_dir: Path, index: int, segments: Sequence[Segment]) -> float:
    setpoints = {s.record.setpoint_c for s in segments}
    if len(setpoints) != 1 or not all(math.isfinite(sp) for sp in setpoints):
        raise UsageError(
            f"{CampaignDir(campaign_dir).data}: point {index}: its segments name set points "
            f"{sorted(setpoints)} (one finite value allowed)"
        )
    return setpoints.pop()


def refit_directory(campaign_dir: Path) -> Calibration:
    """Fit every point of ``campaign_dir/data/*.mcap``, build the temperature model and write
    ``campaign_dir/calibration.json`` atomically; returns the calibration object.

    Bad input (no segment files, a torn or malformed file, no station) raises :class:`UsageError` or
    :class:`ConfigError`, each one line.
    """
    campaign_dir = Path(campaign_dir)
    files = CampaignDir(campaign_dir)
    data_dir = files.data
    if not segment_files(data_dir):
        raise UsageError(f"{campaign_dir}: no segment files ({data_dir}/*.mcap)")
    procedure, procedure_text = _optional_procedure(campaign_dir)
    station = _optional_station(campaign_dir)
    try:
        file_station, metadata, segments = read_campaign_segments(data_dir)
    except McapReadError as exc:
        raise UsageError(str(exc)) from None
    station_from_files = metadata.get("station", {})
    if file_station is None:
        if station is None:
            raise UsageError(
                f"{data_dir}: no file carries 'station' metadata, and there is no {files.station}"
            )
        file_station = station_info(station)
    points = _points(segments)
    if not points:
        raise UsageError(f"{data_dir}: no rate or static segment of any temperature point")
    validation = _validation_points(procedure)
    options = fit_options(procedure)
    fitted: list[dict[str, Any]] = []
    for index, point_segments in points.items():
        try:
            result = fit_point(
                point_segments,
                file_station,
                index=index,
                setpoint_c=_setpoint_c(campaign_dir, index, point_segments),
                validation=index in validation,
                options=options,
            )
        except FitError as exc:
            raise UsageError(f"{data_dir}: point {index}: {exc}") from None
        fitted.append(result.to_json())
    rate_text = metadata.get("station", {}).get("rate_hz")
    rate_hz = float(rate_text) if rate_text else (station.imu.rate_hz if station is not None else 0.0)
    try:
        calibration = assemble_calibration(
            fitted,
            imu=_imu_identity(station_from_files, station),
            station=file_station,
            procedure=_procedure_identity(metadata.get("procedure", {}), procedure, procedure_text),
            campaign={
                "start_ns": min(s.record.start_ns for s in segments),
                "end_ns": max(s.record.end_ns for s in segments),
            },
            software_version=software_version(),
            noise=noise_from_segments(segments, rate_hz, _noise_record_s(procedure)),
            **assembler_kwargs(procedure, station),
        )
    except ValueError as exc:
        # A point without one usable window has no temperature: the data, not the code, are at fault.
        raise UsageError(f"{data_dir}: {exc}") from None
    write_atomic(files.calibration, calibration.dumps())
    return calibration


def fit_campaign(campaign_dir: Path) -> Outcome:
    """``fogcal fit DIR``: :func:`refit_directory`, with the quality checks that failed."""
    calibration = refit_directory(campaign_dir)
    return Outcome.completed(
        campaign_dir, CampaignDir(campaign_dir).calibration, calibration.quality_failures()
    )


def _imu_identity(meta: Mapping[str, str], station: Station | None) -> dict[str, str]:
    model = meta.get("imu_model") or (station.imu.model if station is not None else UNKNOWN)
    serial = meta.get("imu_serial") or (station.imu.serial_number if station is not None else UNKNOWN)
    return {"model": model, "serial": serial}


def _procedure_identity(
    meta: Mapping[str, str], procedure: Procedure | None, procedure_text: str | None
) -> dict[str, str]:
    """What the files say was measured; the directory's procedure.yaml only where the files are silent."""
    name = meta.get("name") or (procedure.name if procedure is not None else UNKNOWN)
    sha256 = meta.get("sha256") or (sha256_text(procedure_text) if procedure_text is not None else UNKNOWN)
    return {"name": name, "sha256": sha256}


# -- compensation ----------------------------------------------------------------------------------------


def _load_compensator(path: Path) -> Compensator:
    calibration = Calibration.load(path)
    try:
        return Compensator.from_calibration(calibration)
    except ValueError as exc:
        raise ConfigError(path, None, "temperature_model", f"not a usable model ({exc})") from None


class _BlockCollector:
    """The ``/imu`` blocks of a file: where each message goes back, and its samples in flat arrays."""

    def __init__(self) -> None:
        self.messages: list[tuple[int, int, int, dict[str, Any]]] = []
        self.gyro: list[list[float]] = []
        self.accel: list[list[float]] = []
        self.temperature: list[float] = []

    def add(self, path: Path, message: Message) -> None:
        where = f"{path}: {IMU_TOPIC} at log_time {message.log_time}"
        try:
            block = orjson.loads(message.data)
            count = len(block["seq"])
            gyro, accel, temperature = block["gyro_dps"], block["accel_g"], block["temperature_c"]
            if not (len(gyro) == len(accel) == len(temperature) == count):
                raise ValueError("seq, gyro_dps, accel_g and temperature_c must have the same length")
            if (set(map(len, gyro)) | set(map(len, accel))) - {3}:
                raise ValueError("gyro_dps and accel_g must be [[x,y,z], …]")
            if not (isinstance(block["t0_ns"], int) and isinstance(block["period_ns"], int)):
                raise ValueError("t0_ns and period_ns must be integers")
        except (orjson.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise UsageError(f"{where}: missing or bad field ({type(exc).__name__}: {exc})") from None
        self.messages.append((message.log_time, message.publish_time, message.sequence, block))
        self.gyro.extend(gyro)
        self.accel.extend(accel)
        self.temperature.extend(temperature)

    def compensated(self, compensator: Compensator) -> list[tuple[int, int, int, bytes]]:
        """``(log_time, publish_time, sequence, payload)`` of every compensated block, in input order."""
        if not self.messages:
            return []
        # JSON null (a value the IMU did not deliver) stays null: NaN in, NaN out, written back as null.
        gyro = np.array(self.gyro, dtype=np.float64)
        accel = np.array(self.accel, dtype=np.float64)
        temperature = np.array(self.temperature, dtype=np.float64)
        gyro_in, accel_in = compensator.compensate(gyro, accel, temperature)
        payloads = []
        start = 0
        for log_time, publish_time, sequence, block in self.messages:
            stop = start + len(block["seq"])
            out = dict(block)
            out["gyro_dps"] = gyro_in[start:stop]
            out["accel_g"] = accel_in[start:stop]
            payload = orjson.dumps(out, option=orjson.OPT_SERIALIZE_NUMPY)
            payloads.append((log_time, publish_time, sequence, payload))
            start = stop
        return payloads


class _CompensatingCopier(RecordCopier):
    """Copies every record; an ``/imu`` channel gets a ``/imu/compensated`` twin on the same schema, and
    its blocks are kept for compensation."""

    def __init__(self, writer: McapWriter, source: Path) -> None:
        super().__init__(writer, source)
        self.imu_channels: set[int] = set()
        self.compensated_channel: int | None = None
        self.blocks = _BlockCollector()

    def add_channel(self, record: Channel) -> int:
        if record.topic == COMPENSATED_TOPIC:
            raise UsageError(f"{self.source}: already has a {COMPENSATED_TOPIC} channel")
        if record.topic == IMU_TOPIC and record.message_encoding != "json":
            raise UsageError(
                f"{self.source}: {IMU_TOPIC}: message encoding {record.message_encoding!r} (allowed: json)"
            )
        channel_id = super().add_channel(record)
        if record.topic == IMU_TOPIC:
            self.imu_channels.add(record.id)
            if self.compensated_channel is None:
                schema_id = self.schema_ids[record.schema_id]
                self.compensated_channel = self.writer.register_channel(
                    COMPENSATED_TOPIC, record.message_encoding, schema_id, dict(record.metadata)
                )
        return channel_id

    def add_message(self, record: Message) -> None:
        super().add_message(record)
        if record.channel_id in self.imu_channels:
            self.blocks.add(self.source, record)


def _check_complete(path: Path, stream: IO[bytes]) -> None:
    try:
        make_reader(stream).get_summary()
    except (McapError, ValueError, OSError) as exc:
        raise UsageError(
            f"{path}: not a complete MCAP file ({type(exc).__name__}: {exc}); "
            "recover it with orchestrator.mcapio.recover_mcap"
        ) from None
    stream.seek(0)


def compensate_mcap(calibration_path: Path, input_path: Path, output_path: Path) -> int:
    """Copy ``input_path`` to ``output_path`` with ``/imu/compensated`` added; returns the number of
    compensated samples. The output appears complete or not at all; the input is only read."""
    calibration_path, input_path, output_path = Path(calibration_path), Path(input_path), Path(output_path)
    if output_path.resolve() == input_path.resolve():
        raise UsageError(f"{output_path}: the output must not be the input file")
    compensator = _load_compensator(calibration_path)
    tmp_path = output_path.with_name(output_path.name + ".part")
    try:
        with open(input_path, "rb") as source:
            _check_complete(input_path, source)
            try:
                out = open(tmp_path, "wb")  # noqa: SIM115 - closed below, removed on failure
            except OSError as exc:
                raise UsageError(f"{output_path}: cannot write ({exc.strerror})") from None
            with out:
                writer = McapWriter(out)
                writer.start(profile="fogcal", library="fogcal compensate")
                copier = _CompensatingCopier(writer, input_path)
                try:
                    for record in StreamReader(source, emit_chunks=True, validate_crcs=True).records:
                        copier.add(record)
                except McapError as exc:
                    raise UsageError(f"{input_path}: damaged MCAP file: {exc}") from None
                except McapReadError as exc:
                    raise UsageError(str(exc)) from None
                compensated = copier.blocks.compensated(compensator)
                if copier.compensated_channel is None:
                    raise UsageError(f"{input_path}: no {IMU_TOPIC} channel to compensate")
                for log_time, publish_time, sequence, payload in compensated:
                    writer.add_message(copier.compensated_channel, log_time, payload, publish_time, sequence)
                writer.finish()
                out.flush()
                os.fsync(out.fileno())
        os.replace(tmp_path, output_path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return len(copier.blocks.temperature)
