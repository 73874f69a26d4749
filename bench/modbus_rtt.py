"""Modbus round trip against the simulators on 127.0.0.1: p50/p99 of the drivers' state reads.

Starts the simulated lab (:class:`simulators.lab.SimLab`, its servers on ephemeral loopback ports, a
virtual clock that stays still) and times ``ModbusRateTable.read_state()`` (one FC4 snapshot read) and
``ModbusChamber.read_state()`` (the chamber profile's poll, one request per register span) with the
real drivers, one request after the other. Client and server share one process and one event loop
(uvloop's, :mod:`orchestrator.eventloop`), as in a dry-run, so the CPU time per round trip (both ends)
is reported too: it is what the ~150k table polls of the default campaign cost.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import Result, exit_code, print_results
from drivers.chamber import ModbusChamber
from drivers.clock import VirtualClock
from drivers.modbus import ModbusLink
from drivers.regmap import load_register_map
from drivers.table import ModbusRateTable
from orchestrator import eventloop
from simulators.lab import SimLab
from simulators.truth import default_truth

START_NS = 1_767_225_600_000_000_000
# The table is polled at 10 Hz while recording: a round trip must fit the 100 ms poll period.
P99_TARGET_MS = "< 100"


def _percentile(values: list[float], percent: int) -> float:
    if len(values) < 2:
        return values[0]
    return statistics.quantiles(values, n=100, method="inclusive")[percent - 1]


async def _time_reads(read: Callable[[], Awaitable[object]], count: int) -> tuple[list[float], float]:
    for _ in range(min(50, count)):
        await read()  # connection set up, caches warm
    wall_ms: list[float] = []
    cpu_start = time.process_time()
    for _ in range(count):
        start = time.perf_counter()
        await read()
        wall_ms.append((time.perf_counter() - start) * 1e3)
    return wall_ms, (time.process_time() - cpu_start) / count * 1e6


async def _measure(count: int) -> list[Result]:
    clock = VirtualClock(START_NS)
    lab = SimLab(default_truth(), 1, clock)
    await lab.start()
    table_link = ModbusLink(name="table", transport="tcp", host="127.0.0.1", port=lab.table_port)
    chamber_link = ModbusLink(name="chamber", transport="tcp", host="127.0.0.1", port=lab.chamber_port)
    table = ModbusRateTable(
        table_link,
        load_register_map("table", "fogcal_table_v1"),
        clock,
        heartbeat_period_s=0.5,
        watchdog_timeout_s=2.0,
    )
    chamber = ModbusChamber(chamber_link, load_register_map("chamber", "watlow_f4t"), clock)
    results: list[Result] = []
    try:
        await table.connect()
        await chamber.connect()
        for name, read in (
            ("table read_state", table.read_state),
            ("chamber read_state", chamber.read_state),
        ):
            wall_ms, cpu_us = await _time_reads(read, count)
            results.append(Result(f"Modbus {name}: p50", _percentile(wall_ms, 50), "ms"))
            results.append(
                Result.against(f"Modbus {name}: p99", _percentile(wall_ms, 99), "ms", P99_TARGET_MS)
            )
            results.append(Result(f"Modbus {name}: CPU per round trip", cpu_us, "µs"))
    finally:
        await table_link.close()
        await chamber_link.close()
        await lab.stop()
    return results


def measure(count: int) -> list[Result]:
    return eventloop.run(_measure(count))


def run(quick: bool) -> list[Result]:
    return measure(1000 if quick else 5000)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--count", type=int, default=5000, help="reads per device (default 5000)")
    args = parser.parse_args(argv)
    results = measure(args.count)
    print_results("Modbus round-trip benchmark", results)
    return exit_code(results)


if __name__ == "__main__":
    sys.exit(main())
