"""The entry points that start the simulated lab: ``fogcal dry-run``, ``fogcal simulate``, and the resume
of a dry-run. This is the only module of the orchestrator that imports ``simulators`` (import-linter).

A dry-run is a lab run with the far end swapped: the same drivers talk real Modbus TCP on 127.0.0.1 and
read real bytes from a pty, but the clock is virtual, so a day-long campaign takes a minute and the same
seed gives the same numbers.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import yaml

from drivers.clock import NS_PER_S, Clock, RealClock, Timer, VirtualClock
from drivers.config import validate_data
from drivers.errors import UsageError
from drivers.frames import SIMULATED_LAYOUT
from drivers.imu import LAB_READ_POLICY
from drivers.operator import FixtureOperator, Operator, OperatorResponse, PoseRequest
from drivers.station import Chamber as ChamberConfig
from drivers.station import Station
from drivers.station import Table as TableConfig
from drivers.table import DEFAULT_TABLE_PROFILE, TableFault
from orchestrator import eventloop
from orchestrator.campaign_dir import CampaignDir, write_atomic
from orchestrator.commands import (
    Campaign,
    build_devices,
    ensure_new_campaign_dir,
    load_procedure_text,
    open_campaign_for_resume,
    read_text,
    resolve_procedure_path,
    run_engine,
    setup_logging,
    sha256_text,
    software_version,
    write_campaign_inputs,
)
from orchestrator.engine import LAB_TIMING, EngineTiming
from orchestrator.journal import Journal
from orchestrator.outcome import Outcome
from orchestrator.terminal_operator import TerminalOperator
from orchestrator.web.bind import Listener
from orchestrator.web.operator import WebOperator
from procedures.measure.limits import check_against_station
from procedures.measure.plan import Step, build_plan
from simulators.faults import FaultPlan
from simulators.imu_server import ImuFaults
from simulators.lab import CHAMBER_MODELS, SimLab
from simulators.link import BARRIER_READ_POLICY
from simulators.truth import MAX_UNITS, Truth, UnitTruth, default_truth, load_truth, parse_truth, truth_family

# Several world seconds per clock step keep the pty busy without holding much in memory.
DRY_RUN_MAX_STEP_S = 60.0
# On the virtual clock each look costs the world a catch-up of the IMU stream and nobody watches a bar
# move: a soak is judged every minute instead of every chamber poll, and a recording's last looks end
# shortly before its end so that little is left for the recorder then. ``--lab-timing`` keeps the lab's.
DRY_RUN_TIMING = EngineTiming(check_s=60.0, tail_looks_s=(15.0, 4.0))
LAB_TIMING_EVENT = "lab_timing"
DEFAULT_EPOCH = "2026-01-01T00:00:00Z"
OPERATOR_MODES = ("auto", "prompt", "web")


def parse_epoch(text: str) -> int:
    """ISO 8601 (UTC when no zone is given) → ns since the Unix epoch."""
    try:
        moment = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise UsageError(
            f"--epoch {text!r}: expected an ISO 8601 time such as 2026-01-01T00:00:00Z"
        ) from None
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=UTC)
    return round(moment.timestamp()) * NS_PER_S


DEFAULT_EPOCH_NS = parse_epoch(DEFAULT_EPOCH)


# -- fault injection ------------------------------------------------------------------------------------

FAULT_ACTIONS = (
    "chamber_alarm",
    "table_fault",
    "table_stall",
    "table_freeze",
    "estop",
    "chamber_mute",
    "table_disconnect",
    "chamber_disconnect",
    "table_drop_replies",
    "chamber_drop_replies",
    "sigint",
    "sigterm",
    "imu_link_cut",
)
_DRIVE_FAULTS = (TableFault.OVERSPEED, TableFault.DRIVE, TableFault.LIMIT)


@dataclass(frozen=True)
class ScheduledFault:
    """A fault that strikes ``delay_s`` clock seconds after the engine starts step ``step_id`` (the first
    time it starts it, in this run).

    ``action``: ``chamber_alarm`` (``value`` = alarm code), ``table_fault`` (``value`` = drive fault
    code 3, 4 or 5), ``table_stall`` (the drive brakes to rest and reports nothing), ``table_freeze``
    (the controller hangs, its Modbus side answering with stale values; the drive turns on), ``estop``,
    ``chamber_mute`` (the chamber stops answering for good),
    ``table_disconnect`` / ``chamber_disconnect`` (the link is cut for ``value`` seconds),
    ``table_drop_replies`` / ``chamber_drop_replies`` (``value`` = fraction of replies lost for the rest
    of the run), ``sigint`` / ``sigterm`` (the signal is sent to this process: Ctrl-C or a kill),
    ``imu_link_cut`` (``value`` = a unit's index in the station, 0 the first: its serial link is cut for
    good, nothing more reaches its port).
    """

    step_id: str
    delay_s: float
    action: str
    value: float = 0.0

    def __post_init__(self) -> None:
        if self.action not in FAULT_ACTIONS:
            raise ValueError(f"fault action {self.action!r}; allowed: {', '.join(FAULT_ACTIONS)}")
        if not self.delay_s >= 0.0:
            raise ValueError(f"fault delay_s must be >= 0 (got {self.delay_s})")
        if self.action == "table_fault" and int(self.value) not in _DRIVE_FAULTS:
            raise ValueError(f"table_fault value must be a drive fault code 3, 4 or 5 (got {self.value:g})")
        if self.action.endswith("_disconnect") and not self.value > 0.0:
            raise ValueError(f"{self.action} value is the outage in seconds, > 0 (got {self.value:g})")
        if self.action.endswith("_drop_replies") and not 0.0 < self.value <= 1.0:
            raise ValueError(f"{self.action} value is a fraction in (0, 1] (got {self.value:g})")
        if self.action == "imu_link_cut" and not (self.value >= 0 and self.value == int(self.value)):
            raise ValueError(f"imu_link_cut value is a unit's index, >= 0 (got {self.value:g})")
        if self.action == "chamber_alarm" and not (self.value >= 1 and self.value == int(self.value)):
            raise ValueError(f"chamber_alarm value is an alarm code >= 1 (got {self.value:g})")


@dataclass
class LabFaults:
    """What goes wrong in a dry-run's simulated lab: Modbus fault plans and IMU faults from the start
    (IMU times are absolute virtual ns), wrong poses the fixture takes instead of the next requested
    ones, and faults scheduled relative to plan steps."""

    chamber: FaultPlan | None = None
    table: FaultPlan | None = None
    imu: ImuFaults | None = None
    wrong_poses: tuple[str, ...] = ()
    scheduled: tuple[ScheduledFault, ...] = ()


def check_scheduled_faults(faults: LabFaults | None, plan: list[Step]) -> None:
    """Refuse scheduled faults that name steps the plan does not have (they would never strike)."""
    ids = {step.id for step in plan}
    unknown = sorted({f.step_id for f in (faults.scheduled if faults else ())} - ids)
    if unknown:
        raise ValueError(f"scheduled faults name steps not in the plan: {', '.join(unknown)}")


class FaultScheduler:
    """Arms each :class:`ScheduledFault` as a one-shot clock timer when its step starts."""

    def __init__(self, lab: SimLab, clock: Clock, scheduled: tuple[ScheduledFault, ...]) -> None:
        self._lab = lab
        self._clock = clock
        self._pending: dict[str, list[ScheduledFault]] = {}
        for fault in scheduled:
            self._pending.setdefault(fault.step_id, []).append(fault)
        self._timers: list[Timer] = []
        self.fired: list[tuple[int, ScheduledFault]] = []

    def on_step(self, step: Step) -> None:
        for fault in self._pending.pop(step.id, []):
            if fault.delay_s == 0.0:
                self._apply(fault)
            else:
                self._arm(fault)

    def _arm(self, fault: ScheduledFault) -> None:
        timer: Timer | None = None

        async def fire() -> None:
            assert timer is not None
            timer.cancel()
            self._apply(fault)

        timer = self._clock.every(fault.delay_s, fire, name=f"fault {fault.action}")
        self._timers.append(timer)

    def cancel(self) -> None:
        for timer in self._timers:
            timer.cancel()

    def _apply(self, fault: ScheduledFault) -> None:
        lab = self._lab
        now_ns = self._clock.now_ns()
        self.fired.append((now_ns, fault))
        action, value = fault.action, fault.value
        if action == "chamber_alarm":
            lab.world.set_chamber_alarm(now_ns, int(value))
        elif action == "table_fault":
            lab.table.inject_fault(TableFault(int(value)))
        elif action == "table_stall":
            lab.world.table_stop(now_ns, lab.table.max_accel_dps2)
        elif action == "table_freeze":
            lab.table.freeze_controller()
        elif action == "estop":
            lab.table.press_estop()
        elif action == "chamber_mute":
            _plan_of(lab.chamber, lab.seed).mute(now_ns)
        elif action.endswith("_disconnect"):
            server = lab.table if action.startswith("table") else lab.chamber
            _plan_of(server, lab.seed).disconnect(now_ns, now_ns + round(value * NS_PER_S))
        elif action == "imu_link_cut":
            lab.imus[int(value)].cut()
        elif action.endswith("_drop_replies"):
            server = lab.table if action.startswith("table") else lab.chamber
            _plan_of(server, lab.seed).drop_replies(value, start_ns=now_ns)
        else:
            os.kill(os.getpid(), signal.SIGINT if action == "sigint" else signal.SIGTERM)


def _plan_of(server: Any, seed: int) -> FaultPlan:
    if server.faults is None:
        server.faults = FaultPlan(seed=seed)
    plan: FaultPlan = server.faults
    return plan


def _new_lab(
    truth: Truth,
    seed: int,
    clock: VirtualClock,
    faults: LabFaults | None,
    *,
    units: list[Truth] | None = None,
    pose: str | None = None,
    chamber: str = "modbus",
    table_profile: str = DEFAULT_TABLE_PROFILE,
    imu_layout: str = SIMULATED_LAYOUT,
) -> SimLab:
    faults = faults or LabFaults()
    lab = SimLab(
        truth,
        seed,
        clock,
        initial_pose=pose,
        chamber_faults=faults.chamber,
        table_faults=faults.table,
        imu_faults=faults.imu,
        chamber_protocol=chamber,
        table_profile=table_profile,
        imu_layout=imu_layout,
        units=units,
    )
    lab.fixture.wrong_poses.extend(faults.wrong_poses)
    return lab


# -- the operator of a dry-run -------------------------------------------------------------------------


class PromptedFixture:
    """``--operator prompt`` or ``web``: a person confirms each flip (at the terminal or in the web
    console), then the simulated fixture takes it."""

    def __init__(self, fixture: FixtureOperator, person: TerminalOperator | WebOperator) -> None:
        self._person = person
        self._fixture = fixture

    async def request_pose(self, request: PoseRequest) -> OperatorResponse:
        answer = await self._person.request_pose(request)
        if answer.response != "done":
            return answer
        return await self._fixture.request_pose(request)

    async def wait_at_pause(self, reason: str) -> bool:
        return await self._person.wait_at_pause(reason)

    async def close(self) -> None:
        await self._fixture.close()


def _station_model(lab: SimLab, text_name: str) -> tuple[Station, str]:
    station_dict = lab.station()
    text = yaml.safe_dump(station_dict, sort_keys=False)
    return validate_data(Station, station_dict, text_name), text


def _operator_for(lab: SimLab, mode: str) -> tuple[Operator, WebOperator | None]:
    """The dry-run's operator, and the person of the web console if it is one."""
    fixture = FixtureOperator("127.0.0.1", lab.fixture_port)
    if mode == "auto":
        return fixture, None
    if mode == "web":
        person = WebOperator(operator_name="dry-run operator")
        return PromptedFixture(fixture, person), person
    return PromptedFixture(fixture, TerminalOperator(operator_name="dry-run operator")), None


def write_truth_at_points(campaign_dir: Path, lab: SimLab, journal: Journal, unit: int = 0) -> None:
    """The truth of ``unit`` at each point's IMU temperature it fitted, in the shape of a calibration.json
    point (``campaign_dir`` and ``journal``: the unit's)."""
    points: list[dict[str, Any]] = []
    for index, point in journal.points():
        temp_c = point.get("imu_temperature_c")
        if temp_c is None:
            continue
        truth = lab.worlds[unit].truth_at(float(temp_c))
        points.append(
            {
                "index": index,
                "setpoint_c": point.get("setpoint_c"),
                "imu_temperature_c": temp_c,
                "validation": point.get("validation", False),
                **truth,
            }
        )
    text = json.dumps({"format": "fogcal-truth-at-points/1", "points": points}, indent=1, allow_nan=False)
    write_atomic(CampaignDir(campaign_dir).truth_at_points, text + "\n")


async def _run_dry(
    campaign: Campaign,
    journal: Journal,
    lab: SimLab,
    clock: VirtualClock,
    operator_mode: str,
    faults: LabFaults | None,
    wrap_operator: Callable[[Operator], Operator] | None = None,
    *,
    lab_timing: bool = False,
    web: Listener | None = None,
) -> Outcome:
    """Run the engine against a started lab; the station is the lab's, its ports and pty of this run.
    ``lab_timing``: the drivers and the engine as in a lab, the IMU's bytes late by a latency. ``web``:
    the web console's socket."""
    station, _ = _station_model(lab, str(CampaignDir(campaign.dir).station))
    operator, web_person = _operator_for(lab, operator_mode)
    if wrap_operator is not None:
        operator = wrap_operator(operator)
    read_policy = LAB_READ_POLICY if lab_timing else BARRIER_READ_POLICY
    devices = build_devices(station, clock, operator=operator, read_policy=read_policy)
    for k, imu in enumerate(devices.devices.units):
        if not lab_timing:
            # The simulated IMU's counter starts at 0 with the world: the sample-time anchor is exact.
            imu.set_anchor(lab.world.start_ns, 0)
        lab.attach_reader(clock, imu, lab_timing=lab_timing, unit=k)
    live = Campaign(campaign.dir, campaign.procedure_text, campaign.station_text, campaign.procedure, station)
    scheduler = FaultScheduler(lab, clock, faults.scheduled if faults else ())
    timing = LAB_TIMING if lab_timing else DRY_RUN_TIMING
    try:
        outcome = await run_engine(
            live,
            journal,
            devices,
            on_step=scheduler.on_step,
            timing=timing,
            web=web,
            web_operator=web_person,
        )
    finally:
        scheduler.cancel()
    if len(lab.worlds) == 1:
        write_truth_at_points(campaign.dir, lab, journal)
        return outcome
    for k, section in enumerate(station.units):
        unit_dir = CampaignDir(campaign.dir).unit(section.serial_number)
        with Journal.open(unit_dir) as unit_journal:
            write_truth_at_points(unit_dir, lab, unit_journal, unit=k)
    return outcome


def _check_chamber(chamber: str) -> None:
    if chamber not in CHAMBER_MODELS:
        raise UsageError(f"--chamber {chamber!r}: allowed: {', '.join(CHAMBER_MODELS)}")


def run_dry_campaign(
    out_dir: Path,
    *,
    procedure: str | Path = "quick",
    truth: Truth | None = None,
    seed: int = 1,
    epoch_ns: int = DEFAULT_EPOCH_NS,
    operator: str = "auto",
    faults: LabFaults | None = None,
    on_lab: Callable[[SimLab], None] | None = None,
    wrap_operator: Callable[[Operator], Operator] | None = None,
    chamber: str = "modbus",
    lab_timing: bool = False,
    table_profile: str = DEFAULT_TABLE_PROFILE,
    imu_layout: str = SIMULATED_LAYOUT,
    web: Listener | None = None,
    imus: int | None = None,
) -> Outcome:
    """A dry-run campaign in ``out_dir``: how it ended; bad input raises before anything is sent to the
    lab. ``on_lab`` sees the simulated lab after the run, before its servers stop (e.g.
    ``lab.table.command_log``); ``wrap_operator`` may stand in for the person (e.g. one who answers a
    pause); ``chamber`` is the simulated chamber's protocol (``modbus``: a Watlow F4T, ``espec_p300``);
    ``lab_timing`` runs the lab's timing (``--lab-timing``); ``table_profile`` is the simulated table's,
    ``imu_layout`` the simulated IMU's frame layout (sent at the truth's ``rate_hz``); ``imus`` the
    number of units on the fixture (by default the truth's ``units``, or one), each with its own truth
    (:func:`simulators.truth.truth_family`); ``web``: the web console's socket (``--web``)."""
    if operator not in OPERATOR_MODES:
        raise UsageError(f"--operator {operator!r}: allowed: {', '.join(OPERATOR_MODES)}")
    _check_chamber(chamber)
    procedure_path = resolve_procedure_path(procedure)
    procedure_text = read_text(procedure_path)
    proc = load_procedure_text(procedure_text, str(procedure_path))
    check_scheduled_faults(faults, build_plan(proc))
    truth = truth if truth is not None else default_truth()
    count = imus if imus is not None else len(truth.units or [truth])
    if not 1 <= count <= MAX_UNITS:
        raise UsageError(f"--imus {count}: allowed 1 to {MAX_UNITS}")
    if count > 1 and lab_timing:
        raise UsageError("--lab-timing simulates one unit: leave out --imus")
    try:
        family = truth_family(truth, count, seed)
    except ValueError as exc:
        raise UsageError(f"--imus {count}: {exc}") from None
    if count > 1:
        units = [UnitTruth(imu=t.imu, gyro=t.gyro, accel=t.accel) for t in family]
        truth = Truth(thermal=truth.thermal, table=truth.table, station=truth.station, units=units)
    truth_text = truth.to_yaml()

    async def main() -> Outcome:
        clock = VirtualClock(epoch_ns, max_step_s=DRY_RUN_MAX_STEP_S)
        lab = _new_lab(
            family[0],
            seed,
            clock,
            faults,
            chamber=chamber,
            table_profile=table_profile,
            imu_layout=imu_layout,
            units=family,
        )
        await lab.start()
        try:
            # The lab is listening but nothing has been sent to it: refuse before any command.
            station, station_text = _station_model(lab, str(CampaignDir(out_dir).station))
            check_against_station(proc, station)
            ensure_new_campaign_dir(out_dir)
            campaign = Campaign(out_dir, procedure_text, station_text, proc, station)
            write_campaign_inputs(campaign)
            write_atomic(CampaignDir(out_dir).truth, truth_text)
            if count > 1:
                for unit in family:
                    unit_dir = CampaignDir(out_dir).unit(unit.imu.serial)
                    unit_dir.mkdir(parents=True, exist_ok=True)
                    write_atomic(CampaignDir(unit_dir).truth, unit.to_yaml())
            setup_logging(out_dir)
            journal = Journal.create(
                out_dir,
                {
                    "procedure_sha256": campaign.procedure_sha256,
                    "station_sha256": campaign.station_sha256,
                    "procedure_name": proc.name,
                    "dry_run": True,
                    "seed": seed,
                    "epoch_ns": epoch_ns,
                    "truth_sha256": sha256_text(truth_text),
                    "software_version": software_version(),
                    "created_ns": epoch_ns,
                },
            )
            if lab_timing:
                # A resume reads it here and keeps the timing.
                journal.log_event(
                    epoch_ns, "info", {"message": "dry-run on the lab's timing", LAB_TIMING_EVENT: True}
                )
            try:
                return await _run_dry(
                    campaign,
                    journal,
                    lab,
                    clock,
                    operator,
                    faults,
                    wrap_operator,
                    lab_timing=lab_timing,
                    web=web,
                )
            finally:
                journal.close()
        finally:
            try:
                if on_lab is not None:
                    on_lab(lab)
            finally:
                await lab.stop()

    return eventloop.run(main())


def dry_run(
    *,
    procedure: str,
    truth_path: Path | None,
    seed: int,
    epoch: str,
    out_dir: Path,
    operator: str,
    chamber: str = "modbus",
    lab_timing: bool = False,
    table_profile: str = DEFAULT_TABLE_PROFILE,
    imu_layout: str = SIMULATED_LAYOUT,
    web: Listener | None = None,
    imus: int | None = None,
) -> Outcome:
    """``fogcal dry-run``."""
    truth = load_truth(truth_path) if truth_path is not None else None
    return run_dry_campaign(
        out_dir,
        procedure=procedure,
        truth=truth,
        seed=seed,
        epoch_ns=parse_epoch(epoch),
        operator=operator,
        chamber=chamber,
        lab_timing=lab_timing,
        table_profile=table_profile,
        imu_layout=imu_layout,
        web=web,
        imus=imus,
    )


def _last_pose(campaign: Campaign, journal: Journal) -> str | None:
    done = set(journal.done_steps())
    pose = None
    for step in build_plan(campaign.procedure):
        if step.id in done and step.kind in {"pose", "rate", "static", "noise"}:
            pose = step.pose
    return pose


def resume_dry_run(
    campaign: Campaign, journal: Journal, *, faults: LabFaults | None = None, web: Listener | None = None
) -> Outcome:
    """Restart the simulators from the recorded truth and seed, on a clock continuing the journal's."""
    check_scheduled_faults(faults, build_plan(campaign.procedure))
    meta = journal.meta()
    truth_path = CampaignDir(campaign.dir).truth
    truth = parse_truth(read_text(truth_path), name=str(truth_path))
    seed = int(meta.get("seed") or 1)
    events = journal.events()
    restarts = sum(1 for event in events if event.kind == "resume")
    lab_timing = any(event.kind == "info" and event.detail.get(LAB_TIMING_EVENT) for event in events)
    # A new power-on of the simulated lab: a fresh noise stream, the fixture where it was left.
    world_seed = seed + 1_000_003 * (restarts + 1)
    start_ns = journal.last_time_ns() + NS_PER_S
    journal.log_event(start_ns, "resume", {"world_seed": world_seed})
    pose = _last_pose(campaign, journal)
    chamber, table = campaign.station.chamber, campaign.station.table
    # A dry-run's station is the simulated lab's, which has fogcal's own drivers.
    assert isinstance(chamber, ChamberConfig) and isinstance(table, TableConfig)

    async def main() -> Outcome:
        clock = VirtualClock(start_ns, max_step_s=DRY_RUN_MAX_STEP_S)
        # The restarted lab has the chamber and the table the campaign's station file names.
        family = truth.unit_truths()
        lab = _new_lab(
            family[0],
            world_seed,
            clock,
            faults,
            units=family,
            pose=pose,
            chamber=chamber.protocol,
            table_profile=table.profile,
            imu_layout=campaign.station.imu.frame_layout,
        )
        await lab.start()
        try:
            return await _run_dry(
                campaign, journal, lab, clock, "auto", faults, lab_timing=lab_timing, web=web
            )
        finally:
            await lab.stop()

    return eventloop.run(main())


def resume_dry_campaign(
    out_dir: Path, *, faults: LabFaults | None = None, remeasure: int | None = None
) -> Outcome:
    """``fogcal resume DIR [--remeasure POINT]`` of a dry-run, with ``faults`` in the restarted lab."""
    opened = open_campaign_for_resume(out_dir, remeasure=remeasure)
    if opened is None:
        return Outcome.nothing_to_do(out_dir)
    campaign, journal = opened
    with journal:
        if not journal.meta()["dry_run"]:
            raise UsageError(f"{out_dir}: not a dry-run campaign; resume it with 'fogcal resume'")
        return resume_dry_run(campaign, journal, faults=faults)


def simulate(
    *,
    truth_path: Path | None,
    seed: int,
    speed: float,
    chamber: str = "modbus",
    table_profile: str = DEFAULT_TABLE_PROFILE,
    imu_layout: str = SIMULATED_LAYOUT,
) -> str:
    """``fogcal simulate``: the simulated station as a long-lived process in scaled real time.

    Prints the station file that points at it on stdout (flushed at once, so a parent can read it from a
    pipe), then serves until SIGINT or SIGTERM, shuts every server down, closes the pty and returns what
    the IMU sent, on one line.
    """
    if not 0 < speed <= 10_000:
        raise UsageError(f"--speed {speed:g}: must be > 0 and at most 10000 (simulated seconds per second)")
    _check_chamber(chamber)
    truth = load_truth(truth_path) if truth_path is not None else default_truth()

    async def main() -> str:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        # Installed before anything binds, so that an early Ctrl-C still shuts down cleanly.
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, stop.set)
        clock = RealClock(speed=speed)
        lab = SimLab(
            truth, seed, clock, chamber_protocol=chamber, table_profile=table_profile, imu_layout=imu_layout
        )
        try:
            await lab.start()
            lab.start_realtime_imu()
            station = lab.station(clock_speed=speed)
            station["clock_speed"] = speed
            sys.stdout.write(
                "# fogcal simulate: station file for 'fogcal run --station' "
                f"(pid {os.getpid()}, seed {seed}, {speed:g}x real time; stop with SIGTERM or Ctrl-C)\n"
            )
            # "..." (the YAML end-of-document marker) tells a reader of the pipe that the station is whole.
            sys.stdout.write(yaml.safe_dump(station, sort_keys=False, explicit_end=True))
            sys.stdout.flush()
            await stop.wait()
        finally:
            await lab.stop()
            for signum in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(signum)
        imu = lab.imu.counters
        return (
            f"the IMU sent {imu.bytes_sent} bytes and discarded "
            f"{imu.bytes_discarded} that found the pty full (a reader too slow or not there)"
        )

    return eventloop.run(main())
