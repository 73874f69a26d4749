"""Show that each fault test fails without the handling it checks (issue 6: "a test that fails without").

Every mutant switches off one piece of fault handling with a textual edit of a copy of the repository,
then runs the tests that claim to check that handling; the mutant must be killed (a test fails). The
working tree is never touched. Prints one row per mutant and exits 1 if any survives.

    python tools/fault_mutants.py            # every mutant (about 10 minutes on 2 cores)
    python tools/fault_mutants.py --only crc loss_remeasure
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MODBUS = "tests/orchestrator/test_faults_modbus.py"
DEVICES = "tests/orchestrator/test_faults_devices.py"
IMU = "tests/orchestrator/test_faults_imu.py"
LINK = "tests/drivers/test_modbus.py"
TABLE = "tests/drivers/test_table_contract.py"


@dataclass(frozen=True)
class Mutant:
    name: str
    handling: str
    path: str
    edits: tuple[tuple[str, str], ...]
    tests: tuple[str, ...]


MUTANTS = (
    Mutant(
        "read_retries",
        "Modbus reads are retried (lost and late replies)",
        "drivers/modbus.py",
        (("attempts = 1 + self.read_retries", "attempts = 1"),),
        (
            f"{LINK}::test_dropped_replies_are_retried_and_counted",
            f"{MODBUS}::test_lost_and_late_replies_are_retried_and_the_campaign_completes",
        ),
    ),
    Mutant(
        "write_read_back",
        "an unanswered write is resolved by reading it back, never repeated",
        "drivers/modbus.py",
        (
            (
                """                if read_back != registers:
                    raise self._error(
                        f"{what}: {exc}; read-back""",
                """                if False:
                    raise self._error(
                        f"{what}: {exc}; read-back""",
            ),
        ),
        (
            f"{LINK}::test_write_is_never_repeated_and_an_unanswered_one_is_resolved_by_read_back",
            f"{LINK}::test_an_unanswered_write_that_did_not_arrive_is_an_error_not_a_repeat",
        ),
    ),
    Mutant(
        "exception_replies",
        "an exception reply is an answer raised with its code, never a value",
        "drivers/modbus.py",
        (("        if response.isError():", "        if False:"),),
        (f"{MODBUS}::test_exception_replies_are_a_safe_pause_naming_the_exception",),
    ),
    Mutant(
        "reconnect",
        "a cut link is reconnected",
        "drivers/modbus.py",
        (
            (
                "        if self._next_backoff_s > 0:\n            await asyncio.sleep(self._next_backoff_s)",
                "        if self._has_connected:\n            return False\n"
                "        if self._next_backoff_s > 0:\n            await asyncio.sleep(self._next_backoff_s)",
            ),
        ),
        (
            f"{LINK}::test_reconnects_after_the_device_restarts",
            f"{LINK}::test_disconnect_window_closes_the_connection_and_the_link_recovers",
            f"{MODBUS}::test_a_link_cut_for_30_s_is_ridden_out_or_paused_and_resumed",
        ),
    ),
    Mutant(
        "command_sequence",
        "a command whose reply was lost is resolved by its acknowledgement, not sent again",
        "drivers/table.py",
        (
            (
                "            for attempt in range(1, self.command_attempts + 1):\n                try:",
                "            for attempt in range(1, self.command_attempts + 1):\n"
                "                sequence = (self._ack + 1) & 0xFFFF\n"
                "                address, registers = self._command_registers(command, params, sequence)\n"
                "                try:",
            ),
            (
                '                    if int(snapshot["ack_sequence"]) == sequence:',
                "                    if False:",
            ),
        ),
        (
            f"{TABLE}::test_lost_reply_is_resolved_by_the_acknowledgement_not_a_resend",
            f"{MODBUS}::test_a_command_whose_reply_was_lost_is_not_sent_again",
        ),
    ),
    Mutant(
        "device_fault_pause",
        "a device that stops answering ends in a safe pause (exit 3, hardware safe); both layers: the "
        "poll's fault and a failed command's",
        "orchestrator/engine.py",
        (
            (
                '            self._set_fault(DeviceFault(f"chamber stopped answering: {exc}"))',
                "            pass",
            ),
            (
                "            await self._safe_stop(exc)\n            raise DeviceFault(str(exc)) from exc",
                "            raise RuntimeError(str(exc)) from exc",
            ),
        ),
        (f"{MODBUS}::test_a_chamber_that_stops_answering_for_good_is_a_safe_pause",),
    ),
    Mutant(
        "crc",
        "frames failing their CRC-32 are rejected and counted",
        "drivers/frames.py",
        (('    if layout.checksum.kind == "none":', "    if True:"),),
        (
            f"{IMU}::test_bad_frames_are_rejected_and_counted_in_the_segment_records",
            f"{IMU}::test_no_corrupted_sample_is_ever_fitted",
        ),
    ),
    Mutant(
        "lost_frames_counted",
        "gaps in the frame counter are counted as lost frames",
        "drivers/imu.py",
        (("        lost = int(steps.sum()) - int(steps.size) + wraps * self.modulus", "        lost = 0"),),
        (
            f"{IMU}::test_bad_frames_are_rejected_and_counted_in_the_segment_records",
            f"{IMU}::test_a_segment_above_the_loss_limit_is_measured_again",
        ),
    ),
    Mutant(
        "loss_remeasure",
        "a segment above the loss limit is measured again",
        "orchestrator/engine.py",
        (("            if loss <= limit:", "            if True:"),),
        (f"{IMU}::test_a_segment_above_the_loss_limit_is_measured_again",),
    ),
    Mutant(
        "counter_jump",
        "sample times follow the device's time after a counter jump",
        "drivers/imu.py",
        (("        if newest_ns is not None and t_ns[-1] > newest_ns:", "        if False:"),),
        (
            "tests/drivers/test_imu_contract.py::test_exact_anchor_recovers_from_a_counter_jump_at_the_"
            "writers_bound",
            f"{IMU}::test_sample_times_stay_true_after_a_counter_jump",
        ),
    ),
    Mutant(
        "chamber_alarm",
        "a chamber alarm stops the campaign under control",
        "orchestrator/engine.py",
        (("        if state.alarm:", "        if False:"),),
        (f"{DEVICES}::test_a_chamber_alarm_mid_segment_stops_under_control_and_safe",),
    ),
    Mutant(
        "table_fault",
        "a table fault or e-stop stops the campaign under control (also after a watchdog stop)",
        "orchestrator/engine.py",
        (("        if state.estop or state.faulted:", "        if False:"),),
        (
            f"{DEVICES}::test_an_estop_mid_segment_stops_and_leaves_the_chamber_safe",
            f"{DEVICES}::test_a_drive_fault_in_the_resumed_campaign_stops_it_again",
            "tests/orchestrator/test_watchdog_sigstop.py::test_frozen_run_is_stopped_by_the_table_watchdog_"
            "and_resumes",
        ),
    ),
    Mutant(
        "safe_state",
        "the chamber goes to the station's safe state on a stop",
        "orchestrator/engine.py",
        (
            (
                "            if safe.setpoint_c is not None:\n                await",
                "            if False:\n                await",
            ),
        ),
        (
            f"{DEVICES}::test_an_estop_mid_segment_stops_and_leaves_the_chamber_safe",
            f"{DEVICES}::test_a_chamber_alarm_mid_segment_stops_under_control_and_safe",
        ),
    ),
    Mutant(
        "turn_timeout",
        "a table that stalls without a fault ends in a safe pause",
        "orchestrator/engine.py",
        (("            turn_timeout_s,\n", "            None,\n"),),
        (f"{DEVICES}::test_a_table_that_stalls_silently_is_a_safe_pause",),
    ),
    Mutant(
        "frozen_controller",
        "a table controller that hangs while its Modbus side answers ends in a safe pause",
        "drivers/table.py",
        (("        if now_ns - last[1] > limit_ns:\n", "        if False:\n"),),
        (
            f"{TABLE}::test_a_controller_that_freezes_while_it_answers_is_reported",
            f"{DEVICES}::test_a_table_controller_that_freezes_is_a_safe_pause_that_asks_for_the_estop",
        ),
    ),
    Mutant(
        "watchdog_heartbeat",
        "the host feeds the table watchdog; a frozen host's table stops by itself",
        "drivers/table.py",
        (
            (
                "        self._heartbeat = self.clock.every(self.heartbeat_period_s, self._feed_heartbeat, "
                'name="heartbeat")',
                "        self._heartbeat = None",
            ),
        ),
        (f"{TABLE}::test_enable_arms_watchdog_and_feeds_heartbeat",),
    ),
)


def _copy_repository(destination: Path) -> None:
    files = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split()
    for name in files:
        source = ROOT / name
        if source.is_file():
            target = destination / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)


def _apply(copy: Path, mutant: Mutant) -> None:
    path = copy / mutant.path
    text = path.read_text(encoding="utf-8")
    for old, new in mutant.edits:
        if text.count(old) != 1:
            count = text.count(old)
            raise SystemExit(f"{mutant.name}: the text to change occurs {count} times in {mutant.path}")
        text = text.replace(old, new)
    path.write_text(text, encoding="utf-8")


def _run(copy: Path, mutant: Mutant) -> tuple[bool, float, str]:
    started = time.perf_counter()
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-x",
            "-p",
            "no:cacheprovider",
            "--timeout",
            "600",
            *mutant.tests,
        ],
        cwd=copy,
        capture_output=True,
        text=True,
    )
    lines = [line for line in result.stdout.splitlines() if line.strip()]
    return result.returncode != 0, time.perf_counter() - started, lines[-1] if lines else ""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", metavar="NAME", help="mutants to run (default: all)")
    args = parser.parse_args(argv)
    chosen = [m for m in MUTANTS if not args.only or m.name in args.only]
    unknown = set(args.only or ()) - {m.name for m in MUTANTS}
    if unknown:
        print(f"unknown mutants: {', '.join(sorted(unknown))}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="fogcal-mutant-baseline-") as tmp:
        _copy_repository(Path(tmp))
        baseline = Mutant("baseline", "", "", (), tuple(dict.fromkeys(t for m in chosen for t in m.tests)))
        failed, seconds, last = _run(Path(tmp), baseline)
    if failed:
        print(f"the unchanged tests fail already ({seconds:.0f} s): {last}", file=sys.stderr)
        return 1
    print(f"baseline: the {len(baseline.tests)} tests pass unchanged ({seconds:.0f} s)")
    survivors = 0
    print(f"{'mutant':20} {'result':8} {'time':>6}  handling switched off / pytest's last line")
    for mutant in chosen:
        with tempfile.TemporaryDirectory(prefix=f"fogcal-mutant-{mutant.name}-") as tmp:
            copy = Path(tmp)
            _copy_repository(copy)
            _apply(copy, mutant)
            killed, seconds, last = _run(copy, mutant)
        survivors += not killed
        print(f"{mutant.name:20} {'killed' if killed else 'SURVIVED':8} {seconds:5.0f}s  {mutant.handling}")
        print(f"{'':37}{last}")
    print(f"{len(chosen) - survivors} of {len(chosen)} mutants killed")
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
