"""The campaign engine: executes a plan's steps through the drivers, records, fits (docs/faults.md).

One coroutine drives the campaign; periodic work (table and chamber polls, the table heartbeat) is
registered on the clock so that a dry-run on the virtual clock is reproducible. Every step is journaled:
``running`` before it starts, ``done`` only after its MCAP file is finished and fsynced, so a kill at any
instant loses at most the step in progress, which a resume runs again from its start.

Safety rules, in the order the engine applies them:

- before every flip prompt the table is stopped, returned to angle 0 (a cabled IMU unwinds) and disabled;
  it is enabled again only once the accelerometers confirm the pose;
- every abort path (Ctrl-C, SIGTERM, a device fault, an exception) stops the table under control, puts the
  chamber in the station's safe state, closes or sets aside the open file and leaves the journal consistent;
- a soak that does not converge, or a segment that keeps losing frames, pauses the campaign: never a silent
  continuation with bad data.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import functools
import logging
import math
import multiprocessing
import os
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.chamber import Chamber, ChamberState
from drivers.clock import NS_PER_S, Clock, Timer
from drivers.errors import Resumable
from drivers.imu import ImuBlock, ImuSource
from drivers.modbus import ModbusError
from drivers.operator import Operator, OperatorError, OperatorResponse, PoseRequest
from drivers.station import Station
from drivers.table import RateTable, TableControllerFrozen, TableError, TableFault, TableState
from orchestrator.campaign_dir import (
    INCOMPLETE_DIR,
    CampaignDir,
    is_segment_file,
    move_aside,
    write_atomic,
)
from orchestrator.journal import Journal, JournalError
from orchestrator.mcapio import read_campaign_segments
from orchestrator.recorder import RecorderError, SegmentSink, SegmentWriter
from orchestrator.recorder_process import RecorderProcess
from orchestrator.soak import (
    SoakCriteria,
    SoakMonitor,
    SoakState,
    SoakStatus,
    adaptive_criteria,
    slope_is_resolvable,
)
from orchestrator.summary import write_summary
from orchestrator.view import View
from procedures.estimate.earth import pose_from_up
from procedures.estimate.fit import PointResult, fit_point
from procedures.estimate.noise import noise_from_segments
from procedures.estimate.segment import (
    TRACE_KINDS,
    ImuArrays,
    Segment,
    SegmentRecord,
    StationInfo,
    TableArrays,
    TraceArrays,
)
from procedures.measure.plan import Step
from procedures.measure.schema import Procedure
from procedures.model.calibration import assemble_calibration
from procedures.model.calibration_json import Calibration
from procedures.settings import assembler_kwargs, fit_options

log = logging.getLogger("fogcal.engine")

POSE_CHECK_S = 2.0
MAX_POSE_ATTEMPTS = 5
AT_RATE_TIMEOUT_S = 120.0
TURN_TIMEOUT_FACTOR = 1.5
MIN_TAIL_LOOK_S = 1.0
MOVE_TIMEOUT_S = 300.0
STOP_TIMEOUT_S = 120.0
CHAMBER_POLL_DURING_SEGMENTS_S = 10.0
# A unit of several that sends less than this fraction of its rate over a recording has lost its link.
SILENT_FRACTION = 0.5


class CampaignStopped(Resumable):
    """The campaign stopped in a resumable state (exit code 3); the message says why, on one line."""


class DeviceFault(CampaignStopped):
    """A device reported a fault (chamber alarm, table fault or e-stop) or stopped answering."""


class RecordingFailed(CampaignStopped):
    """A segment file or the journal could not be written (disk full, read-only, removed)."""


class OperatorStopped(CampaignStopped):
    """The operator chose to stop at a prompt: not a pause to wait at, the person already answered."""


@dataclass(frozen=True)
class EngineTiming:
    """How often a long wait looks up (progress, timeouts, a soak's criteria; polls wake it for what it
    waits for), and ``tail_looks_s``: how long before a recording's expected end its last looks end
    (:func:`look_before_end_s`). The default is the lab's; a dry-run's simulated lab injects its own."""

    check_s: float = 1.0
    tail_looks_s: tuple[float, ...] = ()


LAB_TIMING = EngineTiming()


@dataclass
class EngineResult:
    completed: bool
    quality_pass: bool
    failures: list[str] = field(default_factory=list)
    calibration_path: Path | None = None


@dataclass
class Devices:
    chamber: Chamber
    table: RateTable
    imu: ImuSource
    operator: Operator
    clock: Clock
    # Every unit's stream, in the station's order (``imu`` is the first); empty: ``imu`` alone.
    units: tuple[ImuSource, ...] = ()

    def __post_init__(self) -> None:
        if not self.units:
            self.units = (self.imu,)


class _TraceBins:
    """One-second averages of the IMU stream, for soak files and the soak criteria."""

    def __init__(self) -> None:
        self._second: int | None = None
        self._sum_gyro = np.zeros(3)
        self._sum_accel = np.zeros(3)
        self._sum_temp = 0.0
        self._n = 0

    def add(self, block: ImuBlock) -> list[tuple[int, np.ndarray, np.ndarray, float, int]]:
        """Add a block; return the seconds it completed as (t_ns, gyro, accel, temperature, n)."""
        done: list[tuple[int, np.ndarray, np.ndarray, float, int]] = []
        if len(block) == 0:
            return done
        seconds = block.t_ns // NS_PER_S
        boundaries = np.flatnonzero(np.diff(seconds)) + 1
        starts = np.concatenate(([0], boundaries)).tolist()
        ends = [*starts[1:], len(block)]
        whole = range(1, len(starts) - 1)
        lengths = {ends[i] - starts[i] for i in whole}
        if len(lengths) == 1:
            # A minute of samples in one block (a dry-run's soak): its whole seconds at once, summed in the
            # same order as one second at a time (a reshape keeps each second's sum as it was).
            (length,) = lengths
            lo, hi = starts[1], ends[-2]
            self._add_run(block, seconds, starts[0], ends[0], done)
            done.append(self._emit())
            gyro = block.gyro_dps[lo:hi].reshape(-1, length, 3).sum(axis=1) / length
            accel = block.accel_g[lo:hi].reshape(-1, length, 3).sum(axis=1) / length
            temps = (block.temperature_c[lo:hi].reshape(-1, length).sum(axis=1) / length).tolist()
            firsts = seconds[lo:hi:length].tolist()
            done.extend(
                (second * NS_PER_S, gyro[k], accel[k], temps[k], length) for k, second in enumerate(firsts)
            )
            self._add_run(block, seconds, starts[-1], ends[-1], done)
            return done
        for lo, hi in zip(starts, ends, strict=True):
            self._add_run(block, seconds, lo, hi, done)
        return done

    def _add_run(
        self,
        block: ImuBlock,
        seconds: np.ndarray,
        lo: int,
        hi: int,
        done: list[tuple[int, np.ndarray, np.ndarray, float, int]],
    ) -> None:
        """Samples ``lo:hi`` of ``block``, all in one second."""
        second = int(seconds[lo])
        if self._second is not None and second != self._second and self._n:
            done.append(self._emit())
        self._second = second
        self._sum_gyro += block.gyro_dps[lo:hi].sum(axis=0)
        self._sum_accel += block.accel_g[lo:hi].sum(axis=0)
        self._sum_temp += float(block.temperature_c[lo:hi].sum())
        self._n += hi - lo

    def _emit(self) -> tuple[int, np.ndarray, np.ndarray, float, int]:
        assert self._second is not None
        n = self._n
        out = (
            self._second * NS_PER_S,
            self._sum_gyro / n,
            self._sum_accel / n,
            self._sum_temp / n,
            n,
        )
        self._sum_gyro = np.zeros(3)
        self._sum_accel = np.zeros(3)
        self._sum_temp = 0.0
        self._n = 0
        return out


@dataclass(frozen=True)
class UnitLink:
    """Where a unit of a several-unit campaign goes: its stream, its own campaign directory
    (``DIR/units/<serial>``, docs/campaign-directory.md) and that directory's journal."""

    imu: ImuSource
    directory: Path
    journal: Journal


@dataclass
class _Unit:
    """One unit under test: its stream, its directory and journal, what it recorded of the point being
    measured. A one-unit campaign's unit is the campaign itself (its directory and journal)."""

    serial: str
    imu: ImuSource
    dir: CampaignDir
    journal: Journal
    station_meta: dict[str, str]
    rate_hz: float
    recent: deque[ImuBlock] = field(default_factory=lambda: deque(maxlen=64))
    segments: dict[str, Segment] = field(default_factory=dict)
    traces: dict[str, Segment] = field(default_factory=dict)
    recorder: RecorderProcess | None = None
    # Why the unit dropped out of this run (its link lost, its frames lost): the others go on without it.
    failure: str | None = None


@dataclass
class _Channel:
    """One unit's file of the step being recorded and what feeds it."""

    unit: _Unit
    writer: SegmentSink
    traces: _TraceBins = field(default_factory=_TraceBins)
    # The one-second means of a soak or settle, kept for the point's thermal-rate estimate.
    trace_rows: list[tuple[int, np.ndarray, np.ndarray, float, int]] = field(default_factory=list)
    frames0: int = 0
    rejected0: int = 0
    lost0: int = 0


@dataclass
class _Recording:
    """The step being recorded: each unit's file, and what the units share."""

    step: Step
    channels: list[_Channel]
    start_ns: int
    kind: str
    full_rate: bool
    soak: SoakMonitor | None = None
    retries0: int = 0
    reconnects0: int = 0
    failed: bool = False
    # The channel of each recorded unit, by the unit's index in the station.
    by_unit: dict[int, _Channel] = field(default_factory=dict)


class Engine:
    """Runs (or resumes) one campaign in ``campaign_dir`` with the given devices."""

    def __init__(
        self,
        *,
        procedure: Procedure,
        station: Station,
        station_info: StationInfo,
        plan: Sequence[Step],
        devices: Devices,
        campaign_dir: Path,
        journal: Journal,
        view: View,
        procedure_sha256: str,
        station_sha256: str,
        software_version: str,
        retries_counter: Callable[[], int] = lambda: 0,
        reconnects_counter: Callable[[], int] = lambda: 0,
        record_raw: bool = True,
        on_step: Callable[[Step], None] | None = None,
        timing: EngineTiming = LAB_TIMING,
        units: Sequence[UnitLink] = (),
    ) -> None:
        """``units``: with several units (``station.imus``), where each goes, in the station's order; the
        campaign's own ``journal`` then holds the shared steps and events. Without, the station's one
        unit is ``devices.imu``, recorded in the campaign directory itself."""
        self.procedure = procedure
        self.station = station
        self.station_info = station_info
        self.plan = list(plan)
        self.devices = devices
        self.clock = devices.clock
        self.dir = CampaignDir(campaign_dir)
        self.journal = journal
        self.view = view
        self.procedure_sha256 = procedure_sha256
        self.station_sha256 = station_sha256
        self.software_version = software_version
        self._retries_counter = retries_counter
        self._reconnects_counter = reconnects_counter
        self._record_raw = record_raw
        self._on_step = on_step
        self._recording: _Recording | None = None
        self._fault: CampaignStopped | None = None
        self._wake = asyncio.Event()
        self._stop_requested: str | None = None
        self._table_condition: Callable[[TableState], bool] | None = None
        self._table_polls = 0
        self._check_s = timing.check_s
        self._tail_looks_s = timing.tail_looks_s
        self._pose: str | None = None
        self._pose_verified = False
        self._table_timer: Timer | None = None
        self._chamber_timer: Timer | None = None
        self._last_chamber: ChamberState | None = None
        self._last_table: TableState | None = None
        self._needs_resoak = False
        links = units or (UnitLink(devices.imu, campaign_dir, journal),)
        if len(links) != len(station.units):
            raise ValueError(f"{len(links)} unit links for a station of {len(station.units)} units")
        self.units = [
            _Unit(
                section.serial_number,
                link.imu,
                CampaignDir(link.directory),
                link.journal,
                {
                    "latitude_deg": repr(station_info.latitude_deg),
                    "height_m": repr(station_info.height_m),
                    "gravity_mps2": repr(station_info.gravity_mps2),
                    "imu_model": section.model,
                    "imu_serial": section.serial_number,
                    "rate_hz": repr(float(section.rate_hz)),
                    "frame_layout": section.frame_layout,
                },
                float(section.rate_hz),
            )
            for link, section in zip(links, station.units, strict=True)
        ]
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._procedure_meta = {"name": procedure.name, "sha256": procedure_sha256}
        for k, unit in enumerate(self.units):
            unit.imu.add_listener(functools.partial(self._on_imu_block, k))
            unit.imu.add_raw_listener(functools.partial(self._on_imu_raw, k))

    # -- the IMU stream ---------------------------------------------------------------------------

    @property
    def _several(self) -> bool:
        return len(self.units) > 1

    @property
    def _active(self) -> list[_Unit]:
        """The units still measured in this run."""
        return [unit for unit in self.units if unit.failure is None]

    @property
    def _journals(self) -> list[Journal]:
        """The journals a step is marked in: each active unit's when they are apart, the campaign's last,
        so that a step the campaign's journal has done is done in every active unit's."""
        return [*(u.journal for u in self._active if u.journal is not self.journal), self.journal]

    def _fail_unit(self, unit: _Unit, reason: str) -> None:
        """Take ``unit`` out of the campaign: the others go on; ``fogcal resume DIR --unit SERIAL``
        measures what it missed. Without a unit left the campaign stops."""
        unit.failure = reason
        log.warning("unit %s failed: %s", unit.serial, reason)
        self.journal.log_event(self.clock.now_ns(), "fault", {"unit": unit.serial, "message": reason})
        self.view.message(f"unit {unit.serial} failed: {reason}; the other units go on")
        if not self._active:
            raise CampaignStopped(f"every unit failed; the last: unit {unit.serial}: {reason}")

    def _on_imu_block(self, k: int, block: ImuBlock) -> None:
        self.units[k].recent.append(block)
        rec = self._recording
        if rec is None or rec.failed:
            return
        channel = rec.by_unit.get(k)
        if channel is None:
            return
        try:
            if rec.full_rate:
                channel.writer.write_imu(block)
            for t_ns, gyro, accel, temp_c, n in channel.traces.add(block):
                channel.writer.write_trace(t_ns, gyro, accel, temp_c, n)
                if not rec.full_rate:
                    channel.trace_rows.append((t_ns, gyro, accel, temp_c, n))
                # The units share the chamber: the first unit's temperature judges the soak.
                if rec.soak is not None and k == 0:
                    rec.soak.add_imu_temperature(t_ns, temp_c)
        except RecorderError as exc:
            self._recording_failed(rec, exc)

    def _on_imu_raw(self, k: int, data: bytes) -> None:
        rec = self._recording
        channel = rec.by_unit.get(k) if rec is not None else None
        if rec is not None and channel is not None and rec.full_rate and self._record_raw:
            self._record(rec, channel.writer.write_raw, self.clock.now_ns(), data)

    def _record_all(self, rec: _Recording | None, method: str, *args: Any) -> None:
        """One write of what the units share (table, chamber, operator) to every unit's file."""
        if rec is None:
            return
        for channel in rec.channels:
            self._record(rec, getattr(channel.writer, method), *args)

    def _record(self, rec: _Recording | None, write: Callable[..., None], *args: Any) -> None:
        """One write to the segment file being recorded, unless there is none or it already failed."""
        if rec is None or rec.failed:
            return
        try:
            write(*args)
        except RecorderError as exc:
            self._recording_failed(rec, exc)

    def _recording_failed(self, rec: _Recording, exc: RecorderError) -> None:
        # Raised in a listener or a poll, the error would end the IMU stream or the poll timer; kept
        # as a fault, the engine stops at its next wait with the hardware still answering.
        rec.failed = True
        self._set_fault(RecordingFailed(f"recording failed: {exc}"))

    # -- periodic polls -----------------------------------------------------------------------------

    async def _poll_table(self) -> None:
        try:
            state = await self.devices.table.read_state()
        except TableControllerFrozen as exc:
            self._set_fault(DeviceFault(str(exc)))
            return
        except Exception as exc:
            self._set_fault(DeviceFault(f"rate table stopped answering: {exc}"))
            return
        self._last_table = state
        self._table_polls += 1
        rec = self._recording
        if rec is not None:
            self._record_all(
                rec,
                "write_table_state",
                state.t_ns,
                state.angle_deg,
                state.rate_dps,
                state.status,
                state.fault,
                state.t_uncertainty_ns,
            )
        if state.estop or state.faulted:
            estop = " (e-stop)" if state.estop else ""
            self._set_fault(DeviceFault(f"rate table fault {_fault_name(state.fault)}{estop}"))
        if self._table_condition is not None and self._table_condition(state):
            self._wake.set()

    async def _poll_chamber(self) -> None:
        try:
            state = await self.devices.chamber.read_state()
        except Exception as exc:
            self._set_fault(DeviceFault(f"chamber stopped answering: {exc}"))
            return
        self._last_chamber = state
        rec = self._recording
        if rec is not None and not rec.failed:
            self._record_all(
                rec, "write_chamber_state", state.t_ns, state.air_c, state.setpoint_c, state.mode, state.alarm
            )
            if rec.soak is not None:
                rec.soak.add_chamber(state.t_ns, state.air_c, state.setpoint_c)
        if state.alarm:
            self._set_fault(DeviceFault(f"chamber alarm {state.alarm}"))
        recent = self.units[0].recent
        self.view.chamber(state, recent[-1].temperature_c[-1] if recent else None)

    def _start_table_polling(self) -> None:
        if self._table_timer is None:
            self._table_timer = self.clock.every(
                self.station.table.poll_period_s, self._poll_table, name="table"
            )

    def _stop_table_polling(self) -> None:
        if self._table_timer is not None:
            self._table_timer.cancel()
            self._table_timer = None

    def request_stop(self, reason: str) -> None:
        """Ctrl-C or SIGTERM: the campaign stops at the next wait, even if the task's cancellation was
        lost (Python 3.11's ``asyncio.wait_for`` swallows one that races a reply: pymodbus waits so)."""
        self._stop_requested = reason
        self._wake.set()

    def request_pause(self, reason: str) -> None:
        """A person asked for a pause (the web console): at the next wait the campaign stops safely, as at
        any pause, and the runner waits for that person to go on or stop."""
        self._set_fault(CampaignStopped(reason))

    @property
    def last_table(self) -> TableState | None:
        """The table's latest poll (the web console shows it)."""
        return self._last_table

    def _set_fault(self, fault: CampaignStopped) -> None:
        # The first fault is the one reported; it also ends the engine's current wait.
        if self._fault is None:
            self._fault = fault
        self._wake.set()

    async def _wait(self, seconds: float) -> None:
        """Sleep on the campaign clock, then surface any fault the polls saw. A fault, or a table poll
        meeting the condition of :meth:`_wait_for_table`, ends the sleep early."""
        self._raise_on_fault()
        self._wake.clear()
        await self.clock.sleep(seconds, wake=self._wake)
        self._raise_on_fault()

    async def _wait_for_table(
        self,
        condition: Callable[[TableState], bool],
        timeout_s: float | None,
        what: str,
        *,
        progress: Callable[[TableState], float] | None = None,
        remaining_s: Callable[[TableState], float] | None = None,
    ) -> TableState:
        """Wait until a table poll taken from now on meets ``condition`` (the table is polled at its
        period meanwhile; the engine wakes on that poll); DeviceFault ``what`` after ``timeout_s``.
        ``remaining_s``: how long the wait is still expected to last, from the last poll."""
        polled_here = self._table_timer is None
        self._start_table_polling()
        self._table_condition = condition
        start_ns = self.clock.now_ns()
        first_poll = self._table_polls + 1
        try:
            while True:
                state = self._last_table
                if state is not None and self._table_polls >= first_poll:
                    if condition(state):
                        return state
                    if progress is not None:
                        self.view.progress(progress(state))
                elapsed_s = (self.clock.now_ns() - start_ns) / NS_PER_S
                if timeout_s is not None and elapsed_s > timeout_s:
                    raise DeviceFault(what)
                wait_s = self._check_s if timeout_s is None else min(self._check_s, timeout_s - elapsed_s)
                if remaining_s is not None and state is not None:
                    wait_s = look_before_end_s(wait_s, remaining_s(state), self._tail_looks_s)
                await self._wait(max(wait_s, self.station.table.poll_period_s))
        finally:
            self._table_condition = None
            if polled_here:
                self._stop_table_polling()

    def _raise_on_fault(self) -> None:
        if self._stop_requested is not None:
            raise asyncio.CancelledError(self._stop_requested)
        if self._fault is not None:
            fault, self._fault = self._fault, None
            raise fault

    # -- recording ----------------------------------------------------------------------------------

    def _begin(
        self,
        step: Step,
        kind: str,
        *,
        full_rate: bool,
        soak: SoakMonitor | None = None,
        segment_id: str | None = None,
        announce: bool = True,
    ) -> _Recording:
        """Journal the step as running and open its file. ``segment_id`` names a segment that is not a
        plan step (a resumed soak, a pose check), journaled and recorded under its own id."""
        recorded = step if segment_id is None else replace(step, id=segment_id)
        now_ns = self.clock.now_ns()
        if self._several:
            self.journal.mark_running(recorded.id, now_ns)
        channels = []
        for unit in self._active:
            attempts = unit.journal.mark_running(recorded.id, now_ns)
            name = recorded.id if attempts <= 1 else f"{recorded.id}/attempt{attempts}"
            assert unit.recorder is not None, "segments are recorded only while the engine runs"
            writer = unit.recorder.open(
                unit.dir.segment(name), station_meta=unit.station_meta, procedure_meta=self._procedure_meta
            )
            counters = unit.imu.counters
            channels.append(
                _Channel(
                    unit, writer, frames0=counters.frames, rejected0=counters.rejected, lost0=counters.lost
                )
            )
        rec = _Recording(
            step=recorded,
            channels=channels,
            start_ns=self.clock.now_ns(),
            kind=kind,
            full_rate=full_rate,
            soak=soak,
            retries0=self._retries_counter(),
            reconnects0=self._reconnects_counter(),
            by_unit={self.units.index(channel.unit): channel for channel in channels},
        )
        self._recording = rec
        if announce:
            self._started(step)
        return rec

    def _complete(self, rec: _Recording) -> None:
        """End a recording that is not a measurement and mark its step done with its file."""
        ended = self._end(rec)
        self._mark_done(rec.step.id, ended[0][2].name)

    def _mark_done(self, step_id: str, file: str | None) -> None:
        """The step is done in every journal; each unit's file of it has the same name in its ``data/``."""
        now_ns = self.clock.now_ns()
        for journal in self._journals:
            journal.mark_done(step_id, now_ns, file)

    def _mark_running(self, step_id: str) -> None:
        now_ns = self.clock.now_ns()
        for journal in self._journals:
            journal.mark_running(step_id, now_ns)

    def _started(self, step: Step) -> None:
        self.view.step(step, self._plan_position(step))
        if self._on_step is not None:
            self._on_step(step)

    def _plan_position(self, step: Step) -> tuple[int, int]:
        ids = [s.id for s in self.plan]
        return ids.index(step.id) + 1, len(ids)

    def _record_for(self, rec: _Recording, channel: _Channel) -> SegmentRecord:
        counters = channel.unit.imu.counters
        step = rec.step
        return SegmentRecord(
            segment_id=step.id,
            point=step.point if step.point is not None else -1,
            setpoint_c=float(step.setpoint_c) if step.setpoint_c is not None else math.nan,
            pose=step.pose or (self._pose or ""),
            kind=rec.kind,
            commanded_rate_dps=float(step.commanded_rate_dps or 0.0),
            azimuth_deg=step.azimuth_deg,
            start_ns=rec.start_ns,
            end_ns=self.clock.now_ns(),
            frames=counters.frames - channel.frames0,
            rejected=counters.rejected - channel.rejected0,
            lost=counters.lost - channel.lost0,
            retries=self._retries_counter() - rec.retries0,
            reconnects=self._reconnects_counter() - rec.reconnects0,
        )

    def _end(self, rec: _Recording) -> list[tuple[_Channel, SegmentRecord, Path]]:
        """Finish every unit's file of the recording: each active unit's channel, record and file, in the
        units' order. The file of a unit that failed during the recording is set aside."""
        self._raise_on_fault()
        records = [self._record_for(rec, channel) for channel in rec.channels]
        for channel, record in zip(rec.channels, records, strict=True):
            channel.writer.write_segment(record)
        paths = [channel.writer.finish() for channel in rec.channels]
        self._recording = None
        ended = []
        for channel, record, path in zip(rec.channels, records, paths, strict=True):
            unit = channel.unit
            if unit.failure is None and self._several and self._silent(unit, record):
                self._fail_unit(unit, f"no frames from its link in {record.segment_id}")
            if unit.failure is not None:
                move_aside(path, INCOMPLETE_DIR)
                continue
            ended.append((channel, record, path))
            if rec.full_rate:
                unit.segments[record.segment_id] = channel.writer.collected_segment()
            elif record.kind in TRACE_KINDS and record.point >= 0:
                unit.traces[record.segment_id] = Segment(
                    record, ImuArrays(), TableArrays(), _trace(channel, record)
                )
        return ended

    @staticmethod
    def _silent(unit: _Unit, record: SegmentRecord) -> bool:
        """Whether the unit sent (nearly) nothing over a recording of a second or more: its link is lost,
        not merely lossy (frame loss is measured against the frames that came)."""
        expected = (record.end_ns - record.start_ns) / NS_PER_S * unit.rate_hz
        return expected >= unit.rate_hz and record.frames + record.lost < SILENT_FRACTION * expected

    def _abandon(self, rec: _Recording | None) -> None:
        if rec is None:
            return
        for channel in rec.channels:
            try:
                moved = channel.writer.abandon()
                if moved is not None:
                    log.info("partial file of %s moved to %s", rec.step.id, moved)
            except RecorderError as exc:
                log.error("%s", exc)

    def _loss_fraction(self, record: SegmentRecord) -> float:
        # A frame rejected by its checksum also leaves a gap in the sequence: it is counted in lost.
        expected = record.frames + record.lost
        return 0.0 if expected == 0 else record.lost / expected

    # -- the campaign --------------------------------------------------------------------------------

    async def run(self, *, reset_table_fault: bool = False) -> EngineResult:
        """Execute every step not yet done; on any abort leave the hardware safe and re-raise.

        After a :class:`CampaignStopped` it may be called again (a pause the operator ended): it goes on
        as a resume would, rerunning the interrupted step from its start. ``reset_table_fault``: the
        operator has seen the table's latched fault and cleared its cause (never an e-stop)."""
        try:
            self._set_aside_unfinished_files()
            self._fail_units_that_missed_steps()
            for unit in self._active:
                unit.recorder = RecorderProcess()
            await self._prepare(reset_table_fault=reset_table_fault)
            for step in self.plan:
                if self.journal.is_done(step.id):
                    self._note_done(step)
                    continue
                await self._execute(step)
                self.journal.advance_clock(self.clock.now_ns())
            return self._finish()
        except (RecorderError, JournalError) as exc:
            # Disk full, read-only or removed: a pause like any other, with every finished file kept.
            await self._safe_stop(exc)
            raise RecordingFailed(f"recording failed: {exc}") from exc
        except (ModbusError, TableError) as exc:
            # The drivers have already retried and reconnected: what is left is a device fault.
            await self._safe_stop(exc)
            raise DeviceFault(str(exc)) from exc
        except BaseException as exc:
            await self._safe_stop(exc)
            raise
        finally:
            self._stop_table_polling()
            if self._chamber_timer is not None:
                self._chamber_timer.cancel()
            for unit in self.units:
                if unit.recorder is not None:
                    unit.recorder.close()
                    unit.recorder = None
            if self._pool is not None:
                self._pool.shutdown(cancel_futures=True)
                self._pool = None

    def _set_aside_unfinished_files(self) -> None:
        """Move every file in ``data/`` that is not the file of a done step to ``data/incomplete/``: a
        partial file of the step a kill interrupted, or a finished one the journal never marked done. The
        fitter, which reads ``data/*.mcap``, then sees each segment exactly once."""
        for unit in self.units:
            steps = unit.journal.steps()
            data_dir = unit.dir.data
            if not steps or not data_dir.is_dir():
                continue  # a new campaign: nothing of an earlier run to set aside
            # A unit's file of a step the campaign has not marked done (a kill between the journals) is
            # measured again with the other units.
            kept = {
                row.file
                for row in steps
                if row.state == "done" and row.file and self.journal.is_done(row.step_id)
            }
            for path in sorted(data_dir.iterdir()):
                if not path.is_file() or path.name in kept:
                    continue
                if is_segment_file(path):
                    moved = move_aside(path, INCOMPLETE_DIR)
                    detail = {
                        "message": "unfinished file set aside",
                        "file": str(moved.relative_to(self.dir.root)),
                    }
                    self.journal.log_event(self.clock.now_ns(), "info", detail)

    def _fail_units_that_missed_steps(self) -> None:
        """A unit that failed in an earlier run missed steps the campaign has done: it stays out (``fogcal
        resume DIR --unit SERIAL`` measures them)."""
        if not self._several:
            return
        for unit in self.units:
            missed = [
                s.id for s in self.plan if self.journal.is_done(s.id) and not unit.journal.is_done(s.id)
            ]
            if missed:
                self._fail_unit(unit, f"missed {len(missed)} steps from {missed[0]} on in an earlier run")

    def _note_done(self, step: Step) -> None:
        if step.pose is not None and step.kind in {"pose", "rate", "static", "noise"}:
            self._pose = step.pose
            self._pose_verified = False
        if step.kind == "soak":
            # The soak of a point that is being resumed is redone: the chamber went to its safe state.
            self._needs_resoak = True
        if step.kind == "fit":
            self._needs_resoak = False

    async def _prepare(self, *, reset_table_fault: bool = False) -> None:
        """Bring the hardware to a known state: table stopped and disabled, devices answering."""
        d = self.devices
        self.journal.log_event(self.clock.now_ns(), "info", {"message": "campaign started or resumed"})
        await self._poll_chamber()
        self._raise_on_fault()
        state = await d.table.read_state()
        if state.faulted and not state.estop and (state.fault == TableFault.WATCHDOG or reset_table_fault):
            # A host that froze or died left the watchdog's own fault, with the table braked to rest: the
            # next session resets it (drivers/TABLE_MAP.md). Any other fault needs a person: one who
            # answered a pause prompt.
            if state.moving:
                await d.table.wait_at_rest(STOP_TIMEOUT_S)
            await d.table.reset_fault()
            who = "the operator cleared" if reset_table_fault else "an earlier session left"
            self.journal.log_event(
                self.clock.now_ns(), "info", {"message": f"reset the table fault {state.fault} {who}"}
            )
            state = await d.table.read_state()
        if state.faulted or state.estop:
            raise DeviceFault(f"rate table reports fault {state.fault}; clear it before starting")
        if state.moving:
            await d.table.stop()
            await d.table.wait_at_rest(STOP_TIMEOUT_S)
        self._chamber_timer = self.clock.every(
            min(self.station.chamber.poll_period_s, CHAMBER_POLL_DURING_SEGMENTS_S),
            self._poll_chamber,
            name="chamber",
        )

    async def _execute(self, step: Step) -> None:
        if (
            self._needs_resoak
            and step.kind not in {"soak", "fit", "model", "warmup"}
            and step.point is not None
        ):
            await self._soak(step, resumed=True)
        self._needs_resoak = False
        if step.kind == "warmup":
            await self._warmup(step)
        elif step.kind == "soak":
            await self._soak(step, resumed=False)
        elif step.kind == "pose":
            await self._pose_step(step)
        elif step.kind == "rate":
            await self._ensure_pose(step)
            await self._measure(step, self._rate_segment)
        elif step.kind in {"static", "noise"}:
            await self._ensure_pose(step)
            await self._measure(step, self._static_segment)
        elif step.kind == "fit":
            await self._fit(step)
        elif step.kind == "model":
            self._model(step)
        else:
            raise ValueError(f"unknown step kind {step.kind!r}")

    # -- warm-up and soak ----------------------------------------------------------------------------

    async def _warmup(self, step: Step) -> None:
        rec = self._begin(step, "soak", full_rate=False)
        remaining = self.procedure.imu_warmup_min * 60.0
        while remaining > 0:
            chunk = min(remaining, 60.0)
            await self._wait(chunk)
            remaining -= chunk
            self.view.status(f"IMU warm-up: {remaining / 60:.1f} min left")
        self._complete(rec)

    def _soak_criteria(self, *, restabilise: bool, point: int | None = None) -> SoakCriteria:
        p = self.procedure
        resolution_c = self.units[0].imu.temperature_resolution_c
        section = p.restabilise if restabilise else p.soak
        adaptive = None
        if section.mode == "adaptive":
            # The soak is judged on the first unit's temperature, so on its fitted points too.
            fitted = [r for i, r in self.units[0].journal.points() if point is None or i < point]
            adaptive = adaptive_criteria(
                fitted,
                floor_s=section.adaptive_min_min * 60,
                bias_fraction=section.bias_fraction,
                fixed_slope_c_per_min=section.slope_c_per_min,
                prior_dph_per_cpm=fit_options(p).thermal_rate.prior_dph_per_cpm,
                temperature_span_limit_c=fit_options(p).temperature_span_limit_c,
            )
        if restabilise:
            r = p.restabilise
            window_s = r.window_min * 60
            return SoakCriteria(
                None,
                r.slope_c_per_min,
                window_s,
                r.min_min * 60,
                r.timeout_h * 3600,
                use_slope=slope_is_resolvable(resolution_c, r.slope_c_per_min, window_s),
                adaptive=adaptive,
            )
        s = p.soak
        window_s = s.window_min * 60
        return SoakCriteria(
            s.air_tolerance_c,
            s.slope_c_per_min,
            window_s,
            s.min_after_setpoint_min * 60,
            s.timeout_h * 3600,
            use_slope=slope_is_resolvable(resolution_c, s.slope_c_per_min, window_s),
            adaptive=adaptive,
        )

    def _new_monitor(self, *, restabilise: bool, point: int | None) -> SoakMonitor:
        monitor = SoakMonitor(
            self._soak_criteria(restabilise=restabilise, point=point),
            self.clock.now_ns(),
            floor_from_air=not restabilise,
        )
        monitor.set_resolution(self.units[0].imu.temperature_resolution_c)
        return monitor

    def _log_decision(self, monitor: SoakMonitor, status: SoakStatus, detail: dict[str, Any]) -> None:
        """An adaptive wait's decision, with its predicted values, for resume and the report."""
        adaptive = monitor.criteria.adaptive
        if adaptive is None:
            return
        decision = status.decision
        detail = {
            **detail,
            "phase": "decision",
            "elapsed_s": status.elapsed_s,
            "mode": "fixed (fallback)" if decision is None or decision.fallback else "adaptive",
            **(
                {"fallback": "temperature readout too coarse to fit"}
                if decision is None
                else decision.to_json(adaptive)
            ),
        }
        self.journal.log_event(self.clock.now_ns(), "soak", detail)

    async def _soak(self, step: Step, *, resumed: bool) -> None:
        assert step.setpoint_c is not None and step.point is not None
        soak_step = (
            step
            if step.kind == "soak"
            else next(s for s in self.plan if s.kind == "soak" and s.point == step.point)
        )
        target_c = float(soak_step.setpoint_c or 0.0)
        chamber = self.devices.chamber
        await self._ensure_table_safe()
        monitor = self._new_monitor(restabilise=False, point=step.point)
        resoak_id = f"{soak_step.id}/resoak-{self.clock.now_ns()}" if resumed else None
        rec = self._begin(soak_step, "soak", full_rate=False, soak=monitor, segment_id=resoak_id)
        await chamber.set_mode("auto")
        # Ramp: the engine steps the set point, since not every controller has a ramp register.
        state = await chamber.read_state()
        current_c = state.setpoint_c if math.isfinite(state.setpoint_c) else state.air_c
        step_c = self.procedure.ramp_c_per_min * self.procedure.ramp_step_s / 60.0
        while abs(target_c - current_c) > 1e-9:
            current_c = (
                target_c
                if abs(target_c - current_c) <= step_c
                else current_c + math.copysign(step_c, target_c - current_c)
            )
            await chamber.set_setpoint(current_c)
            self.view.status(f"ramping chamber to {target_c:g} °C: set point {current_c:.2f} °C")
            await self._wait(self.procedure.ramp_step_s)
        monitor = self._new_monitor(restabilise=False, point=step.point)
        rec.soak = monitor
        self.journal.log_event(
            self.clock.now_ns(), "soak", {"point": step.point, "setpoint_c": target_c, "phase": "start"}
        )
        status = await self._wait_stable(monitor, f"soak at {target_c:g} °C")
        self._log_decision(monitor, status, {"point": step.point, "what": "soak", "setpoint_c": target_c})
        self.journal.log_event(
            self.clock.now_ns(), "soak", {"point": step.point, "setpoint_c": target_c, "phase": "stable"}
        )
        self._complete(rec)

    async def _wait_stable(self, monitor: SoakMonitor, what: str) -> SoakStatus:
        # At each chamber poll in a lab; at each look where looks are rarer (EngineTiming.check_s).
        poll_s = max(min(self.station.chamber.poll_period_s, 10.0), self._check_s)
        while True:
            await self._wait(poll_s)
            status = monitor.status()
            self.view.soak(what, status)
            if status.state is SoakState.STABLE:
                return status
            if status.state is SoakState.TIMED_OUT:
                self.journal.log_event(
                    self.clock.now_ns(), "pause", {"reason": f"{what} timed out", "status": status.describe()}
                )
                await self._notify(f"fogcal: {what} timed out ({status.describe()})")
                raise CampaignStopped(f"{what} did not converge within its timeout: {status.describe()}")

    # -- poses ---------------------------------------------------------------------------------------

    async def _ensure_table_safe(self) -> None:
        """Table at rest at angle 0 and disabled (before a flip, a soak, or a pause)."""
        table = self.devices.table
        state = await table.read_state()
        if state.moving:
            await table.stop(self.procedure.accel_dps2)
            state = await table.wait_at_rest(STOP_TIMEOUT_S)
        if abs(state.angle_deg) > 0.01 and state.enabled:
            await self._move_to(0.0)
        state = await table.read_state()
        if state.enabled:
            await table.disable()

    async def _move_to(self, angle_deg: float) -> TableState:
        table = self.devices.table
        await table.move_to(angle_deg, min(self.procedure.rates_dps), self.procedure.accel_dps2)
        return await self._wait_for_table(
            lambda s: s.in_position and not s.moving,
            MOVE_TIMEOUT_S,
            f"rate table did not reach {angle_deg:g}° within {MOVE_TIMEOUT_S:g} s",
        )

    def _detected_pose(self, unit: _Unit) -> str | None:
        blocks = list(unit.recent)
        if not blocks:
            return None
        accel = np.concatenate([b.accel_g for b in blocks])
        n = max(1, round(POSE_CHECK_S * unit.rate_hz))
        mean = accel[-n:].mean(axis=0)
        norm = float(np.linalg.norm(mean))
        if not math.isfinite(norm) or norm < 0.5:
            return None
        return pose_from_up(mean / norm)

    async def _read_poses(self, step_id: str) -> dict[str, str | None]:
        """The pose each active unit's accelerometers say, by serial; a unit of several that sent nothing
        meanwhile has lost its link and fails."""
        for unit in self._active:
            unit.recent.clear()
        await self._wait(POSE_CHECK_S + 0.5)
        if self._several:
            for unit in self._active:
                if not unit.recent:
                    self._fail_unit(unit, f"no frames from its link at the pose check of {step_id}")
        return {unit.serial: self._detected_pose(unit) for unit in self._active}

    @staticmethod
    def _disagreeing(poses: dict[str, str | None], pose: str) -> str:
        """``unit SIM-0002 reads -Y``: the units whose pose is not ``pose`` (empty when all agree)."""
        return ", ".join(
            f"unit {serial} reads {detected or 'no clear pose'}"
            for serial, detected in poses.items()
            if detected != pose
        )

    async def _notify(self, message: str) -> None:
        argv = self.station.operator.notify
        if not argv:
            return
        command = [arg.replace("{message}", message) for arg in argv]
        try:
            process = await asyncio.create_subprocess_exec(
                *command,
                stdin=asyncio.subprocess.DEVNULL,
                stdout=asyncio.subprocess.DEVNULL,
                stderr=asyncio.subprocess.DEVNULL,
            )
            await asyncio.wait_for(process.wait(), 30.0)
        except (OSError, TimeoutError) as exc:
            log.warning("notification command failed: %s", exc)

    async def _request_pose(self, step: Step, rec: _Recording, *, reason: str) -> None:
        """Prompt until the accelerometers confirm ``step.pose``; the table is safe during this."""
        assert step.pose is not None and step.point is not None
        operator = self.devices.operator
        for attempt in range(1, MAX_POSE_ATTEMPTS + 1):
            prompt_id = f"{step.id}#{attempt}"
            request = PoseRequest(
                prompt_id, step.pose, step.point, float(step.setpoint_c or 0.0), self._pose, attempt, reason
            )
            now = self.clock.now_ns()
            self._record_all(rec, "write_operator", now, prompt_id, step.pose, None, None, None)
            self.journal.log_event(
                now, "prompt", {"prompt_id": prompt_id, "pose": step.pose, "reason": reason}
            )
            await self._notify(
                f"fogcal: put the fixture in {step.pose} (point {step.point}, {step.setpoint_c:g} °C)"
            )
            try:
                with self.view.aside():
                    response: OperatorResponse = await operator.request_pose(request)
            except OperatorError as exc:
                raise CampaignStopped(f"operator back-end failed: {exc}") from None
            if response.response == "abort":
                self.journal.log_event(
                    self.clock.now_ns(), "response", {"prompt_id": prompt_id, "response": "abort"}
                )
                raise OperatorStopped(f"operator stopped the campaign at {step.id}: {response.detail}")
            done = response.response == "done"
            poses = (
                await self._read_poses(step.id)
                if done
                else dict.fromkeys((u.serial for u in self._active), None)
            )
            accepted = all(detected == step.pose for detected in poses.values())
            now = self.clock.now_ns()
            for channel in rec.channels:
                if channel.unit.serial not in poses:
                    continue
                detected = poses[channel.unit.serial]
                self._record(
                    rec,
                    channel.writer.write_operator,
                    now,
                    prompt_id,
                    step.pose,
                    response.response,
                    detected,
                    detected == step.pose,
                )
            detail: dict[str, Any] = {
                "prompt_id": prompt_id,
                "response": response.response,
                "pose_detected": poses if self._several else poses[self.units[0].serial],
                "accepted": accepted,
            }
            self.journal.log_event(now, "response", detail)
            if accepted:
                self._pose = step.pose
                self._pose_verified = True
                return
            if not done:
                reason = f"the operator could not take the pose: {response.detail}"
            elif self._several:
                reason = f"{self._disagreeing(poses, step.pose)}, not {step.pose}: check the fixture"
            else:
                says = poses[self.units[0].serial] or "no clear pose"
                reason = f"the accelerometers say {says}, not {step.pose}: check the fixture"
            self.view.message(f"pose check failed at {step.id}: {reason}")
        raise CampaignStopped(
            f"pose {step.pose} not confirmed after {MAX_POSE_ATTEMPTS} attempts at {step.id}"
        )

    async def _pose_step(self, step: Step) -> None:
        rec = self._begin(step, "settle", full_rate=False)
        await self._ensure_table_safe()
        assert step.pose is not None
        poses = await self._read_poses(step.id)
        if step.flip or any(detected != step.pose for detected in poses.values()):
            wrong = (
                self._disagreeing(poses, step.pose)
                if self._several
                else f"the fixture reads {poses[self.units[0].serial]}"
            )
            await self._request_pose(step, rec, reason="" if step.flip else f"{wrong}, expected {step.pose}")
            monitor = self._new_monitor(restabilise=True, point=step.point)
            rec.soak = monitor
            status = await self._wait_stable(monitor, f"re-stabilisation after the flip to {step.pose}")
            self._log_decision(
                monitor, status, {"point": step.point, "what": "restabilise", "pose": step.pose}
            )
        else:
            self._pose = step.pose
            self._pose_verified = True
        await self.devices.table.enable()
        self._complete(rec)

    async def _ensure_pose(self, step: Step) -> None:
        """After a resume, the pose is confirmed by the operator and verified before measuring."""
        if self._pose_verified and self._pose == step.pose:
            return
        verify = Step(
            f"{step.id}/pose-check-{self.clock.now_ns()}",
            "pose",
            point=step.point,
            setpoint_c=step.setpoint_c,
            pose=step.pose,
        )
        rec = self._begin(verify, "settle", full_rate=False, announce=False)
        await self._ensure_table_safe()
        await self._request_pose(verify, rec, reason=f"resuming: confirm the fixture is in {step.pose}")
        await self.devices.table.enable()
        self._complete(rec)

    # -- measurement segments ------------------------------------------------------------------------

    async def _measure(self, step: Step, body: Callable[[Step], Any]) -> None:
        """Record one segment, re-measuring it while its frame loss exceeds the procedure's limit. Of
        several units, one whose loss stays above it fails in the last attempt and the others go on."""
        limit = self.procedure.max_loss_fraction
        attempts = self.procedure.max_attempts
        for attempt in range(attempts):
            rec = self._begin(step, step.kind if step.kind != "noise" else "static", full_rate=True)
            self._start_table_polling()
            try:
                await body(step)
            finally:
                self._stop_table_polling()
            ended = self._end(rec)
            lossy = [e for e in ended if self._loss_fraction(e[1]) > limit]
            if lossy and attempt == attempts - 1 and len(lossy) < len(ended):
                for channel, record, path in lossy:
                    move_aside(path, INCOMPLETE_DIR)
                    channel.unit.segments.pop(record.segment_id, None)
                    loss = self._loss_fraction(record)
                    self._fail_unit(channel.unit, f"{step.id}: frame loss {loss:.2%} in {attempts} attempts")
                lossy = []
            if not lossy:
                self._mark_done(step.id, ended[0][2].name)
                return
            # The units are measured together: one unit's loss measures the step again for all.
            loss = max(self._loss_fraction(record) for _, record, _ in ended)
            for channel, record, path in ended:
                channel.unit.segments.pop(record.segment_id, None)
                moved = move_aside(path, INCOMPLETE_DIR)
                detail = {
                    "step": step.id,
                    "message": f"frame loss {self._loss_fraction(record):.2%} above {limit:.2%}; "
                    "measuring again",
                    "file": str(moved),
                }
                if self._several:
                    detail["unit"] = channel.unit.serial
                self.journal.log_event(self.clock.now_ns(), "fault", detail)
            self.view.message(
                f"{step.id}: frame loss {loss:.2%} above the limit {limit:.2%}; measuring again"
            )
        raise CampaignStopped(
            f"{step.id}: frame loss stayed above {limit:.2%} in {self.procedure.max_attempts} attempts"
        )

    async def _rate_segment(self, step: Step) -> None:
        assert step.commanded_rate_dps is not None
        table = self.devices.table
        rate = step.commanded_rate_dps
        await table.set_rate(rate, self.procedure.accel_dps2)
        poll_s = self.station.table.poll_period_s
        state = await self._wait_for_table(
            lambda s: s.at_rate and math.copysign(1.0, s.rate_dps) == math.copysign(1.0, rate),
            AT_RATE_TIMEOUT_S,
            f"rate table did not reach {rate:g} °/s within {AT_RATE_TIMEOUT_S:g} s",
        )
        settle_deg = max(self.procedure.settle.revolutions * 360.0, self.procedure.settle.min_s * abs(rate))
        record_deg = self.procedure.revolutions * 360.0
        start_angle = state.angle_deg
        # A little more than the configured turns: the fitter picks whole revolutions by angle.
        margin_deg = 2.0 * abs(rate) * poll_s
        target = settle_deg + record_deg + margin_deg
        # A table that stops turning without reporting a fault must not hold the campaign for good.
        turn_timeout_s = TURN_TIMEOUT_FACTOR * target / abs(rate) + AT_RATE_TIMEOUT_S
        await self._wait_for_table(
            lambda s: abs(s.angle_deg - start_angle) >= target,
            turn_timeout_s,
            f"rate table did not turn {target:.0f}° at {rate:g} °/s within {turn_timeout_s:.0f} s",
            progress=lambda s: abs(s.angle_deg - start_angle) / target,
            remaining_s=lambda s: (target - abs(s.angle_deg - start_angle)) / abs(rate),
        )

    async def _static_segment(self, step: Step) -> None:
        table = self.devices.table
        state = await table.read_state()
        if not state.enabled:
            await table.enable()
        if state.moving and not state.in_position:
            await table.stop(self.procedure.accel_dps2)
            await table.wait_at_rest(STOP_TIMEOUT_S)
        await self._move_to(float(step.azimuth_deg or 0.0))
        hold = self.procedure.static_hold
        duration = step.record_s if step.kind == "noise" else hold.duration_s
        await self._wait(hold.settle_s)
        remaining = duration
        while remaining > 0:
            chunk = look_before_end_s(min(remaining, self._check_s), remaining, self._tail_looks_s)
            await self._wait(chunk)
            remaining -= chunk
            self.view.progress(1.0 - remaining / duration)

    # -- fitting -------------------------------------------------------------------------------------

    def _point_segments(self, unit: _Unit, point: int) -> list[Segment]:
        steps = [s for s in self.plan if s.point == point and s.kind in {"rate", "static"}]
        missing = [s.id for s in steps if s.id not in unit.segments]
        if missing:
            # Resumed: the earlier segments of this point come from their files.
            _, _, segments = read_campaign_segments(unit.dir.data)
            for seg in segments:
                kept = unit.traces if seg.record.kind in TRACE_KINDS else unit.segments
                kept.setdefault(seg.record.segment_id, seg)
        traces = [t for t in unit.traces.values() if t.record.point == point]
        return [unit.segments[s.id] for s in steps if s.id in unit.segments] + traces

    async def _fit_points(self, step: Step) -> list[PointResult]:
        """Each unit's point, fitted on its own: in process for one unit, else in a process pool so that
        the units' fits share the cores while the engine's loop goes on."""
        assert step.point is not None
        fit = functools.partial(
            fit_point,
            station=self.station_info,
            index=step.point,
            setpoint_c=float(step.setpoint_c or 0.0),
            validation=step.validation,
            options=fit_options(self.procedure),
        )
        units = self._active
        inputs = [self._point_segments(unit, step.point) for unit in units]
        if not self._several:
            return [fit(inputs[0])]
        if self._pool is None:
            # Spawned, not forked: the engine's process has an event loop, pipes and threads.
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=min(len(units), os.cpu_count() or 1),
                mp_context=multiprocessing.get_context("spawn"),
            )
        loop = asyncio.get_running_loop()
        return list(
            await asyncio.gather(*(loop.run_in_executor(self._pool, fit, segments) for segments in inputs))
        )

    async def _fit(self, step: Step) -> None:
        assert step.point is not None
        self._mark_running(step.id)
        self._started(step)
        units = self._active
        results = await self._fit_points(step)
        path_name = ""
        for unit, result in zip(units, results, strict=True):
            point = result.to_json()
            path = unit.dir.segment(step.id)
            path_name = path.name
            writer = SegmentWriter(path, station_meta=unit.station_meta, procedure_meta=self._procedure_meta)
            writer.write_fit_point(self.clock.now_ns(), point)
            writer.finish()
            unit.journal.record_point(step.point, point)
            self.view.point(point)
            prefix = f"unit {unit.serial} " if self._several else ""
            for finding in result.findings:
                self.view.message(f"{prefix}point {step.point}: {finding}")
        self._mark_done(step.id, path_name)
        for unit in units:
            for seg_id in [s.id for s in self.plan if s.point == step.point and s.kind != "noise"]:
                unit.segments.pop(seg_id, None)
            for seg_id in [i for i, t in unit.traces.items() if t.record.point == step.point]:
                del unit.traces[seg_id]

    def _model(self, step: Step) -> None:
        self._mark_running(step.id)
        self._started(step)
        for unit in self._active:
            write_atomic(unit.dir.calibration, self.build_calibration(unit).dumps())
        if self._several:
            start_ns, end_ns = self.journal.campaign_span()
            failures = {u.serial: u.failure for u in self.units if u.failure is not None}
            write_summary(self.dir.root, self.station, start_ns, max(end_ns, self.clock.now_ns()), failures)
        self._mark_done(step.id, self.units[0].dir.calibration.name)

    def build_calibration(self, unit: _Unit | None = None) -> Calibration:
        """The calibration of ``unit`` (the first one by default); its ``campaign`` section is the whole
        campaign's start and end, the same for every unit."""
        unit = unit or self.units[0]
        section = next(s for s in self.station.units if s.serial_number == unit.serial)
        points = [unit.journal.point(s.point) for s in self.plan if s.kind == "fit" and s.point is not None]
        start_ns, end_ns = self.journal.campaign_span()
        return assemble_calibration(
            [p for p in points if p is not None],
            imu={"model": section.model, "serial": section.serial_number},
            station={
                "latitude_deg": self.station_info.latitude_deg,
                "height_m": self.station_info.height_m,
                "gravity_mps2": self.station_info.gravity_mps2,
            },
            procedure={"name": self.procedure.name, "sha256": self.procedure_sha256},
            campaign={"start_ns": start_ns, "end_ns": max(end_ns, self.clock.now_ns())},
            software_version=self.software_version,
            noise=self._noise(unit),
            **assembler_kwargs(self.procedure, self.station),
        )

    def _noise(self, unit: _Unit) -> dict[str, Any] | None:
        """Allan-deviation noise terms of the procedure's long static record, if it has one."""
        record = self.procedure.noise_record
        noise_ids = [s.id for s in self.plan if s.kind == "noise"]
        if record is None or not noise_ids:
            return None
        segments = [unit.segments[i] for i in noise_ids if i in unit.segments]
        if not segments:
            # Resumed after the record: it comes from its file.
            _, _, on_disk = read_campaign_segments(unit.dir.data)
            segments = [s for s in on_disk if s.record.segment_id in noise_ids]
        return noise_from_segments(segments, unit.rate_hz, record.duration_min * 60.0)

    def _finish(self) -> EngineResult:
        if not self._several:
            path = self.dir.calibration
            failures = Calibration.load(path).quality_failures()
            return EngineResult(True, not failures, failures, path)
        failures = []
        for unit in self.units:
            if unit.failure is not None:
                failures.append(
                    f"unit {unit.serial} failed: {unit.failure}; "
                    f"measure what it missed with: fogcal resume {self.dir.root} --unit {unit.serial}"
                )
                continue
            found = Calibration.load(unit.dir.calibration).quality_failures()
            failures.extend(f"unit {unit.serial}: {f}" for f in found)
        return EngineResult(True, not failures, failures, self.dir.summary)

    # -- aborts --------------------------------------------------------------------------------------

    async def _safe_stop(self, exc: BaseException) -> None:
        """Controlled stop of the table, chamber to its safe state, files closed, journal consistent."""
        reason = str(exc) or type(exc).__name__
        # Nothing more is written to the interrupted segment; its file is closed after the hardware is
        # safe, since closing waits for the recorder process, which must not delay a stop.
        interrupted, self._recording = self._recording, None
        self._stop_table_polling()
        if self._chamber_timer is not None:
            self._chamber_timer.cancel()
            self._chamber_timer = None
        table = self.devices.table
        with contextlib.suppress(Exception):
            await asyncio.wait_for(table.stop(self.procedure.accel_dps2), 10.0)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(table.wait_at_rest(STOP_TIMEOUT_S), STOP_TIMEOUT_S + 10.0)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(table.disable(), 10.0)
        safe = self.station.chamber.safe_state
        chamber = self.devices.chamber
        with contextlib.suppress(Exception):
            if safe.setpoint_c is not None:
                await asyncio.wait_for(chamber.set_setpoint(safe.setpoint_c), 10.0)
            if safe.mode is not None:
                await asyncio.wait_for(chamber.set_mode(safe.mode), 10.0)
        self._abandon(interrupted)
        kind = "interrupt" if isinstance(exc, asyncio.CancelledError | KeyboardInterrupt) else "fault"
        with contextlib.suppress(Exception):
            self.journal.log_event(self.clock.now_ns(), kind, {"message": reason})
            self.journal.advance_clock(self.clock.now_ns())


def _trace(channel: _Channel, record: SegmentRecord) -> TraceArrays:
    """The recording's one-second means as a reader of its file sees them (the seconds wholly inside)."""
    rows = channel.trace_rows
    return TraceArrays(
        np.array([r[0] for r in rows], dtype=np.int64),
        np.array([r[1] for r in rows], dtype=np.float64).reshape(-1, 3),
        np.array([r[2] for r in rows], dtype=np.float64).reshape(-1, 3),
        np.array([r[3] for r in rows], dtype=np.float64),
        np.array([r[4] for r in rows], dtype=np.int64),
    ).window(record.start_ns, record.end_ns)


def look_before_end_s(look_s: float, remaining_s: float, tails_s: Sequence[float]) -> float:
    """The next look of a recording, ``remaining_s`` before its expected end: ``look_s``, cut short so
    that it ends ``tails_s[i]`` before the end (the first tail that leaves a look of at least
    MIN_TAIL_LOOK_S); ``tails_s`` longest first.

    On a dry-run's virtual clock the IMU stream catches up at the end of each look and the recorder process
    writes what it gets while the engine goes on polling; the segment's end waits for the rest. Looks
    that end shortly before the end hand the recorder most of a segment early, so that little is left
    to write when it ends."""
    for tail_s in tails_s:
        if remaining_s - tail_s >= MIN_TAIL_LOOK_S:
            return min(look_s, remaining_s - tail_s)
    return look_s


def _fault_name(code: int) -> str:
    """``4 (DRIVE)``: the table's fault code with its name from the map, when it has one."""
    try:
        return f"{code} ({TableFault(code).name})"
    except ValueError:
        return str(code)
