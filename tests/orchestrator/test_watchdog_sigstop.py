"""The table watchdog against a frozen orchestrator (issue 6): real time is needed, so this runs
``fogcal run`` against a separate ``fogcal simulate`` process.

While the table spins, the ``fogcal run`` process is frozen with SIGSTOP; the simulated table must stop
by itself (fault 2 WATCHDOG, at rest), which the test sees from its own Modbus connection. After SIGCONT
the engine notices the fault and pauses safely (exit 3); ``fogcal resume`` then completes the campaign
against the same, still running, simulated station.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from drivers.table import TableFault, TableStatus
from tests.orchestrator.simulate_process import (
    SimulateProcess,
    TableProbe,
    fogcal,
    running_simulate,
    stop_process,
)

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

PROCEDURE = Path(__file__).parent / "procedures" / "realtime.yaml"
# 15 min of lab time per run: some 20 s of real time each way. The frame loss a loaded machine causes at
# this speed is rare, and the engine measures such a segment again (max_loss_fraction).
SPEED = 50.0
RUN_TIMEOUT_S = 240.0
SPIN_TIMEOUT_S = 120.0
TRIP_TIMEOUT_S = 30.0
EXIT_RESUMABLE = 3


def wait_for(
    probe: TableProbe, done: Any, timeout_s: float, what: str, run: subprocess.Popen[bytes]
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        state = probe.snapshot()
        if done(state):
            return state
        if run.poll() is not None:
            raise AssertionError(f"fogcal run exited ({run.returncode}) before {what}")
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not seen within {timeout_s:g} s (last state {state})")
        time.sleep(0.01)


def spinning(state: dict[str, Any]) -> bool:
    status = int(state["status"])
    return (
        bool(status & TableStatus.MOVING and status & TableStatus.WATCHDOG_OK)
        and abs(state["rate_dps"]) > 1.0
    )


def stopped_by_watchdog(state: dict[str, Any]) -> bool:
    return state["fault_code"] == TableFault.WATCHDOG.name and not int(state["status"]) & TableStatus.MOVING


def host_heartbeat(probe: TableProbe) -> tuple[int, int]:
    """The watchdog timeout (ms) and the host heartbeat, as the table holds them (holding 0 and 1)."""
    reply = probe.client.read_holding_registers(0, count=2, device_id=probe.unit_id)
    assert not reply.isError(), reply
    return int(reply.registers[0]), int(reply.registers[1])


def run_to_the_watchdog(sim: SimulateProcess, campaign: Path, log_dir: Path) -> tuple[int, str]:
    """Start ``fogcal run``, freeze it while the table spins, check the table stops itself, thaw it."""
    probe = TableProbe(sim.port("table"), sim.unit_id("table"))
    stderr_path = log_dir / "run.stderr"
    with stderr_path.open("wb") as stderr:
        run = subprocess.Popen(
            fogcal(
                "run",
                "--station",
                str(sim.station_path),
                "--procedure",
                str(PROCEDURE),
                "--out",
                str(campaign),
            ),
            stdout=subprocess.DEVNULL,
            stderr=stderr,
        )
    try:
        wait_for(probe, spinning, SPIN_TIMEOUT_S, "the table spinning under fogcal run", run)
        os.kill(run.pid, signal.SIGSTOP)
        try:
            timeout_ms, heartbeat = host_heartbeat(probe)
            assert timeout_ms == round(sim.station["table"]["watchdog_timeout_s"] * 1000)
            state = wait_for(probe, stopped_by_watchdog, TRIP_TIMEOUT_S, "the watchdog stop", run)
            # Nobody fed it: the heartbeat the frozen host wrote last is still there.
            assert host_heartbeat(probe)[1] == heartbeat
            assert state["rate_dps"] == 0.0 and state["status"] & TableStatus.FAULT
            assert not state["status"] & TableStatus.WATCHDOG_OK
            assert run.poll() is None
        finally:
            os.kill(run.pid, signal.SIGCONT)
        code = run.wait(RUN_TIMEOUT_S)
    finally:
        stop_process(run)
        probe.close()
    return code, stderr_path.read_text(errors="replace")


def test_frozen_run_is_stopped_by_the_table_watchdog_and_resumes(tmp_path: Path) -> None:
    campaign = tmp_path / "campaign"
    with running_simulate(tmp_path / "simulate", speed=SPEED, seed=3) as sim:
        code, stderr = run_to_the_watchdog(sim, campaign, tmp_path)
        assert code == EXIT_RESUMABLE, stderr[-3000:]
        # The engine names the fault by its code (2) or its name.
        assert re.search(rf"fault ({int(TableFault.WATCHDOG)}\b|WATCHDOG)", stderr), stderr[-3000:]
        assert "fogcal resume" in stderr, stderr[-3000:]
        assert not (campaign / "calibration.json").exists()

        resumed = subprocess.run(
            fogcal("resume", str(campaign)),
            capture_output=True,
            text=True,
            timeout=RUN_TIMEOUT_S,
            check=False,
        )
        assert resumed.returncode in (0, 4), resumed.stderr[-3000:]
        assert (campaign / "calibration.json").is_file()
        probe = TableProbe(sim.port("table"), sim.unit_id("table"))
        try:
            final = probe.snapshot()
        finally:
            probe.close()
        assert final["fault_code"] == TableFault.NONE.name
        assert not int(final["status"]) & (TableStatus.MOVING | TableStatus.ENABLED)
    assert sim.process.returncode == 0, sim.stderr()
