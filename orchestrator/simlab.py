"""The entry points that start the simulated lab: ``fogcal dry-run``, ``fogcal simulate``, and the resume
of a dry-run. This is the only module of the orchestrator that imports ``simulators`` (import-linter).

A dry-run is a lab run with the far end swapped: the same drivers talk real Modbus TCP on 127.0.0.1 and
read real bytes from a pty, but the clock is virtual, so a day-long campaign takes a minute and the same
seed gives the same numbers.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import yaml

from drivers.clock import NS_PER_S, RealClock, VirtualClock
from drivers.config import validate_data
from drivers.operator import FixtureOperator, Operator, OperatorResponse, PoseRequest
from drivers.station import Station
from orchestrator.cli import EXIT_OK, UsageError
from orchestrator.commands import (
    Campaign,
    build_devices,
    ensure_new_campaign_dir,
    load_procedure_text,
    read_text,
    resolve_procedure_path,
    run_engine,
    setup_logging,
    sha256_text,
    software_version,
    write_campaign_inputs,
)
from orchestrator.engine import write_atomic
from orchestrator.journal import Journal
from orchestrator.terminal_operator import TerminalOperator
from procedures.plan import build_plan
from procedures.schema import check_against_station
from simulators.lab import SimLab
from simulators.truth import default_truth, load_truth, parse_truth

TRUTH_FILE = "truth.yaml"
TRUTH_AT_POINTS_FILE = "truth_at_points.json"
# Several world seconds per clock step keep the pty busy without holding much in memory.
DRY_RUN_MAX_STEP_S = 1.0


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


class PromptedFixture:
    """``--operator prompt``: a person confirms each flip, then the simulated fixture takes it."""

    def __init__(self, fixture: FixtureOperator) -> None:
        self._terminal = TerminalOperator(operator_name="dry-run operator")
        self._fixture = fixture

    async def request_pose(self, request: PoseRequest) -> OperatorResponse:
        answer = await self._terminal.request_pose(request)
        if answer.response != "done":
            return answer
        return await self._fixture.request_pose(request)

    async def close(self) -> None:
        await self._fixture.close()


def _station_model(lab: SimLab, text_name: str) -> tuple[Station, str]:
    station_dict = lab.station()
    text = yaml.safe_dump(station_dict, sort_keys=False)
    return validate_data(Station, station_dict, text_name), text


def _operator_for(lab: SimLab, mode: str) -> Operator:
    fixture = FixtureOperator("127.0.0.1", lab.fixture_port)
    return fixture if mode == "auto" else PromptedFixture(fixture)


def write_truth_at_points(campaign_dir: Path, lab: SimLab, journal: Journal) -> None:
    """The truth at each fitted point's IMU temperature, in the shape of a calibration.json point."""
    points: list[dict[str, Any]] = []
    for index, point in journal.points():
        temp_c = point.get("imu_temperature_c")
        if temp_c is None:
            continue
        truth = lab.world.truth_at(float(temp_c))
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
    write_atomic(campaign_dir / TRUTH_AT_POINTS_FILE, text + "\n")


async def _run_dry(
    campaign: Campaign, journal: Journal, lab: SimLab, clock: VirtualClock, operator_mode: str
) -> int:
    """Run the engine against a started lab; the station is the lab's, its ports and pty of this run."""
    station, _ = _station_model(lab, str(campaign.dir / "station.yaml"))
    devices = build_devices(station, clock, operator=_operator_for(lab, operator_mode))
    # The simulated IMU's counter starts at 0 with the world: the sample-time anchor is exact.
    devices.devices.imu.set_anchor(lab.world.start_ns, 0)
    lab.attach_reader(clock, devices.devices.imu)
    live = Campaign(campaign.dir, campaign.procedure_text, campaign.station_text, campaign.procedure, station)
    code = await run_engine(live, journal, devices)
    write_truth_at_points(campaign.dir, lab, journal)
    return code


def dry_run(
    *, procedure: str, truth_path: Path | None, seed: int, epoch: str, out_dir: Path, operator: str
) -> int:
    start_ns = parse_epoch(epoch)
    procedure_path = resolve_procedure_path(procedure)
    procedure_text = read_text(procedure_path)
    proc = load_procedure_text(procedure_text, str(procedure_path))
    truth = load_truth(truth_path) if truth_path is not None else default_truth()
    truth_text = truth.to_yaml()
    ensure_new_campaign_dir(out_dir)

    async def main() -> int:
        clock = VirtualClock(start_ns, max_step_s=DRY_RUN_MAX_STEP_S)
        lab = SimLab(truth, seed, clock)
        await lab.start()
        try:
            station, station_text = _station_model(lab, str(out_dir / "station.yaml"))
            check_against_station(proc, station)
            campaign = Campaign(out_dir, procedure_text, station_text, proc, station)
            write_campaign_inputs(campaign)
            write_atomic(out_dir / TRUTH_FILE, truth_text)
            setup_logging(out_dir)
            journal = Journal.create(
                out_dir,
                {
                    "procedure_sha256": campaign.procedure_sha256,
                    "station_sha256": campaign.station_sha256,
                    "procedure_name": proc.name,
                    "dry_run": True,
                    "seed": seed,
                    "epoch_ns": start_ns,
                    "truth_sha256": sha256_text(truth_text),
                    "software_version": software_version(),
                    "created_ns": start_ns,
                },
            )
            try:
                return await _run_dry(campaign, journal, lab, clock, operator)
            finally:
                journal.close()
        finally:
            await lab.stop()

    return asyncio.run(main())


def _last_pose(campaign: Campaign, journal: Journal) -> str | None:
    done = set(journal.done_steps())
    pose = None
    for step in build_plan(campaign.procedure):
        if step.id in done and step.kind in {"pose", "rate", "static", "noise"}:
            pose = step.pose
    return pose


def resume_dry_run(campaign: Campaign, journal: Journal) -> int:
    """Restart the simulators from the recorded truth and seed, on a clock continuing the journal's."""
    meta = journal.meta()
    truth_path = campaign.dir / TRUTH_FILE
    truth = parse_truth(read_text(truth_path), name=str(truth_path))
    seed = int(meta.get("seed", 1))
    restarts = sum(1 for event in journal.events() if event.kind == "resume")
    # A new power-on of the simulated lab: a fresh noise stream, the fixture where it was left.
    world_seed = seed + 1_000_003 * (restarts + 1)
    start_ns = journal.last_time_ns() + NS_PER_S
    journal.log_event(start_ns, "resume", {"world_seed": world_seed})
    pose = _last_pose(campaign, journal)

    async def main() -> int:
        clock = VirtualClock(start_ns, max_step_s=DRY_RUN_MAX_STEP_S)
        lab = SimLab(truth, world_seed, clock, initial_pose=pose)
        await lab.start()
        try:
            return await _run_dry(campaign, journal, lab, clock, "auto")
        finally:
            await lab.stop()

    return asyncio.run(main())


def simulate(*, truth_path: Path | None, seed: int, speed: float) -> int:
    """``fogcal simulate``: the simulated station as a long-lived process in scaled real time."""
    if speed <= 0:
        raise UsageError(f"--speed {speed}: must be > 0")
    truth = load_truth(truth_path) if truth_path is not None else default_truth()

    async def main() -> int:
        clock = RealClock(speed=speed)
        lab = SimLab(truth, seed, clock)
        await lab.start()
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, stop.set)
        try:
            lab.start_realtime_imu()
            sys.stdout.write("# fogcal simulate: station file for 'fogcal run --station'\n")
            sys.stdout.write(lab.station_yaml(clock_speed=speed))
            sys.stdout.flush()
            await stop.wait()
        finally:
            for signum in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(signum)
            with contextlib.suppress(Exception):
                await lab.stop()
        return EXIT_OK

    return asyncio.run(main())
