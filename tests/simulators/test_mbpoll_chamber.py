"""Debian ``mbpoll`` as an independent Modbus oracle for the simulated F4T (real clock, server in a thread).

mbpoll numbers references from 1 unless ``-0`` is given, and reads floats low word first by default,
which is the F4T's word order.
"""

from __future__ import annotations

import asyncio
import re
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from drivers.clock import RealClock
from drivers.regmap import load_register_map
from simulators.chamber_server import ChamberServer
from simulators.truth import ThermalSection, Truth
from simulators.world import World

MBPOLL = shutil.which("mbpoll")
pytestmark = pytest.mark.skipif(
    MBPOLL is None, reason="Debian mbpoll is not installed (apt-get install mbpoll)"
)

F4T = load_register_map("chamber", "watlow_f4t")
PV = F4T.field("air_c").address
SP = F4T.field("setpoint_c").address


class ThreadedChamber:
    """The simulated chamber on its own event loop in a background thread, like a separate device."""

    def __init__(self) -> None:
        # A fast, quiet chamber so that following a new set point is visible within a second.
        truth = Truth(
            thermal=ThermalSection(air_time_constant_s=0.3, max_ramp_c_per_min=6000.0, air_noise_c=0.0)
        )
        clock = RealClock()
        self.world = World(truth, seed=1, start_ns=clock.now_ns())
        self.clock = clock
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="chamber-server", daemon=True)
        self.thread.start()
        self.server = self.call(self._make)
        self.port: int = self.call(self.server.start_tcp)

    async def _make(self) -> ChamberServer:
        return ChamberServer(self.world, self.clock)

    def call(self, factory: Any) -> Any:
        return asyncio.run_coroutine_threadsafe(factory(), self.loop).result(timeout=10)

    def state(self) -> Any:
        async def query() -> Any:
            return self.world.chamber_state(self.clock.now_ns())

        return self.call(query)

    def stop(self) -> None:
        self.call(self.server.stop)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=10)
        self.loop.close()


@pytest.fixture(scope="module")
def chamber() -> Iterator[ThreadedChamber]:
    served = ThreadedChamber()
    yield served
    served.stop()


def mbpoll(chamber: ThreadedChamber, *args: str) -> subprocess.CompletedProcess[str]:
    assert MBPOLL is not None
    command = [MBPOLL, "-m", "tcp", "-p", str(chamber.port), "-a", "1", "-0", "-o", "1", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=20, check=False)


def read_float(chamber: ThreadedChamber, address: int) -> float:
    result = mbpoll(chamber, "-r", str(address), "-c", "1", "-t", "4:float", "-1", "127.0.0.1")
    assert result.returncode == 0, result.stdout + result.stderr
    match = re.search(rf"^\[{address}\]:\s+(\S+)", result.stdout, re.MULTILINE)
    assert match, result.stdout
    return float(match.group(1))


def test_reads_process_value_and_set_point_as_floats(chamber: ThreadedChamber) -> None:
    truth = chamber.state()
    assert read_float(chamber, SP) == pytest.approx(truth.setpoint_c, abs=1e-3)
    # Big-endian word order is the wrong one for an F4T: the same registers read as garbage.
    swapped = mbpoll(chamber, "-r", str(SP), "-c", "1", "-t", "4:float", "-B", "-1", "127.0.0.1")
    assert swapped.returncode == 0
    assert f"{truth.setpoint_c:g}" not in swapped.stdout.split(f"[{SP}]:")[1]
    assert read_float(chamber, PV) == pytest.approx(chamber.state().air_c, abs=0.5)


def test_writes_a_set_point_the_chamber_follows(chamber: ThreadedChamber) -> None:
    before_c = read_float(chamber, PV)
    target_c = before_c + 12.5
    result = mbpoll(chamber, "-r", str(SP), "-t", "4:float", "127.0.0.1", f"{target_c}")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Written 1 references" in result.stdout
    assert read_float(chamber, SP) == pytest.approx(target_c, abs=1e-3)
    assert chamber.state().setpoint_c == pytest.approx(target_c, abs=1e-3)
    deadline = time.monotonic() + 10.0
    while abs(read_float(chamber, PV) - target_c) > 0.5:
        assert time.monotonic() < deadline, "the chamber did not follow the new set point"
        time.sleep(0.2)


def test_out_of_range_set_point_gets_illegal_data_value(chamber: ThreadedChamber) -> None:
    result = mbpoll(chamber, "-r", str(SP), "-t", "4:float", "127.0.0.1", "5000.0")
    assert result.returncode == 1
    assert "Illegal data value" in result.stdout + result.stderr


def test_illegal_address_gets_illegal_data_address(chamber: ThreadedChamber) -> None:
    result = mbpoll(chamber, "-r", "50", "-c", "1", "-t", "4", "-1", "127.0.0.1")
    assert result.returncode == 1
    assert "Illegal data address" in result.stdout + result.stderr
