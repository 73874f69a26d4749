"""``fogcal simulate`` as a separate long-lived process, checked from outside with Debian mbpoll.

One simulated station runs for the module at 60× real time (the chamber's 5 °C/min ramp limit is then
5 °C per real second, so it visibly follows a new set point within seconds). mbpoll numbers references
from 0 with ``-0`` and reads float32 low word first by default, which is the Watlow F4T's word order;
the table's map is high word first (``-B``).
"""

from __future__ import annotations

import signal
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.station import load_station
from drivers.table import TableStatus
from tests.orchestrator.simulate_process import (
    MBPOLL,
    SimulateProcess,
    TableProbe,
    mbpoll,
    mbpoll_values,
    start_simulate,
)

pytestmark = pytest.mark.skipif(
    MBPOLL is None, reason="Debian mbpoll is not installed (apt-get install mbpoll)"
)

SPEED = 60.0
SP, PV, MODE = 2782, 2820, 2730
WATLOW_AUTO = 10
FOLLOW_TIMEOUT_S = 30.0


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimulateProcess]:
    process = start_simulate(tmp_path_factory.mktemp("simulate"), speed=SPEED, seed=5)
    try:
        yield process
    finally:
        assert process.stop() == 0, process.stderr()


def read_float(port: int, address: int) -> float:
    return float(
        mbpoll_values(mbpoll(port, "-r", str(address), "-c", "1", "-t", "4:float", "127.0.0.1"))[address]
    )


def test_printed_station_is_valid_and_points_at_the_process(sim: SimulateProcess) -> None:
    station = load_station(sim.station_path)
    assert station.clock_speed == SPEED
    assert station.chamber.transport.kind == "tcp" and station.chamber.transport.host == "127.0.0.1"
    assert station.chamber.transport.unit_id == 1 and station.chamber.profile == "watlow_f4t"
    assert station.table.transport.host == "127.0.0.1"
    assert station.imu.transport.kind == "serial" and Path(station.imu.transport.port).exists()
    assert station.operator.kind == "fixture" and station.operator.host == "127.0.0.1"
    # A watchdog that a run process can feed at this speed: half a second of real time.
    assert station.table.watchdog_timeout_s == pytest.approx(0.5 * SPEED)
    with socket.create_connection(("127.0.0.1", station.operator.port), timeout=5) as fixture:
        fixture.sendall(b"GET\n")
        assert fixture.makefile().readline().startswith("POSE ")


def test_mbpoll_reads_process_value_and_set_point_as_floats(sim: SimulateProcess) -> None:
    port = sim.port("chamber")
    setpoint_c = read_float(port, SP)
    air_c = read_float(port, PV)
    assert -70.0 <= setpoint_c <= 180.0
    assert abs(air_c - setpoint_c) < 10.0, (air_c, setpoint_c)
    # High word first reads a different number: the F4T's order really is low word first.
    swapped = mbpoll_values(mbpoll(port, "-r", str(SP), "-c", "1", "-t", "4:float", "-B", "127.0.0.1"))
    assert float(swapped[SP]) != pytest.approx(setpoint_c, abs=1e-3)


def test_mbpoll_writes_a_set_point_the_chamber_follows(sim: SimulateProcess) -> None:
    port = sim.port("chamber")
    start_c = read_float(port, PV)
    target_c = round(start_c) + 12.0
    written = mbpoll(port, "-r", str(SP), "-t", "4:float", "127.0.0.1", f"{target_c:g}")  # FC16
    assert written.returncode == 0 and "Written 1 references" in written.stdout, written.stdout
    assert read_float(port, SP) == pytest.approx(target_c, abs=1e-3)
    deadline = time.monotonic() + FOLLOW_TIMEOUT_S
    air_c = start_c
    while air_c < start_c + 2.0:
        assert time.monotonic() < deadline, f"the air stayed at {air_c:.2f} °C (from {start_c:.2f})"
        time.sleep(0.2)
        air_c = read_float(port, PV)
    assert air_c < target_c + 1.0


def test_mbpoll_writes_the_control_mode_with_one_register(sim: SimulateProcess) -> None:
    port = sim.port("chamber")
    written = mbpoll(port, "-r", str(MODE), "-t", "4", "127.0.0.1", str(WATLOW_AUTO))  # FC6
    assert written.returncode == 0 and "Written 1 references" in written.stdout, written.stdout
    assert mbpoll_values(mbpoll(port, "-r", str(MODE), "-c", "1", "-t", "4", "127.0.0.1"))[MODE] == "10"


def test_mbpoll_reads_the_table_status_and_commands_a_rate(sim: SimulateProcess) -> None:
    port = sim.port("table")
    status = mbpoll_values(mbpoll(port, "-r", "0", "-c", "6", "-t", "3", "127.0.0.1"))
    assert int(status[0]) & TableStatus.REMOTE and not int(status[0]) & TableStatus.MOVING
    ack = int(status[3])
    # Commands per drivers/TABLE_MAP.md: ENABLE, then rate 20 °/s at 100 °/s², mode RATE, START.
    assert mbpoll(port, "-r", "13", "-t", "4", "127.0.0.1", "1", str(ack + 1)).returncode == 0
    assert mbpoll(port, "-r", "8", "-t", "4:float", "-B", "127.0.0.1", "20", "100").returncode == 0
    assert mbpoll(port, "-r", "12", "-t", "4", "127.0.0.1", "1", "4", str(ack + 2)).returncode == 0
    probe = TableProbe(port)
    try:
        state = probe.snapshot()
        assert state["ack_sequence"] == ack + 2 and state["command_result"] == "ACCEPTED", state
        assert state["active_mode"] == "RATE" and state["status"] & TableStatus.ENABLED, state
        rate = mbpoll_values(mbpoll(port, "-r", "14", "-c", "1", "-t", "3:float", "-B", "127.0.0.1"))
        assert 0.0 < float(rate[14]) <= 20.0 + 1e-3
        assert mbpoll(port, "-r", "13", "-t", "4", "127.0.0.1", "8", str(ack + 3)).returncode == 0  # STOP
        deadline = time.monotonic() + FOLLOW_TIMEOUT_S
        while probe.snapshot()["status"] & TableStatus.MOVING:
            assert time.monotonic() < deadline, "the table did not stop"
            time.sleep(0.05)
        assert mbpoll(port, "-r", "13", "-t", "4", "127.0.0.1", "2", str(ack + 4)).returncode == 0  # DISABLE
        assert not probe.snapshot()["status"] & TableStatus.ENABLED
    finally:
        probe.close()


@pytest.mark.parametrize(
    ("device", "args", "message"),
    [
        ("chamber", ["-r", "50", "-c", "1", "-t", "4"], "Illegal data address"),
        ("chamber", ["-r", str(SP), "-t", "4:float", "127.0.0.1", "5000"], "Illegal data value"),
        ("table", ["-r", "40", "-c", "1", "-t", "3"], "Illegal data address"),
        ("table", ["-r", "8", "-t", "4:float", "-B", "127.0.0.1", "5000"], "Illegal data value"),
    ],
)
def test_illegal_address_and_out_of_range_value_get_exception_replies(
    sim: SimulateProcess, device: str, args: list[str], message: str
) -> None:
    if "127.0.0.1" not in args:
        args = [*args, "127.0.0.1"]
    result = mbpoll(sim.port(device), *args)
    assert result.returncode != 0 and message in result.stdout + result.stderr, result.stdout


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_stops_cleanly_on_a_signal(tmp_path: Path, signum: signal.Signals) -> None:
    sim = start_simulate(tmp_path, speed=SPEED)
    ports = [sim.port("chamber"), sim.port("table"), int(sim.station["operator"]["port"])]
    assert sim.stop(signum) == 0, sim.stderr()
    assert "Traceback" not in sim.stderr() and "stopped" in sim.stderr()
    for port in ports:
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", port), timeout=5).close()
