"""A ``fogcal simulate`` process for the tests that need real time, and independent clients of it.

The station is parsed from the process's stdout (the YAML ends with ``...``); the process is stopped by
its PID (SIGTERM, then SIGKILL if it does not exit in time). The table is read from the test process with
a plain pymodbus client and decoded with the same register map the driver uses.
"""

from __future__ import annotations

import os
import re
import select
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from pymodbus.client import ModbusTcpClient

from drivers.regmap import load_register_map
from drivers.table import DEFAULT_TABLE_PROFILE, TableMap, table_map

MBPOLL = shutil.which("mbpoll")
STARTUP_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 20.0
YAML_END = b"\n...\n"


def fogcal(*args: str) -> list[str]:
    """The command line of a ``fogcal`` sub-command run with this interpreter."""
    return [sys.executable, "-m", "orchestrator.cli", *args]


@dataclass
class SimulateProcess:
    """A running ``fogcal simulate`` and the station file it printed."""

    process: subprocess.Popen[bytes]
    station: dict[str, Any]
    station_path: Path
    stderr_path: Path

    def port(self, device: str) -> int:
        return int(self.station[device]["transport"]["port"])

    def unit_id(self, device: str) -> int:
        return int(self.station[device]["transport"]["unit_id"])

    def stop(self, signum: signal.Signals = signal.SIGTERM) -> int:
        """Signal the process by PID and return its exit code (killed if it does not exit in time)."""
        if self.process.poll() is None:
            self.process.send_signal(signum)
            try:
                self.process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(STOP_TIMEOUT_S)
        if self.process.stdout is not None:
            self.process.stdout.close()
        return int(self.process.returncode)

    def stderr(self) -> str:
        return self.stderr_path.read_text(encoding="utf-8", errors="replace")


def start_simulate(
    directory: Path,
    *,
    speed: float,
    seed: int = 1,
    truth: Path | None = None,
    chamber: str | None = None,
    table_profile: str | None = None,
    imu_layout: str | None = None,
) -> SimulateProcess:
    """Start ``fogcal simulate`` and wait for its station; write it to ``directory/station.yaml``."""
    directory.mkdir(parents=True, exist_ok=True)
    stderr_path = directory / "simulate.stderr"
    truth_args = [] if truth is None else ["--truth", str(truth)]
    if chamber is not None:
        truth_args += ["--chamber", chamber]
    if table_profile is not None:
        truth_args += ["--table-profile", table_profile]
    if imu_layout is not None:
        truth_args += ["--imu-layout", imu_layout]
    with stderr_path.open("wb") as stderr:
        process = subprocess.Popen(
            fogcal("simulate", "--speed", f"{speed:g}", "--seed", str(seed), *truth_args),
            stdout=subprocess.PIPE,
            stderr=stderr,
        )
    assert process.stdout is not None
    text = b""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    try:
        while YAML_END not in text:
            remaining = deadline - time.monotonic()
            ready, _, _ = select.select([process.stdout], [], [], max(0.0, remaining))
            if not ready:
                raise AssertionError(f"fogcal simulate printed no station in {STARTUP_TIMEOUT_S:g} s")
            chunk = os.read(process.stdout.fileno(), 65536)
            if not chunk:
                process.wait(STOP_TIMEOUT_S)
                raise AssertionError(
                    f"fogcal simulate exited ({process.returncode}) before printing a station: "
                    + stderr_path.read_text(errors="replace")[-2000:]
                )
            text += chunk
    except BaseException:
        if process.poll() is None:
            process.kill()
            process.wait(STOP_TIMEOUT_S)
        process.stdout.close()
        raise
    station_path = directory / "station.yaml"
    station_path.write_bytes(text)
    return SimulateProcess(process, yaml.safe_load(text.decode()), station_path, stderr_path)


@contextmanager
def running_simulate(
    directory: Path, *, speed: float, seed: int = 1, truth: Path | None = None
) -> Iterator[SimulateProcess]:
    sim = start_simulate(directory, speed=speed, seed=seed, truth=truth)
    try:
        yield sim
    finally:
        sim.stop()


def stop_process(process: subprocess.Popen[Any]) -> None:
    """Stop a child (its PID only) that a failed test left running."""
    if process.poll() is None:
        process.send_signal(signal.SIGCONT)
        process.terminate()
        try:
            process.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(STOP_TIMEOUT_S)


# -- independent clients --------------------------------------------------------------------------------


def mbpoll(port: int, *args: str) -> subprocess.CompletedProcess[str]:
    """Debian mbpoll once against 127.0.0.1:``port``, unit 1, PDU (0-based) addresses."""
    assert MBPOLL is not None
    command = [MBPOLL, "-m", "tcp", "-p", str(port), "-a", "1", "-0", "-1", "-o", "2", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=30, check=False)


def mbpoll_values(result: subprocess.CompletedProcess[str]) -> dict[int, str]:
    """``[address]: value`` lines of an mbpoll read."""
    assert result.returncode == 0, result.stdout + result.stderr
    return {int(a): v for a, v in re.findall(r"^\[(\d+)\]:\s+(\S+)", result.stdout, re.MULTILINE)}


class TableProbe:
    """Reads the table's input-register snapshot from the test process (its own Modbus connection)."""

    def __init__(self, port: int, unit_id: int = 1, profile: str = DEFAULT_TABLE_PROFILE) -> None:
        self.map: TableMap = table_map(load_register_map("table", profile))
        self.unit_id = unit_id
        self.client = ModbusTcpClient("127.0.0.1", port=port, timeout=2.0)
        if not self.client.connect():
            raise AssertionError(f"cannot connect to the simulated table on port {port}")

    def snapshot(self) -> dict[str, Any]:
        reply = self.client.read_input_registers(
            self.map.snapshot_address, count=self.map.snapshot_count, device_id=self.unit_id
        )
        assert not reply.isError(), reply
        state = self.map.decode_snapshot(list(reply.registers))
        state["status"] = self.map.canonical_status(int(state["status"]))  # as drivers.table.TableStatus
        return state

    def close(self) -> None:
        self.client.close()
