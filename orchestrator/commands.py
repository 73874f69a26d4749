"""The sub-commands behind ``fogcal``: campaign set-up, device construction, run, resume, status, export.

A lab run and a dry-run share everything here: the same drivers are built from a station file, and only
the far end differs (the lab's chamber, table and IMU, or the simulated lab of ``orchestrator.simlab``).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import itertools
import json
import logging
import signal
import sys
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from drivers import plugins
from drivers.chamber import Chamber, ModbusChamber
from drivers.clock import NS_PER_S, Clock, RealClock
from drivers.config import ConfigError, parse_yaml
from drivers.errors import UsageError
from drivers.espec import EspecChamber, EspecLink
from drivers.imu import LAB_READ_POLICY, CanImu, ImuSource, ReadPolicy, SerialImu
from drivers.modbus import ModbusError, ModbusLink
from drivers.operator import CommandOperator, FixtureOperator, Operator
from drivers.plugins import DriverContext, Kind, LinkCounters
from drivers.regmap import load_register_map
from drivers.station import (
    CanTransport,
    EspecSerialTransport,
    RtuTransport,
    Station,
    TcpTransport,
    load_station,
)
from drivers.station import Chamber as ChamberConfig
from drivers.station import CommandOperator as CommandOperatorConfig
from drivers.station import FixtureOperator as FixtureOperatorConfig
from drivers.station import Imu as ImuConfig
from drivers.station import Table as TableConfig
from drivers.station import TerminalOperator as TerminalOperatorConfig
from drivers.station import WebOperator as WebOperatorConfig
from drivers.table import ModbusRateTable, RateTable, TableError
from orchestrator import eventloop
from orchestrator.campaign_dir import CampaignDir, write_atomic
from orchestrator.engine import (
    LAB_TIMING,
    CampaignStopped,
    Devices,
    Engine,
    EngineResult,
    EngineTiming,
    OperatorStopped,
    UnitLink,
)
from orchestrator.journal import Event, Journal
from orchestrator.logs import log_to_file, module_warnings_to
from orchestrator.outcome import Ending, Outcome
from orchestrator.summary import write_summary
from orchestrator.terminal_operator import TerminalOperator
from orchestrator.view import View, make_view
from orchestrator.web.bind import DEFAULT_HOST, Bind, Listener
from orchestrator.web.operator import WebOperator
from orchestrator.web.state import CampaignInfo, journal_state
from procedures.estimate.earth import normal_gravity_mps2
from procedures.estimate.segment import StationInfo
from procedures.measure.limits import check_against_station
from procedures.measure.plan import Step, build_plan
from procedures.measure.schema import Procedure, builtin_procedure_path, procedure_from_data
from procedures.model.calibration_json import Calibration

if TYPE_CHECKING:
    from orchestrator.web.live import LiveConsole

log = logging.getLogger("fogcal")


def software_version() -> str:
    try:
        return version("fogcal")
    except PackageNotFoundError:
        return "0+unknown"


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def resolve_procedure_path(name_or_path: str | Path) -> Path:
    """A procedure file path, or the path of a built-in procedure by name."""
    path = Path(name_or_path)
    if path.suffix in {".yaml", ".yml"} or path.exists() or "/" in str(name_or_path):
        if not path.is_file():
            raise UsageError(f"{name_or_path}: no such procedure file")
        return path
    try:
        return builtin_procedure_path(str(name_or_path))
    except (KeyError, ValueError, FileNotFoundError):
        raise UsageError(
            f"{name_or_path}: not a file and not a built-in procedure "
            "(full_temperature_tripartite, six_position, quick)"
        ) from None


def read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(path, None, "", f"cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(path, None, "", "not UTF-8 text") from None


def load_procedure_text(text: str, name: str) -> Procedure:
    data, index = parse_yaml(text, name=name)
    return procedure_from_data(data, name, index)


def station_info(station: Station) -> StationInfo:
    gravity = station.gravity_mps2
    if gravity is None:
        gravity = normal_gravity_mps2(station.latitude_deg, station.height_m)
    return StationInfo(station.latitude_deg, station.height_m, gravity)


@dataclass
class DeviceSet:
    """The drivers of one station and how to close them."""

    devices: Devices
    links: list[LinkCounters] = field(default_factory=list)

    def retries(self) -> int:
        return sum(link.retries for link in self.links)

    def reconnects(self) -> int:
        return sum(link.reconnects for link in self.links)

    async def connect(self) -> None:
        d = self.devices
        await d.chamber.connect()
        await d.table.connect()
        for imu in d.units:
            await imu.start()

    async def close(self) -> None:
        d = self.devices
        for closer in (*(imu.stop for imu in d.units), d.table.close, d.chamber.close, d.operator.close):
            try:
                await asyncio.wait_for(closer(), 10.0)
            except Exception as exc:
                log.warning("closing a device failed: %s", exc)


def modbus_link(
    name: str, transport: TcpTransport | RtuTransport, *, timeout_s: float, retries: int
) -> ModbusLink:
    """The Modbus link of a station device over its transport (TCP, or RTU on a serial port)."""
    if isinstance(transport, RtuTransport):
        return ModbusLink(
            name=name,
            transport="rtu",
            serial_port=transport.port,
            baudrate=transport.baudrate,
            parity=transport.parity,
            stopbits=transport.stopbits,
            unit_id=transport.unit_id,
            timeout_s=timeout_s,
            read_retries=retries,
        )
    return ModbusLink(
        name=name,
        transport="tcp",
        host=transport.host,
        port=transport.port,
        unit_id=transport.unit_id,
        timeout_s=timeout_s,
        read_retries=retries,
    )


def espec_link(
    name: str,
    transport: TcpTransport | RtuTransport | EspecSerialTransport,
    *,
    timeout_s: float,
    retries: int,
) -> EspecLink:
    """The ESPEC ASCII link of a chamber: TCP to a serial-to-TCP adaptor, or the controller's serial port."""
    if isinstance(transport, EspecSerialTransport):
        return EspecLink(
            name=name,
            transport="serial",
            serial_port=transport.port,
            baudrate=transport.baudrate,
            address=transport.address,
            timeout_s=timeout_s,
            read_retries=retries,
        )
    assert isinstance(transport, TcpTransport)  # the station file refuses rtu for espec_p300
    return EspecLink(
        name=name,
        transport="tcp",
        host=transport.host,
        port=transport.port,
        timeout_s=timeout_s,
        read_retries=retries,
    )


def modbus_chamber(section: Mapping[str, Any], context: DriverContext) -> Chamber:
    """``fogcal.chambers`` ``modbus``: a chamber behind a register-map profile."""
    ch = context.validate(ChamberConfig, section)
    assert not isinstance(ch.transport, EspecSerialTransport)  # the station file refuses it
    link = modbus_link("chamber", ch.transport, timeout_s=ch.timeout_s, retries=ch.retries)
    context.count_link(link.counters)
    return ModbusChamber(link, load_register_map("chamber", ch.profile), context.clock)


def espec_chamber(section: Mapping[str, Any], context: DriverContext) -> Chamber:
    """``fogcal.chambers`` ``espec_p300``: an ESPEC P-300/SCP-220 speaking its ASCII commands."""
    ch = context.validate(ChamberConfig, section)
    link = espec_link("chamber", ch.transport, timeout_s=ch.timeout_s, retries=ch.retries)
    context.count_link(link.counters)
    return EspecChamber(link, context.clock)


def modbus_table(section: Mapping[str, Any], context: DriverContext) -> RateTable:
    """``fogcal.tables`` ``modbus``: a Modbus table described by its profile."""
    tb = context.validate(TableConfig, section)
    link = modbus_link("table", tb.transport, timeout_s=tb.timeout_s, retries=tb.retries)
    context.count_link(link.counters)
    return ModbusRateTable(
        link,
        load_register_map("table", tb.profile),
        context.clock,
        heartbeat_period_s=tb.heartbeat_period_s,
        watchdog_timeout_s=tb.watchdog_timeout_s,
        poll_period_s=tb.poll_period_s,
    )


def frames_imu(section: Mapping[str, Any], context: DriverContext) -> ImuSource:
    """``fogcal.imus`` ``frames``: binary frames of a frame layout, on a serial port or a CAN bus."""
    imu_cfg = context.validate(ImuConfig, section)
    if isinstance(imu_cfg.transport, CanTransport):
        return CanImu(
            {
                "interface": imu_cfg.transport.interface,
                "channel": imu_cfg.transport.channel,
                "bitrate": imu_cfg.transport.bitrate,
            },
            imu_cfg.frame_layout,
            imu_cfg.rate_hz,
            context.clock,
            read_policy=context.read_policy,
            frame_ids=imu_cfg.transport.arbitration_ids,
            extended_id=imu_cfg.transport.id_format,
        )
    return SerialImu(
        imu_cfg.transport.port,
        imu_cfg.transport.baudrate,
        imu_cfg.frame_layout,
        imu_cfg.rate_hz,
        context.clock,
        read_policy=context.read_policy,
    )


def command_operator(section: Mapping[str, Any], context: DriverContext) -> Operator:
    """``fogcal.operators`` ``command``: a program changes the pose."""
    op = context.validate(CommandOperatorConfig, section)
    return CommandOperator(op.argv, timeout_s=op.timeout_s)


def fixture_operator(section: Mapping[str, Any], context: DriverContext) -> Operator:
    """``fogcal.operators`` ``fixture``: a motorised fixture over TCP."""
    op = context.validate(FixtureOperatorConfig, section)
    return FixtureOperator(op.host, op.port, timeout_s=op.timeout_s)


def terminal_operator(section: Mapping[str, Any], context: DriverContext) -> Operator:
    """``fogcal.operators`` ``terminal``: a person at the terminal."""
    op = context.validate(TerminalOperatorConfig, section)
    return TerminalOperator(operator_name=op.name)


def web_operator(section: Mapping[str, Any], context: DriverContext) -> Operator:
    """``fogcal.operators`` ``web``: a person answers each prompt in the web console's page."""
    op = context.validate(WebOperatorConfig, section)
    return WebOperator(operator_name=op.name)


def build_device(
    station: Station,
    kind: Kind,
    clock: Clock,
    *,
    read_policy: ReadPolicy = LAB_READ_POLICY,
    unit: int | None = None,
) -> tuple[Any, list[LinkCounters]]:
    """The device of the station's ``kind`` section (``unit``: the IMU of ``imus[unit]``), from the
    factory its ``driver`` (the operator's ``kind``) names, and the counters of the links it opened."""
    if kind == "imu" and unit is None and station.imus is not None:
        unit = 0  # the first of the station's units: its problems are reported at imus[0]
    section: Any = getattr(station, kind) if unit is None else station.units[unit]
    where: tuple[str | int, ...] = (kind,) if unit is None else ("imus", unit)
    name = section.kind if kind == "operator" else section.driver
    file, lines, base_dir = station.source
    # The station file was validated against the drivers installed: the name is one of them.
    make = plugins.factory(kind, name)
    context = DriverContext(clock, read_policy, file, lines, where, base_dir)
    # The keys as the file gives them: a driver's own checks may depend on which ones it gives.
    return make(section.model_dump(exclude_unset=True), context), context.links


def build_chamber(station: Station, clock: Clock) -> tuple[Chamber, list[LinkCounters]]:
    """The chamber's driver, and its link's counters."""
    chamber: Chamber
    chamber, links = build_device(station, "chamber", clock)
    return chamber, links


def build_table(station: Station, clock: Clock) -> tuple[RateTable, list[LinkCounters]]:
    """The rate table's driver, and its link's counters."""
    table: RateTable
    table, links = build_device(station, "table", clock)
    return table, links


def build_imu(station: Station, clock: Clock, *, read_policy: ReadPolicy = LAB_READ_POLICY) -> ImuSource:
    """The IMU's source (``read_policy``: how it reads its stream, injected by the simulated lab)."""
    imu: ImuSource
    imu, _ = build_device(station, "imu", clock, read_policy=read_policy)
    return imu


def build_devices(
    station: Station,
    clock: Clock,
    *,
    operator: Operator | None = None,
    read_policy: ReadPolicy = LAB_READ_POLICY,
) -> DeviceSet:
    """The drivers for ``station``, each from the factory its driver names (used unchanged in a dry-run
    against the simulated lab, which may inject the IMU's ``read_policy`` and the operator)."""
    chamber, chamber_links = build_chamber(station, clock)
    table, table_links = build_table(station, clock)
    imu = build_imu(station, clock, read_policy=read_policy)
    more = [
        build_device(station, "imu", clock, read_policy=read_policy, unit=k)[0]
        for k in range(1, len(station.units))
    ]
    if operator is None:
        operator, _ = build_device(station, "operator", clock)
    devices = Devices(chamber, table, imu, operator, clock, units=(imu, *more))
    return DeviceSet(devices, [*chamber_links, *table_links])


# -- campaign directories ------------------------------------------------------------------------------


@dataclass
class Campaign:
    """A campaign directory's inputs as used: the texts, their hashes and the validated models."""

    dir: Path
    procedure_text: str
    station_text: str
    procedure: Procedure
    station: Station

    @property
    def procedure_sha256(self) -> str:
        return sha256_text(self.procedure_text)

    @property
    def station_sha256(self) -> str:
        return sha256_text(self.station_text)


def ensure_new_campaign_dir(out_dir: Path) -> None:
    """Refuse a directory that already holds a campaign, and an unwritable one, before anything starts."""
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"{out_dir}: exists and is not a directory")
    if CampaignDir(out_dir).is_campaign():
        raise UsageError(f"{out_dir}: already holds a campaign; continue it with 'fogcal resume {out_dir}'")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".fogcal-write-test"
        probe.write_bytes(b"x")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"{out_dir}: cannot write the campaign directory ({exc.strerror})") from None


def setup_logging(campaign_dir: Path) -> None:
    log_to_file(CampaignDir(campaign_dir).log)


def write_campaign_inputs(campaign: Campaign) -> None:
    files = CampaignDir(campaign.dir)
    write_atomic(files.procedure, campaign.procedure_text)
    write_atomic(files.station, campaign.station_text)


def load_campaign_dir(campaign_dir: Path) -> Campaign:
    """The procedure and station a campaign was started with (its own copies)."""
    files = CampaignDir(campaign_dir)
    procedure_path = files.procedure
    station_path = files.station
    if not files.is_campaign():
        raise UsageError(f"{campaign_dir}: no campaign here (no {files.journal.name})")
    procedure_text = read_text(procedure_path)
    station_text = read_text(station_path)
    procedure = load_procedure_text(procedure_text, str(procedure_path))
    station = load_station(station_path)
    return Campaign(campaign_dir, procedure_text, station_text, procedure, station)


# -- several units ---------------------------------------------------------------------------------------


def unit_station_text(station_text: str, unit: int) -> str:
    """The one-unit station of ``imus[unit]``: the station file with that unit as its ``imu``."""
    data = yaml.safe_load(station_text)
    one = {
        ("imu" if key == "imus" else key): (value[unit] if key == "imus" else value)
        for key, value in data.items()
    }
    return yaml.safe_dump(one, sort_keys=False)


def open_unit_campaigns(campaign: Campaign, journal: Journal) -> list[tuple[Path, Journal]]:
    """Each unit's own campaign directory (``DIR/units/<serial>``) and journal, made on the first run: the
    procedure, a one-unit station, and a journal with the campaign's metadata."""
    opened: list[tuple[Path, Journal]] = []
    try:
        for k, section in enumerate(campaign.station.units):
            unit_dir = CampaignDir(campaign.dir).unit(section.serial_number)
            files = CampaignDir(unit_dir)
            if files.is_campaign():
                opened.append((unit_dir, Journal.open(unit_dir)))
                continue
            unit_dir.mkdir(parents=True, exist_ok=True)
            station_text = unit_station_text(campaign.station_text, k)
            write_atomic(files.procedure, campaign.procedure_text)
            write_atomic(files.station, station_text)
            meta = {**journal.meta(), "station_sha256": sha256_text(station_text)}
            opened.append((unit_dir, Journal.create(unit_dir, meta)))
    except BaseException:
        for _, unit_journal in opened:
            unit_journal.close()
        raise
    return opened


def unit_campaign_for_resume(campaign_dir: Path, serial: str) -> Path:
    """``fogcal resume DIR --unit SERIAL``: the unit's own campaign directory, its clock moved on to the
    campaign's latest time, so that what it measures now comes after what the others measured."""
    campaign = load_campaign_dir(campaign_dir)
    serials = [unit.serial_number for unit in campaign.station.units]
    if len(serials) < 2 or serial not in serials:
        listed = ", ".join(serials) if len(serials) > 1 else "none: the campaign has one unit"
        raise UsageError(f"--unit {serial}: not a unit of {campaign_dir} (units: {listed})")
    unit_dir = CampaignDir(campaign_dir).unit(serial)
    if not CampaignDir(unit_dir).is_campaign():
        raise UsageError(f"--unit {serial}: {unit_dir} holds no campaign yet; resume {campaign_dir} first")
    with Journal.open(campaign_dir) as journal, Journal.open(unit_dir) as unit_journal:
        unit_journal.advance_clock(journal.last_time_ns())
    return unit_dir


def refresh_summary(campaign_dir: Path) -> Path:
    """Write ``summary.json`` again from the units' directories (after a unit was resumed on its own);
    a unit still without calibration keeps the reason it failed, from the campaign's journal."""
    campaign = load_campaign_dir(campaign_dir)
    with Journal.open(campaign_dir) as journal:
        start_ns, end_ns = journal.campaign_span()
        failures = {
            str(event.detail["unit"]): str(event.detail.get("message", ""))
            for event in journal.events()
            if event.kind == "fault" and "unit" in event.detail
        }
    return write_summary(campaign_dir, campaign.station, start_ns, end_ns, failures)


# -- running -------------------------------------------------------------------------------------------


async def _run_with_pauses(
    engine: Engine,
    wait_at_pause: Callable[[str], Awaitable[bool]],
    journal: Journal,
    view: View,
    where: str,
) -> EngineResult:
    """Run the engine; at a pause (a device fault, a soak that timed out, a full disk, a pause asked for
    in the web console) wait for a person, at the terminal or in the console, then go on in this
    process, or end the run as resumable (docs/faults.md)."""
    reset_table_fault = False
    while True:
        try:
            return await engine.run(reset_table_fault=reset_table_fault)
        except OperatorStopped:
            raise
        except CampaignStopped as exc:
            with view.aside():
                go_on = await wait_at_pause(str(exc))
            if not go_on:
                raise
            journal.log_event(
                engine.clock.now_ns(), "info", {"message": f"continued {where} after a pause: {exc}"}
            )
            view.message(f"continuing after the pause: {exc}")
            reset_table_fault = True


async def run_engine(
    campaign: Campaign,
    journal: Journal,
    device_set: DeviceSet,
    *,
    on_started: Callable[[], Awaitable[None]] | None = None,
    on_step: Callable[[Step], None] | None = None,
    timing: EngineTiming = LAB_TIMING,
    web: Listener | None = None,
    web_operator: WebOperator | None = None,
) -> Outcome:
    """Connect, run the engine, close: how the campaign ended (completed, or stopped and why). ``web``:
    the web console's socket; ``web_operator``: the person who answers prompts in it (by default the
    station's operator if it is one). A web operator without a socket gets a console on a free local
    port."""
    plan = build_plan(campaign.procedure)
    view = make_view(plan)
    operator = device_set.devices.operator
    web_person = web_operator or (operator if isinstance(operator, WebOperator) else None)
    if web is None and web_person is not None:
        web = Listener(Bind(DEFAULT_HOST, 0))
    console: LiveConsole | None = None
    if web is not None:
        # aiohttp (about a second to import on this VM) only for a run that serves a console.
        from orchestrator.web.live import LiveConsole

        info = CampaignInfo(
            campaign.dir, campaign.procedure.name, campaign.station.name, bool(journal.meta()["dry_run"])
        )
        console = LiveConsole(web, info, plan, journal, operator=web_person, say=_say)
        view = console.wrap(view)
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    assert task is not None
    stop_reason: list[str] = []

    def stop(name: str) -> None:
        if stop_reason:
            # A second Ctrl-C must not cut the safe stop short.
            print(f"fogcal: {name}: already stopping; bringing the hardware to a safe state", file=sys.stderr)
            return
        stop_reason.append(name)
        engine.request_stop(name)
        task.cancel()

    def on_signal(signum: int) -> None:
        stop(signal.Signals(signum).name)

    several = len(campaign.station.units) > 1
    unit_dirs = open_unit_campaigns(campaign, journal) if several else []
    units = (
        [
            UnitLink(imu, directory, unit_journal)
            for imu, (directory, unit_journal) in zip(device_set.devices.units, unit_dirs, strict=True)
        ]
        if several
        else []
    )
    engine = Engine(
        procedure=campaign.procedure,
        station=campaign.station,
        station_info=station_info(campaign.station),
        plan=plan,
        devices=device_set.devices,
        campaign_dir=campaign.dir,
        journal=journal,
        view=view,
        procedure_sha256=campaign.procedure_sha256,
        station_sha256=campaign.station_sha256,
        software_version=software_version(),
        retries_counter=device_set.retries,
        reconnects_counter=device_set.reconnects,
        on_step=on_step,
        timing=timing,
        units=units,
    )
    wait_at_pause, where = operator.wait_at_pause, "at the terminal"
    if console is not None:
        console.attach(table=lambda: engine.last_table, pause=engine.request_pause, stop=stop)
        wait_at_pause, where = console.wait_at_pause, "in the web console"
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, on_signal, signum)
    ending = {"ending": "error", "text": "the campaign ended on an error: see fogcal.log"}
    with module_warnings_to(view.note):
        try:
            if console is not None:
                await console.start()
            try:
                await device_set.connect()
            except (ModbusError, TableError, OSError) as exc:
                raise CampaignStopped(f"cannot reach the station's devices: {exc}") from exc
            if on_started is not None:
                await on_started()
            result = await _run_with_pauses(engine, wait_at_pause, journal, view, where)
            assert result.calibration_path is not None
            outcome = Outcome.completed(campaign.dir, result.calibration_path, result.failures)
            ending = _console_ending(outcome)
        except CampaignStopped as exc:
            log.warning("stopped: %s", exc)
            outcome = Outcome.stopped(campaign.dir, exc.one_line())
            ending = _console_ending(outcome)
        except asyncio.CancelledError:
            why = stop_reason[0] if stop_reason else "cancelled"
            log.warning("stopped by %s", why)
            outcome = Outcome.stopped(campaign.dir, f"interrupted by {why}")
            ending = _console_ending(outcome)
        finally:
            for signum in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(signum)
            await device_set.close()
            view.close()
            for _, unit_journal in unit_dirs:
                unit_journal.close()
            if console is not None:
                await console.close(ending)
    return outcome


def _say(line: str) -> None:
    print(f"fogcal: {line}", file=sys.stderr, flush=True)


def _console_ending(outcome: Outcome) -> dict[str, Any]:
    """The web console's final event: how the campaign ended, in the words of the command's last line."""
    if outcome.ending is Ending.STOPPED:
        text = f"stopped: {outcome.reason}; resume with: fogcal resume {outcome.directory}"
    elif outcome.failures:
        text = "complete, quality checks failed: " + "; ".join(outcome.failures)
    else:
        text = "complete: the report is written as this fogcal exits; fogcal serve DIR shows it"
    return {"ending": outcome.ending.value, "text": text}


def prepare_new_campaign(
    out_dir: Path, procedure_path: Path, station_text: str, station_path: Path
) -> Campaign:
    procedure_text = read_text(procedure_path)
    procedure = load_procedure_text(procedure_text, str(procedure_path))
    station = load_station(station_path)
    check_against_station(procedure, station)
    ensure_new_campaign_dir(out_dir)
    return Campaign(out_dir, procedure_text, station_text, procedure, station)


def run_campaign(
    *, station_path: Path, procedure: str, out_dir: Path, web: Listener | None = None
) -> Outcome:
    procedure_path = resolve_procedure_path(procedure)
    campaign = prepare_new_campaign(out_dir, procedure_path, read_text(station_path), station_path)
    clock = RealClock(speed=campaign.station.clock_speed)
    # Each driver reads its section here (no I/O): a bad one is refused before the campaign is written.
    device_set = build_devices(campaign.station, clock)
    write_campaign_inputs(campaign)
    setup_logging(out_dir)
    journal = Journal.create(
        out_dir,
        {
            "procedure_sha256": campaign.procedure_sha256,
            "station_sha256": campaign.station_sha256,
            "procedure_name": campaign.procedure.name,
            "dry_run": False,
            "software_version": software_version(),
            "created_ns": clock.now_ns(),
        },
    )

    async def main() -> Outcome:
        return await run_engine(campaign, journal, device_set, web=web)

    try:
        return eventloop.run(main())
    finally:
        journal.close()


def open_campaign_for_resume(
    campaign_dir: Path, *, remeasure: int | None = None
) -> tuple[Campaign, Journal] | None:
    """Check a campaign directory for ``fogcal resume`` and open its journal; ``None`` when the
    campaign is already complete and nothing is to be measured again. With ``remeasure`` the point's
    steps go back to pending and its files to ``data/superseded/``."""
    campaign = load_campaign_dir(campaign_dir)
    journal = Journal.open(campaign_dir)
    try:
        journal.check_hashes(campaign.procedure_sha256, campaign.station_sha256)
        if remeasure is not None:
            fit_ids = [s.point for s in build_plan(campaign.procedure) if s.kind == "fit"]
            if remeasure not in fit_ids:
                raise UsageError(f"--remeasure {remeasure}: the campaign has points 0..{len(fit_ids) - 1}")
            journal.supersede_point(remeasure, dependent_steps=["model"])
        elif journal.is_done("model"):
            journal.close()
            return None
    except BaseException:
        journal.close()
        raise
    setup_logging(campaign_dir)
    return campaign, journal


def resume_lab_run(campaign: Campaign, journal: Journal, *, web: Listener | None = None) -> Outcome:
    """``fogcal resume DIR`` of a lab run: reconnect to the station, on a clock that never runs back."""
    speed = campaign.station.clock_speed
    clock = RealClock(offset_ns=max(0, journal.last_time_ns() - RealClock().now_ns()), speed=speed)

    async def main() -> Outcome:
        return await run_engine(campaign, journal, build_devices(campaign.station, clock), web=web)

    return eventloop.run(main())


def campaign_status(campaign_dir: Path) -> list[str]:
    """``fogcal status DIR``: the campaign's progress, its points and its last events, one line each."""
    campaign = load_campaign_dir(campaign_dir)
    lines: list[str] = []
    with Journal.open(campaign_dir) as journal:
        plan = build_plan(campaign.procedure)
        done = set(journal.done_steps())
        remaining = [s for s in plan if s.id not in done]
        lines.append(
            f"campaign {campaign_dir}: procedure {campaign.procedure.name}, station {campaign.station.name}"
        )
        lines.append(f"steps done: {len(plan) - len(remaining)} of {len(plan)}")
        if remaining:
            lines.append(f"next step: {remaining[0].id} ({remaining[0].kind})")
        else:
            lines.append("complete")
        for index, point in journal.points():
            verdict = "pass" if (point.get("quality") or {}).get("pass", True) else "FAIL"
            temp_c = point.get("imu_temperature_c")
            temperature = "n/a" if temp_c is None else f"{temp_c:.2f} °C"
            lines.append(f"point {index}: {temperature}, quality {verdict}")
        lines.extend(f"event: {describe_event(event)}" for event in journal.events()[-5:])
    return lines


def serve_campaign(campaign_dir: Path, listener: Listener) -> None:
    """``fogcal serve DIR``: a read-only console of the campaign directory until SIGINT or SIGTERM. It
    reads the journal (as ``fogcal status`` does) and the report; it writes only ``web.token``."""
    from orchestrator.web.server import Console

    campaign = load_campaign_dir(campaign_dir)
    plan = build_plan(campaign.procedure)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, stop.set)
        with Journal.open(campaign_dir) as journal:
            info = CampaignInfo(
                campaign_dir, campaign.procedure.name, campaign.station.name, bool(journal.meta()["dry_run"])
            )
            revision = itertools.count()
            console = Console(
                listener,
                campaign_dir,
                lambda: journal_state(info, plan, journal),
                # Another process writes the journal: each push period reads it again.
                lambda: next(revision),
                say=_say,
            )
            try:
                await console.start()
                await stop.wait()
            finally:
                await console.close()
                for signum in (signal.SIGINT, signal.SIGTERM):
                    loop.remove_signal_handler(signum)

    eventloop.run(main())


def describe_event(event: Event) -> str:
    """``2026-01-01T00:25:00Z soak: point=0 setpoint_c=-10.0 phase="start"``: the time in UTC, the kind,
    the details as ``key=value`` (texts in quotes, so that a message with spaces stays one value)."""
    moment = datetime.fromtimestamp(event.t_ns // NS_PER_S, tz=UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    details = " ".join(
        f"{key}={json.dumps(value, ensure_ascii=False)}" for key, value in event.detail.items()
    )
    return f"{moment} {event.kind}: {details}" if details else f"{moment} {event.kind}"


def export_calibration_file(calibration_path: Path, fmt: str, out_dir: Path) -> list[Path]:
    from procedures.model.export import export_calibration

    calibration = Calibration.load(calibration_path)
    with contextlib.suppress(FileExistsError):
        out_dir.mkdir(parents=True)
    return export_calibration(calibration, fmt, out_dir)


__all__ = ["Campaign", "DeviceSet", "build_devices", "run_engine"]
