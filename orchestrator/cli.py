"""``fogcal``: the command line, the top of the import graph (no module of ours imports it).

The sub-commands return what they did (an :class:`~orchestrator.outcome.Outcome`, lines to show, files
written) or raise a :class:`~drivers.errors.FogcalError`; only this module prints how a command ended
and maps that to an exit code (the table of ``drivers.errors``, docs/commands.md).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import traceback
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.errors import ExitCode, FogcalError, UsageError
from orchestrator.outcome import Ending, Outcome

if TYPE_CHECKING:
    from orchestrator.web.bind import Listener

log = logging.getLogger("fogcal")
# fogcal serve's port when --web is not given.
SERVE_DEFAULT_PORT = 8470


def _existing_file(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text}: no such file")
    return path


def _add_chamber_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--chamber",
        metavar="PROTOCOL",
        default="modbus",
        help="the simulated chamber controller: modbus (a Watlow F4T) or espec_p300 (default: modbus)",
    )


def _add_table_profile_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--table-profile",
        metavar="NAME",
        help="the simulated rate table: a profile name or YAML file (default: the table of "
        "drivers/TABLE_MAP.md)",
    )


def _add_imu_layout_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--imu-layout",
        metavar="NAME",
        help="the simulated IMU's serial frame layout: a built-in name or YAML file, sent at the truth's "
        "rate_hz (default: fogcal_sim)",
    )


def _existing_dir(text: str) -> Path:
    path = Path(text)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: no such directory")
    return path


def say_outcome(outcome: Outcome) -> ExitCode:
    """The last line(s) of a campaign run: complete, the failed quality checks, or why it stopped."""
    if outcome.ending is Ending.COMPLETED:
        print(f"fogcal: campaign complete: {outcome.calibration}")
    elif outcome.ending is Ending.QUALITY_FAILED:
        for failure in outcome.failures:
            print(f"fogcal: quality check failed: {failure}", file=sys.stderr)
    elif outcome.ending is Ending.STOPPED:
        resume = f"fogcal resume {outcome.directory}"
        print(f"fogcal: stopped: {outcome.reason}. Resume with: {resume}", file=sys.stderr)
    else:
        print(f"fogcal: {outcome.directory}: campaign already complete; nothing to do")
    return outcome.exit_code


def say_refusal(exc: FogcalError) -> ExitCode:
    """One line for an error the user can act on; its exit code."""
    print(f"fogcal: {exc.one_line()}", file=sys.stderr)
    return exc.exit_code


def _campaign_ended(outcome: Outcome) -> ExitCode:
    """Say how a campaign ended; after one that ran to its end, write its report. A failing report never
    changes the campaign's exit code (the data and calibration.json are already on disk)."""
    code = say_outcome(outcome)
    if not outcome.ran_to_the_end:
        return code
    from orchestrator.report import write_report

    try:
        print(f"fogcal: report: {write_report(outcome.directory)}")
    except Exception as exc:
        log.exception("report failed")
        retry = f"fogcal report {outcome.directory}"
        print(f"fogcal: the report could not be written ({exc}); try '{retry}'", file=sys.stderr)
    return code


def _add_web_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--web",
        metavar="[HOST:]PORT",
        help="serve the web console there while the campaign runs (HOST default 127.0.0.1; on any other "
        "address a token is needed, docs/web-console.md)",
    )


@contextlib.contextmanager
def _web_listener(text: str | None) -> Iterator[Listener | None]:
    """The console's socket, bound before anything else: a bad ``--web`` or a port in use is refused
    before the command does anything."""
    if text is None:
        yield None
        return
    from orchestrator.web.bind import open_listener

    listener = open_listener(text)
    try:
        yield listener
    finally:
        listener.close()


def _cmd_run(args: argparse.Namespace) -> int:
    from orchestrator.commands import run_campaign

    outcome = run_campaign(
        station_path=args.station, procedure=args.procedure, out_dir=args.out, web=args.web_listener
    )
    return _campaign_ended(outcome)


def _cmd_dry_run(args: argparse.Namespace) -> int:
    from drivers.frames import SIMULATED_LAYOUT
    from drivers.table import DEFAULT_TABLE_PROFILE
    from orchestrator.simlab import dry_run

    outcome = dry_run(
        procedure=args.procedure,
        truth_path=args.truth,
        seed=args.seed,
        epoch=args.epoch,
        out_dir=args.out,
        operator=args.operator,
        chamber=args.chamber,
        lab_timing=args.lab_timing,
        table_profile=args.table_profile or DEFAULT_TABLE_PROFILE,
        imu_layout=args.imu_layout or SIMULATED_LAYOUT,
        web=args.web_listener,
        imus=args.imus,
    )
    return _campaign_ended(outcome)


def _cmd_resume(args: argparse.Namespace) -> int:
    """A dry-run restarts its simulated lab, a lab run reconnects to the station."""
    from orchestrator.commands import (
        open_campaign_for_resume,
        refresh_summary,
        resume_lab_run,
        unit_campaign_for_resume,
    )

    # With --unit the unit's own campaign directory is resumed, as a campaign of one unit.
    directory = args.dir if args.unit is None else unit_campaign_for_resume(args.dir, args.unit)
    opened = open_campaign_for_resume(directory, remeasure=args.remeasure)
    if opened is None:
        return say_outcome(Outcome.nothing_to_do(directory))
    campaign, journal = opened
    with journal:
        if journal.meta()["dry_run"]:
            # Only a dry-run loads the simulators.
            from orchestrator.simlab import resume_dry_run

            outcome = resume_dry_run(campaign, journal, web=args.web_listener)
        else:
            outcome = resume_lab_run(campaign, journal, web=args.web_listener)
    code = _campaign_ended(outcome)
    if args.unit is not None and outcome.ran_to_the_end:
        from orchestrator.report import write_report

        print(f"fogcal: summary: {refresh_summary(args.dir)}")
        print(f"fogcal: report: {write_report(args.dir)}")
    return code


def _cmd_serve(args: argparse.Namespace) -> int:
    from orchestrator.commands import serve_campaign

    serve_campaign(args.dir, args.web_listener)
    print("fogcal serve: stopped", file=sys.stderr)
    return ExitCode.OK


def _cmd_status(args: argparse.Namespace) -> int:
    from orchestrator.commands import campaign_status

    print("\n".join(campaign_status(args.dir)))
    return ExitCode.OK


def _cmd_simulate(args: argparse.Namespace) -> int:
    from drivers.frames import SIMULATED_LAYOUT
    from drivers.table import DEFAULT_TABLE_PROFILE
    from orchestrator.simlab import simulate

    summary = simulate(
        truth_path=args.truth,
        seed=args.seed,
        speed=args.speed,
        chamber=args.chamber,
        table_profile=args.table_profile or DEFAULT_TABLE_PROFILE,
        imu_layout=args.imu_layout or SIMULATED_LAYOUT,
    )
    print(f"fogcal simulate: stopped; {summary}", file=sys.stderr)
    return ExitCode.OK


def _cmd_report(args: argparse.Namespace) -> int:
    from orchestrator.report import write_report

    print(f"fogcal: wrote {write_report(args.dir)}")
    return ExitCode.OK


def _cmd_check(args: argparse.Namespace) -> int:
    from orchestrator.checks import check_files

    if args.probe and args.station is None:
        raise UsageError("--probe needs --station: the station whose devices to probe")
    print("\n".join(check_files(args.procedure, args.station)))
    if args.probe:
        from orchestrator.bringup import probe_station

        print(f"fogcal: {probe_station(args.station, _show)}")
    return ExitCode.OK


def _cmd_fit(args: argparse.Namespace) -> int:
    from orchestrator.refit import fit_campaign

    outcome = fit_campaign(args.dir)
    print(f"fogcal: wrote {outcome.calibration}")
    for failure in outcome.failures:
        print(f"fogcal: quality check failed: {failure}", file=sys.stderr)
    return outcome.exit_code


def _cmd_compensate(args: argparse.Namespace) -> int:
    from orchestrator.refit import compensate_mcap

    count = compensate_mcap(args.calibration, args.input, args.output)
    print(f"fogcal: wrote {args.output} ({count} compensated samples)")
    return ExitCode.OK


def _cmd_export(args: argparse.Namespace) -> int:
    from orchestrator.commands import export_calibration_file

    for path in export_calibration_file(args.calibration, args.format, args.out):
        print(f"fogcal: wrote {path}")
    return ExitCode.OK


def _show(line: str) -> None:
    print(line, flush=True)


def _cmd_table(args: argparse.Namespace) -> int:
    from orchestrator import bringup

    if args.action == "status":
        last = bringup.table_status(args.station, _show)
    elif args.action == "stop":
        last = bringup.table_stop(args.station, _show)
    else:
        last = bringup.table_rate(args.station, args.rate, revs=args.revs, accel_dps2=args.accel, show=_show)
    print(f"fogcal: {last}")
    return ExitCode.OK


def _cmd_chamber(args: argparse.Namespace) -> int:
    from orchestrator import bringup

    if args.action == "status":
        last = bringup.chamber_status(args.station, _show)
    else:
        last = bringup.chamber_set(args.station, args.setpoint, wait=args.wait, show=_show)
    print(f"fogcal: {last}")
    return ExitCode.OK


def _cmd_imu(args: argparse.Namespace) -> int:
    from orchestrator.bringup import imu_stream

    print(f"fogcal: {imu_stream(args.station, args.seconds, _show)}")
    return ExitCode.OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fogcal",
        description="Full-temperature calibration of FOG IMUs: run, rehearse, resume, fit, export.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(
        name: str, handler: Callable[[argparse.Namespace], int], help_text: str
    ) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(handler=handler)
        return p

    p = add("run", _cmd_run, "Run a campaign on the station's real (or separately simulated) hardware.")
    p.add_argument("--station", required=True, type=_existing_file, help="station file (YAML)")
    p.add_argument(
        "--procedure",
        default="full_temperature_tripartite",
        help="procedure file or built-in name (default: full_temperature_tripartite)",
    )
    p.add_argument("--out", required=True, type=Path, help="campaign directory to create")
    _add_web_option(p)

    p = add("dry-run", _cmd_dry_run, "Rehearse a campaign against the simulated lab on a virtual clock.")
    p.add_argument(
        "--procedure",
        default="full_temperature_tripartite",
        help="procedure file or built-in name (default: full_temperature_tripartite)",
    )
    p.add_argument(
        "--truth", type=_existing_file, help="simulator truth file (YAML); default: built-in truth"
    )
    p.add_argument("--seed", type=int, default=1, help="random seed of the simulated world (default: 1)")
    p.add_argument(
        "--epoch",
        default="2026-01-01T00:00:00Z",
        help="virtual clock start, ISO 8601 UTC (default: 2026-01-01T00:00:00Z)",
    )
    p.add_argument(
        "--out", type=Path, default=Path("runs/dry-run"), help="campaign directory (default: runs/dry-run)"
    )
    p.add_argument(
        "--operator",
        choices=("auto", "prompt", "web"),
        default="auto",
        help="auto: the simulated fixture flips itself; prompt: you confirm each flip at the terminal; "
        "web: you confirm each flip in the web console (--web, default a free port on 127.0.0.1)",
    )
    _add_chamber_option(p)
    p.add_argument(
        "--lab-timing",
        action="store_true",
        help="run the lab's read policy, sample-time fitting and check period, the IMU's bytes late by "
        "a seeded latency and jitter (slower; a resume keeps it)",
    )
    _add_table_profile_option(p)
    _add_imu_layout_option(p)
    _add_web_option(p)
    p.add_argument(
        "--imus",
        type=int,
        metavar="N",
        help="simulate N units (1 to 8) on the fixture, each at its own place with its own truth "
        "(default: the truth's units, or one)",
    )

    p = add("resume", _cmd_resume, "Resume an interrupted campaign where it stopped.")
    p.add_argument("dir", type=_existing_dir, help="campaign directory")
    p.add_argument("--remeasure", type=int, metavar="POINT", help="measure completed point POINT again")
    p.add_argument(
        "--unit",
        metavar="SERIAL",
        help="of a campaign of several units: measure what unit SERIAL missed when it failed",
    )
    _add_web_option(p)

    p = add("serve", _cmd_serve, "Serve a read-only web console of a campaign directory, running or done.")
    p.add_argument("dir", type=_existing_dir, help="campaign directory")
    p.add_argument(
        "--web",
        metavar="[HOST:]PORT",
        default=f"{SERVE_DEFAULT_PORT}",
        help=f"where to listen (default: 127.0.0.1:{SERVE_DEFAULT_PORT}; on any other address a token "
        "is needed, docs/web-console.md)",
    )

    p = add("status", _cmd_status, "Show a campaign's progress.")
    p.add_argument("dir", type=_existing_dir, help="campaign directory")

    p = add(
        "simulate", _cmd_simulate, "Run the simulated station as a long-lived process (scaled real time)."
    )
    p.add_argument("--truth", type=_existing_file, help="simulator truth file (YAML)")
    p.add_argument("--seed", type=int, default=1, help="random seed (default: 1)")
    p.add_argument("--speed", type=float, default=1.0, help="simulated seconds per real second (default: 1)")
    _add_chamber_option(p)
    _add_table_profile_option(p)
    _add_imu_layout_option(p)

    p = add("report", _cmd_report, "Write DIR/report.html: the calibration report (self-contained HTML).")
    p.add_argument("dir", type=_existing_dir, help="campaign directory")

    p = add("check", _cmd_check, "Validate a procedure (and a station) and show the plan, touching nothing.")
    p.add_argument(
        "--procedure",
        default="full_temperature_tripartite",
        help="procedure file or built-in name (default: full_temperature_tripartite)",
    )
    p.add_argument("--station", type=_existing_file, help="station file whose limits the procedure must fit")
    p.add_argument(
        "--probe",
        action="store_true",
        help="also connect to each of the station's devices and read its identity and state (moves nothing)",
    )

    p = add("fit", _cmd_fit, "Refit a campaign from DIR/data/*.mcap and write DIR/calibration.json.")
    p.add_argument("dir", type=_existing_dir, help="campaign directory")

    p = add("compensate", _cmd_compensate, "Write a copy of an MCAP file with a compensated /imu channel.")
    p.add_argument("calibration", type=_existing_file, help="a campaign's calibration file")
    p.add_argument("input", type=_existing_file, help="input MCAP file")
    p.add_argument("output", type=Path, help="output MCAP file")

    p = add("export", _cmd_export, "Export a calibration for firmware: JSON, CSV or C99 source.")
    p.add_argument("calibration", type=_existing_file, help="a campaign's calibration file")
    p.add_argument("--format", required=True, choices=("json", "csv", "c"), help="output format")
    p.add_argument("--out", required=True, type=Path, help="output directory")

    p = add("table", _cmd_table, "Bring-up: read, turn or stop the station's rate table by hand.")
    p.add_argument("--station", required=True, type=_existing_file, help="station file (YAML)")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    actions.add_parser("status", help="print angle, rate, status and identity")
    actions.add_parser("stop", help="stop the table and wait until it reads at rest")
    q = actions.add_parser("rate", help="turn at RATE °/s: N revolutions with --revs, else until Ctrl-C")
    q.add_argument("rate", type=float, metavar="RATE", help="rate in °/s (sign: direction)")
    q.add_argument("--revs", type=float, metavar="N", help="revolutions at rate, then stop")
    q.add_argument(
        "--accel",
        type=float,
        metavar="A",
        help="acceleration in °/s² (default: a procedure's default accel_dps2, at most the station's limit)",
    )

    p = add("chamber", _cmd_chamber, "Bring-up: read the station's chamber or set its temperature by hand.")
    p.add_argument("--station", required=True, type=_existing_file, help="station file (YAML)")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    actions.add_parser("status", help="print process value, set point, mode and alarms")
    q = actions.add_parser("set", help="write the set point, switch control on and leave it so")
    q.add_argument("setpoint", type=float, metavar="T", help="set point in °C")
    q.add_argument("--wait", action="store_true", help="wait until the air is within the soak tolerance")

    p = add("imu", _cmd_imu, "Bring-up: read the station's IMU stream.")
    p.add_argument("--station", required=True, type=_existing_file, help="station file (YAML)")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    q = actions.add_parser("stream", help="print decoded means, frames/s, rejected frames and counter gaps")
    q.add_argument("--seconds", type=float, metavar="N", help="stop after N seconds (default: at Ctrl-C)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Callable[[argparse.Namespace], int] = args.handler
    try:
        with _web_listener(getattr(args, "web", None)) as args.web_listener:
            return handler(args)
    except FogcalError as exc:
        if exc.exit_code is ExitCode.INTERNAL:
            return _internal_error(args, exc)
        return say_refusal(exc)
    except KeyboardInterrupt:
        print("fogcal: interrupted", file=sys.stderr)
        return ExitCode.STOPPED
    except Exception as exc:
        return _internal_error(args, exc)


def _internal_error(args: argparse.Namespace, exc: Exception) -> ExitCode:
    log_path = _write_crash_log(args, exc)
    print(f"fogcal: internal error: {type(exc).__name__}: {exc} (traceback in {log_path})", file=sys.stderr)
    return ExitCode.INTERNAL


def _write_crash_log(args: argparse.Namespace, exc: BaseException) -> Path:
    directory = getattr(args, "out", None) or getattr(args, "dir", None)
    target = Path(directory) if directory is not None and Path(directory).is_dir() else Path.cwd()
    from orchestrator.campaign_dir import CampaignDir

    log_path = CampaignDir(target).log
    try:
        with log_path.open("a", encoding="utf-8") as f:
            f.write("".join(traceback.format_exception(exc)))
    except OSError:
        log_path = Path("/dev/stderr")
        traceback.print_exception(exc)
    return log_path


if __name__ == "__main__":
    raise SystemExit(main())
