"""Debian ``mbpoll`` as an independent Modbus client of the simulated table (real clock, 127.0.0.1)."""

from __future__ import annotations

import asyncio
import re
import shutil
from collections.abc import AsyncIterator

import pytest

from drivers.clock import RealClock
from simulators.table_server import TableServer
from simulators.truth import default_truth
from simulators.world import World

pytestmark = pytest.mark.skipif(shutil.which("mbpoll") is None, reason="mbpoll is not installed")


@pytest.fixture
async def port() -> AsyncIterator[int]:
    clock = RealClock()
    server = TableServer(World(default_truth(), 11, clock.now_ns()), clock)
    bound = await server.start_tcp()
    try:
        yield bound
    finally:
        await server.stop()


async def mbpoll(port: int, *args: str) -> tuple[int, str]:
    """Run mbpoll once (``-0``: PDU addresses, ``-1``: poll once); return its exit code and output."""
    process = await asyncio.create_subprocess_exec(
        "mbpoll",
        "-m",
        "tcp",
        "-p",
        str(port),
        "-a",
        "1",
        "-0",
        "-1",
        "-o",
        "2",
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT,
    )
    out, _ = await asyncio.wait_for(process.communicate(), timeout=20)
    return process.returncode or 0, out.decode()


def values(output: str) -> dict[int, str]:
    return {int(a): v for a, v in re.findall(r"^\[(\d+)\]:\s+(\S+)", output, re.MULTILINE)}


async def test_status_registers_read(port: int) -> None:
    rc, out = await mbpoll(port, "-r", "0", "-c", "6", "-t", "3", "127.0.0.1")
    assert rc == 0, out
    registers = values(out)
    assert registers[0] == "144"  # HOMED | REMOTE
    assert registers[1] == "0" and registers[3] == "0"


async def test_rate_command_moves_the_table(port: int) -> None:
    rc, out = await mbpoll(port, "-r", "13", "-t", "4", "127.0.0.1", "1", "1")  # ENABLE, sequence 1
    assert rc == 0 and "Written 2 references" in out, out
    rc, out = await mbpoll(port, "-r", "8", "-t", "4:float", "-B", "127.0.0.1", "30", "300")
    assert rc == 0, out
    rc, out = await mbpoll(port, "-r", "12", "-t", "4", "127.0.0.1", "1", "4", "2")  # RATE, START, seq 2
    assert rc == 0, out
    rc, out = await mbpoll(port, "-r", "0", "-c", "5", "-t", "3", "127.0.0.1")
    registers = values(out)
    assert int(registers[0]) & 0b11 == 0b11, out  # ENABLED | MOVING
    assert registers[2] == "1" and registers[3] == "2" and registers[4] == "1", out  # RATE, ack 2, ACCEPTED
    await asyncio.sleep(0.3)  # the ramp to 30 °/s takes 0.1 s
    rc, out = await mbpoll(port, "-r", "14", "-c", "2", "-t", "3:float", "-B", "127.0.0.1")
    assert rc == 0, out
    assert float(values(out)[14]) == pytest.approx(30.0, rel=1e-4)
    rc, out = await mbpoll(port, "-r", "13", "-t", "4", "127.0.0.1", "8", "3")  # STOP
    assert rc == 0, out


async def test_out_of_range_rate_is_illegal_data_value(port: int) -> None:
    rc, out = await mbpoll(port, "-r", "8", "-t", "4:float", "-B", "127.0.0.1", "5000")
    assert rc != 0 and "Illegal data value" in out, out


async def test_unmapped_address_is_illegal_data_address(port: int) -> None:
    rc, out = await mbpoll(port, "-r", "50", "-c", "1", "-t", "3", "127.0.0.1")
    assert rc != 0 and "Illegal data address" in out, out
