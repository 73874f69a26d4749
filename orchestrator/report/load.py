"""Reading the campaign directory for the report (docs/report.md): ``calibration.json``, ``procedure.yaml``,
``station.yaml``, ``journal.sqlite``, ``data/*.mcap`` and, for a dry-run, ``truth.yaml`` and
``truth_at_points.json``. A missing or unreadable input is named in ``notes``, never raised."""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel

from drivers.config import ConfigError, validate_data
from orchestrator.campaign_dir import CampaignDir
from orchestrator.journal import Event, Journal, JournalError, StepRow
from orchestrator.mcapio import McapReadError, read_channel, read_channels, segment_files
from orchestrator.report.format import NS_PER_S, is_number
from procedures.estimate.noise import NoiseResult, analyse_noise
from procedures.model.calibration_json import CALIBRATION_FORMAT, Calibration

TRUTH_AT_POINTS_FORMAT = "fogcal-truth-at-points/1"
_NOISE_SEGMENT = re.compile(r"/noise(/attempt\d+)?$")


@dataclass
class Series:
    """Time series for the timeline, times in ns on the campaign clock."""

    t_ns: list[int] = field(default_factory=list)
    values: list[float] = field(default_factory=list)

    def add(self, t_ns: int, value: Any) -> None:
        if is_number(value):
            self.t_ns.append(int(t_ns))
            self.values.append(float(value))


def by_family(families: BaseModel, family: str) -> Any:
    """The entry for ``family`` ("gyro.bias_dph") of one of calibration.json's per-family objects,
    whose fields carry the family names as their aliases."""
    for name, info in type(families).model_fields.items():
        if info.alias == family:
            return getattr(families, name)
    raise KeyError(family)


@dataclass
class ReportData:
    """Everything the report reads, with ``notes`` naming every input that was missing or unreadable."""

    campaign: CampaignDir
    notes: list[str] = field(default_factory=list)
    calibration: Calibration | None = None
    procedure: dict[str, Any] | None = None
    procedure_sha256: str | None = None
    station: dict[str, Any] | None = None
    station_sha256: str | None = None
    meta: dict[str, Any] | None = None
    events: list[Event] = field(default_factory=list)
    journal_points: list[dict[str, Any]] = field(default_factory=list)
    journal_span: tuple[int, int] | None = None
    steps_total: int = 0
    steps_done: int = 0
    steps: list[StepRow] = field(default_factory=list)
    truth: dict[str, Any] | None = None
    truth_points: dict[int, dict[str, Any]] = field(default_factory=dict)
    segments: list[dict[str, Any]] = field(default_factory=list)
    operator_messages: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    chamber_air: Series = field(default_factory=Series)
    chamber_setpoint: Series = field(default_factory=Series)
    imu_temperature: Series = field(default_factory=Series)
    table_rate: Series = field(default_factory=Series)
    noise_record: dict[str, Any] | None = None
    noise_result: NoiseResult | None = None
    files_complete: int = 0
    files_incomplete: list[str] = field(default_factory=list)
    files_superseded: list[str] = field(default_factory=list)

    @property
    def dry_run(self) -> bool:
        return bool(self.meta and self.meta.get("dry_run")) or self.truth is not None

    @property
    def points(self) -> list[dict[str, Any]]:
        """The points to report: calibration.json's, or (campaign not finished) the journal's."""
        if self.calibration is not None:
            return [point.model_dump(by_alias=True) for point in self.calibration.points]
        return self.journal_points


def _read_text(data: ReportData, path: Path, why: str) -> str | None:
    if not path.is_file():
        data.notes.append(f"{path.name}: not in the campaign directory ({why})")
        return None
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        data.notes.append(f"{path.name}: cannot be read: {error}")
        return None


def _read_yaml(data: ReportData, path: Path, why: str) -> tuple[dict[str, Any] | None, str | None]:
    text = _read_text(data, path, why)
    if text is None:
        return None, None
    try:
        obj = yaml.safe_load(text)
    except (yaml.YAMLError, ValueError, OverflowError) as error:
        # ValueError: a scalar PyYAML resolves but cannot build ("0b_", "2026-13-01").
        data.notes.append(f"{path.name}: not valid YAML: {str(error).splitlines()[0]}")
        return None, text
    if not isinstance(obj, dict):
        data.notes.append(f"{path.name}: expected a mapping at the top level")
        return None, text
    return obj, text


def _read_json(data: ReportData, path: Path, fmt: str, why: str) -> dict[str, Any] | None:
    text = _read_text(data, path, why)
    if text is None:
        return None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as error:
        data.notes.append(f"{path.name}: not valid JSON: {error}")
        return None
    if not isinstance(obj, dict) or obj.get("format") != fmt:
        found = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        data.notes.append(f"{path.name}: format {found!r}, this report reads {fmt!r}")
        return None
    return obj


def _sha256(text: str | None) -> str | None:
    return None if text is None else hashlib.sha256(text.encode("utf-8")).hexdigest()


def _load_journal(data: ReportData) -> None:
    try:
        journal = Journal.open(data.campaign.root)
    except JournalError as error:
        data.notes.append(f"{data.campaign.journal.name}: {error}")
        return
    with journal:
        data.meta = journal.meta()
        data.events = journal.events()
        data.journal_points = [point for _index, point in journal.points()]
        data.journal_span = journal.campaign_span()
        steps = journal.steps()
        data.steps = steps
        data.steps_total = len(steps)
        data.steps_done = sum(1 for step in steps if step.state == "done")


def _load_recordings(data: ReportData) -> None:
    data_dir = data.campaign.data
    data.files_complete = len(segment_files(data_dir)) if data_dir.is_dir() else 0
    for folder, target in (
        (data.campaign.incomplete, data.files_incomplete),
        (data.campaign.superseded, data.files_superseded),
    ):
        if folder.is_dir():
            target.extend(sorted(p.name for p in folder.iterdir() if p.is_file()))
    if data.files_complete == 0:
        data.notes.append(f"{data_dir.name}/: no completed segment files (nothing was recorded yet)")
        return
    try:
        channels = read_channels(
            data_dir, ["/campaign/segment", "/chamber/state", "/table/state", "/operator", "/imu/trace"]
        )
        data.segments = [obj for _t_ns, obj in channels["/campaign/segment"] if isinstance(obj, dict)]
        for t_ns, obj in channels["/chamber/state"]:
            data.chamber_air.add(t_ns, obj.get("air_c"))
            data.chamber_setpoint.add(t_ns, obj.get("setpoint_c"))
        for t_ns, obj in channels["/table/state"]:
            data.table_rate.add(t_ns, obj.get("rate_dps"))
        data.operator_messages = list(channels["/operator"])
        # Every segment, at full rate or not, carries the 1 Hz trace: the IMU temperature is there.
        for t_ns, obj in channels["/imu/trace"]:
            data.imu_temperature.add(t_ns, obj.get("temperature_c"))
        noise = next((s for s in data.segments if _NOISE_SEGMENT.search(str(s.get("segment_id", "")))), None)
        if noise is not None:
            _load_noise_record(data, data.campaign.segment(str(noise["segment_id"])), noise)
    except McapReadError as error:
        data.notes.append(f"{data_dir.name}/: {error}")


def _load_noise_record(data: ReportData, path: Path, noise: dict[str, Any]) -> None:
    """The long static record's samples, from its own segment file, and their Allan deviation."""
    gyro: list[Any] = []
    accel: list[Any] = []
    period_ns = 0
    if path.is_file():
        for t_ns, block in read_channel(path, "/imu"):
            if int(noise["start_ns"]) <= t_ns <= int(noise["end_ns"]):
                gyro.extend(block["gyro_dps"])
                accel.extend(block["accel_g"])
                period_ns = int(block.get("period_ns") or period_ns)
    data.noise_record = noise
    if period_ns <= 0 or len(gyro) < 1000:
        data.notes.append(f"{noise['segment_id']}: too few samples ({len(gyro)}) for an Allan deviation")
        return
    gyro_array = np.asarray(gyro, dtype=np.float64)
    accel_array = np.asarray(accel, dtype=np.float64)
    if not (np.isfinite(gyro_array).all() and np.isfinite(accel_array).all()):
        data.notes.append(f"{noise['segment_id']}: the record holds null samples; no Allan deviation")
        return
    data.noise_result = analyse_noise(gyro_array, accel_array, NS_PER_S / period_ns)


def load_campaign(campaign_dir: str | Path) -> ReportData:
    """Read every input the report uses; never raises for a missing or unreadable one (see ``notes``)."""
    data = ReportData(CampaignDir(campaign_dir))
    calibration = _read_json(
        data,
        data.campaign.calibration,
        CALIBRATION_FORMAT,
        "the campaign has not finished, or fogcal fit was not run",
    )
    if calibration is not None:
        try:
            data.calibration = validate_data(Calibration, calibration, data.campaign.calibration.name)
        except ConfigError as error:
            data.notes.append(str(error))
    data.procedure, procedure_text = _read_yaml(data, data.campaign.procedure, "the procedure as used")
    data.procedure_sha256 = _sha256(procedure_text)
    data.station, station_text = _read_yaml(data, data.campaign.station, "the station as used")
    data.station_sha256 = _sha256(station_text)
    _load_journal(data)
    if data.meta is not None and data.meta.get("dry_run"):
        data.truth, _ = _read_yaml(data, data.campaign.truth, "a dry-run writes the truth it simulated")
        truth_points = _read_json(
            data,
            data.campaign.truth_at_points,
            TRUTH_AT_POINTS_FORMAT,
            "written when a dry-run stops or completes",
        )
        for point in (truth_points or {}).get("points") or []:
            if isinstance(point, dict) and isinstance(point.get("index"), int):
                data.truth_points[point["index"]] = point
    _load_recordings(data)
    return data


def element_value(values: Any, index: tuple[int, ...]) -> float | None:
    item = values
    for i in index:
        if not isinstance(item, list) or i >= len(item):
            return None
        item = item[i]
    return float(item) if is_number(item) else None


def family_value(
    point: Mapping[str, Any], family: str, index: tuple[int, ...], where: str = ""
) -> float | None:
    """``point[where][sensor][key][index]`` (``where`` = "", "sigma" or "expanded_uncertainty_k2")."""
    container: Any = point.get(where) if where else point
    if family == "lever_arm_m":
        return element_value((container or {}).get("lever_arm_m"), index)
    sensor, key = family.split(".")
    return element_value(((container or {}).get(sensor) or {}).get(key), index)
