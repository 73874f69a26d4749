"""RateTable contract: the real driver over real Modbus TCP (127.0.0.1) against the simulated table;
its part for any table (``contract_bench``) also on the example plug-in against its own simulator.

Every test runs on both clocks: the virtual one (a dry-run's; time moves only in ``await
clock.sleep(...)``, exactly) and a real one (a lab's), where a loaded host's scheduling allows the
bench's ``slack_s`` around each time. The driver's heartbeat and the table's watchdog run on the same
clock.
"""

from __future__ import annotations

import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.clock import NS_PER_S, Clock, RealClock, VirtualClock
from drivers.config import ConfigError
from drivers.modbus import ModbusLink
from drivers.plugins import DriverContext, factory, installed
from drivers.regmap import load_register_map, parse_register_map
from drivers.table import (
    DeviceClockMapper,
    ModbusRateTable,
    RateTable,
    TableCommandRejected,
    TableControllerFrozen,
    TableError,
    TableFault,
    table_map,
)
from simulators.faults import FaultDecision, FaultPlan, Outcome
from simulators.table_server import TableServer
from simulators.truth import default_truth
from simulators.world import World

T0_NS = 1_767_225_600 * NS_PER_S
RATE_ERROR = 1 + default_truth().table.rate_error_ppm * 1e-6
PROFILE = Path(__file__).parents[2] / "drivers" / "profiles" / "table" / "fogcal_table_v1.yaml"
# On the real clock: how late a loaded host may be to a time, and a reply timeout that an ordinary
# stall does not reach (a write that times out would count as unanswered).
REAL_SLACK_S = 0.3
REAL_TIMEOUT_S = 1.0
# How far a device time mapped to the campaign clock may be off: the best round trip on 127.0.0.1.
REAL_MAPPING_S = 0.005


@dataclass
class Bench:
    clock: Clock
    server: TableServer
    table: ModbusRateTable
    link: ModbusLink
    slack_s: float
    mapping_s: float

    def starts(self) -> int:
        return sum(1 for record in self.server.command_log if record.command == "START")


async def make_bench(clock_kind: str, profile: str = "fogcal_table_v1") -> AsyncIterator[Bench]:
    virtual = clock_kind == "virtual"
    clock: Clock = VirtualClock(T0_NS) if virtual else RealClock(T0_NS - time.time_ns())
    server = TableServer(World(default_truth(), 3, T0_NS), clock, max_rate_dps=300.0, profile=profile)
    port = await server.start_tcp()
    timeout_s = 0.3 if virtual else REAL_TIMEOUT_S
    link = ModbusLink(name="table", transport="tcp", port=port, timeout_s=timeout_s, read_retries=2)
    table = ModbusRateTable(
        link, load_register_map("table", profile), clock, heartbeat_period_s=0.5, watchdog_timeout_s=2.0
    )
    await table.connect()
    try:
        yield Bench(
            clock,
            server,
            table,
            link,
            slack_s=0.0 if virtual else REAL_SLACK_S,
            mapping_s=0.0 if virtual else REAL_MAPPING_S,
        )
    finally:
        await table.close()
        await server.stop()


# The real clock's margins (REAL_SLACK_S) hold on a host that is not running other tests' dry-runs at
# the same time (tests/conftest.py).
@pytest.fixture(params=["virtual", pytest.param("real", marks=pytest.mark.realtime)])
def clock_kind(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture
async def bench(clock_kind: str) -> AsyncIterator[Bench]:
    async for made in make_bench(clock_kind):
        yield made


async def test_enable_arms_watchdog_and_feeds_heartbeat(bench: Bench) -> None:
    state = await bench.table.read_state()
    assert not state.enabled and not state.moving and state.fault == TableFault.NONE
    await bench.table.enable()
    state = await bench.table.read_state()
    assert state.enabled and state.status & 0x100, "WATCHDOG_OK"
    await bench.clock.sleep(10.0)
    state = await bench.table.read_state()
    assert state.enabled and not state.faulted, "the heartbeat kept the watchdog fed"
    await bench.table.disable()
    assert not (await bench.table.read_state()).enabled


async def test_rate_reaches_at_rate_after_rate_over_accel(bench: Bench) -> None:
    await bench.table.enable()
    await bench.table.set_rate(60.0, 20.0)
    state = await bench.table.read_state()
    assert state.mode == "RATE" and state.moving and not state.at_rate
    await bench.clock.sleep(2.99 - bench.slack_s)
    assert not (await bench.table.read_state()).at_rate
    await bench.clock.sleep(0.02 + 2 * bench.slack_s)
    state = await bench.table.read_state()
    assert state.at_rate and state.rate_dps == pytest.approx(60.0 * RATE_ERROR, rel=1e-7)


async def test_angle_grows_at_commanded_rate_times_one_plus_error(bench: Bench) -> None:
    await bench.table.enable()
    await bench.table.set_rate(-100.0, 200.0)
    await bench.clock.sleep(1.0)
    first = await bench.table.read_state()
    await bench.clock.sleep(20.0)
    second = await bench.table.read_state()
    elapsed_s = (second.t_ns - first.t_ns) / NS_PER_S
    assert elapsed_s == pytest.approx(20.0, abs=bench.slack_s)
    rate_dps = (second.angle_deg - first.angle_deg) / elapsed_s
    assert rate_dps == pytest.approx(-100.0 * RATE_ERROR, rel=1e-9 + 2 * bench.mapping_s / elapsed_s)
    assert second.angle_deg < -1900.0, "the angle is total, not wrapped"


async def test_state_time_is_the_latched_device_time_on_the_campaign_clock(bench: Bench) -> None:
    await bench.clock.sleep(3.25)
    state = await bench.table.read_state()
    assert abs(bench.clock.now_ns() - state.t_ns) <= bench.slack_s * NS_PER_S


async def test_stop_decelerates_to_rest(bench: Bench) -> None:
    await bench.table.enable()
    await bench.table.set_rate(50.0, 100.0)
    await bench.clock.sleep(2.0)
    await bench.table.stop(25.0)
    assert (await bench.table.read_state()).mode == "IDLE"
    start_ns = bench.clock.now_ns()
    state = await bench.table.wait_at_rest(timeout_s=10.0)
    assert not state.moving and state.rate_dps == 0.0
    # 50 °/s at 25 °/s², polled at 10 Hz.
    assert 2.0 - bench.slack_s <= (state.t_ns - start_ns) / NS_PER_S <= 2.1 + bench.slack_s
    await bench.table.disable()


async def test_wait_at_rest_times_out(bench: Bench) -> None:
    await bench.table.enable()
    await bench.table.set_rate(10.0, 10.0)
    with pytest.raises(TableError, match="not at rest after 1 s"):
        await bench.table.wait_at_rest(timeout_s=1.0)


async def test_move_to_total_angle(bench: Bench) -> None:
    await bench.table.enable()
    await bench.table.move_to(-450.25, 90.0, 180.0)
    state = await bench.table.read_state()
    assert state.mode == "POSITION" and state.moving
    state = await bench.table.wait_at_rest(timeout_s=20.0)
    assert state.in_position and state.angle_deg == -450.25


async def test_every_command_is_acknowledged_with_a_new_sequence(bench: Bench) -> None:
    await bench.table.enable()
    await bench.table.set_rate(20.0, 40.0)
    await bench.table.stop()
    await bench.table.wait_at_rest(timeout_s=5.0)
    await bench.table.disable()
    commands = [r.command for r in bench.server.command_log]
    assert commands == ["ENABLE", "START", "STOP", "DISABLE"]
    assert bench.server._ack == 4
    assert all(r.result == "ACCEPTED" for r in bench.server.command_log)


async def test_over_limit_rate_is_refused_and_nothing_moves(bench: Bench) -> None:
    await bench.table.enable()
    with pytest.raises(TableCommandRejected, match=r"exception 3 .*limits: rate 300 °/s"):
        await bench.table.set_rate(301.0, 20.0)
    with pytest.raises(TableCommandRejected, match="above the maximum 1000"):
        await bench.table.set_rate(5000.0, 20.0)
    await bench.clock.sleep(2.0)
    state = await bench.table.read_state()
    assert not state.moving and state.angle_deg == 0.0 and bench.starts() == 0
    await bench.table.set_rate(30.0, 20.0)
    assert bench.starts() == 1, "the sequence numbers of refused writes were not used up"


async def test_refused_command_result_is_an_error(bench: Bench) -> None:
    with pytest.raises(TableCommandRejected, match="REJECTED_NOT_ENABLED"):
        await bench.table.set_rate(10.0, 10.0)
    await bench.table.enable()
    await bench.table.set_rate(10.0, 10.0)
    with pytest.raises(TableCommandRejected, match="REJECTED_MOVING"):
        await bench.table.disable()


class _FirstRequestFails(FaultPlan):
    """Virtual time stands still during I/O, so time windows cannot pick one request: count instead."""

    def __init__(self, outcome: Outcome) -> None:
        super().__init__()
        self.outcome: Outcome = outcome

    def decide(self, t_ns: int, function_code: int | None = None) -> FaultDecision:
        self.counters.decided += 1
        return FaultDecision(self.outcome if self.counters.decided == 1 else "answer")


async def test_lost_reply_is_resolved_by_the_acknowledgement_not_a_resend(bench: Bench) -> None:
    await bench.table.enable()
    bench.server.faults = plan = _FirstRequestFails("drop")
    await bench.table.set_rate(40.0, 40.0)
    assert plan.counters.decided >= 3, "write, ack read-back, confirmation read"
    assert bench.starts() == 1
    assert bench.link.counters.unanswered_writes == 1
    assert bench.server._ack == 2


async def test_lost_request_is_sent_again_with_the_same_sequence(bench: Bench) -> None:
    await bench.table.enable()
    bench.server.faults = _FirstRequestFails("disconnect")
    await bench.table.set_rate(40.0, 40.0)
    assert bench.starts() == 1
    assert bench.server._ack == 2
    assert bench.link.counters.unanswered_writes == 1 and bench.link.counters.reconnects >= 1


async def test_duplicate_sequence_is_not_applied_twice(bench: Bench) -> None:
    await bench.table.enable()
    address, registers = bench.table._command_registers("STOP", {}, 1)
    await bench.link.write_registers(address, registers, verify=False)
    assert [r.command for r in bench.server.command_log] == ["ENABLE"]


async def test_stopped_heartbeat_makes_the_table_stop_itself(bench: Bench) -> None:
    await bench.table.enable()
    await bench.table.set_rate(90.0, 90.0)
    await bench.clock.sleep(3.0)
    assert bench.table._heartbeat is not None
    bench.table._heartbeat.cancel()
    await bench.clock.sleep(2.6)
    state = await bench.table.read_state()
    assert state.fault == TableFault.WATCHDOG and state.faulted and state.mode == "IDLE"
    state = await bench.table.wait_at_rest(timeout_s=5.0)
    assert state.rate_dps == 0.0
    with pytest.raises(TableCommandRejected, match="REJECTED_FAULT"):
        await bench.table.set_rate(10.0, 10.0)
    # Recovery: the host resets the fault and enables again, which restarts its heartbeat.
    bench.table._stop_heartbeat()
    await bench.table.reset_fault()
    assert not (await bench.table.read_state()).faulted
    await bench.table.enable()
    await bench.clock.sleep(5.0)
    await bench.table.set_rate(10.0, 10.0)
    assert (await bench.table.read_state()).mode == "RATE"


async def read_at_10_hz_for(bench: Bench, seconds: float) -> None:
    end_ns = bench.clock.now_ns() + round(seconds * NS_PER_S)
    while bench.clock.now_ns() < end_ns:
        await bench.table.read_state()
        await bench.clock.sleep(0.1)


async def test_a_controller_that_freezes_while_it_answers_is_reported(bench: Bench) -> None:
    await bench.table.enable()
    await bench.table.set_rate(30.0, 30.0)
    await bench.clock.sleep(2.0)
    bench.server.freeze_controller()
    # Within the watchdog timeout (2 s) a standing heartbeat is only a stale reading.
    await read_at_10_hz_for(bench, 1.9 - bench.slack_s)
    # A reading after a longer silence cannot tell a frozen counter from one that came round: afresh.
    await bench.clock.sleep(5.0)
    await read_at_10_hz_for(bench, 1.9 - bench.slack_s)
    with pytest.raises(TableControllerFrozen, match="controller frozen: its heartbeat has stood at"):
        await read_at_10_hz_for(bench, 0.5 + bench.slack_s)
    assert bench.server.world.table_state(bench.clock.now_ns()).moving, "the drive turns on"


async def test_estop_is_reported_and_reset_needs_release(bench: Bench) -> None:
    await bench.table.enable()
    await bench.table.set_rate(50.0, 100.0)
    await bench.clock.sleep(1.0)
    bench.server.press_estop()
    state = await bench.table.read_state()
    assert state.estop and state.faulted and state.fault == TableFault.ESTOP and not state.enabled
    await bench.table.wait_at_rest(timeout_s=2.0)
    with pytest.raises(TableCommandRejected, match="REJECTED_ESTOP"):
        await bench.table.reset_fault()
    bench.server.release_estop()
    await bench.table.reset_fault()
    await bench.table.enable()
    state = await bench.table.read_state()
    assert state.enabled and not state.faulted and not state.estop


async def test_close_stops_a_moving_table(bench: Bench) -> None:
    await bench.table.enable()
    await bench.table.set_rate(30.0, 60.0)
    await bench.clock.sleep(1.0)
    await bench.table.close()
    assert bench.server.command_log[-1].command == "STOP"
    await bench.clock.sleep(5.0)
    assert bench.server.world.table_state(bench.clock.now_ns()).moving is False


async def test_close_disables_a_table_at_rest(bench: Bench) -> None:
    await bench.table.enable()
    await bench.table.close()
    assert [r.command for r in bench.server.command_log] == ["ENABLE", "DISABLE"]


async def test_a_reconnecting_host_feeds_a_table_left_enabled(bench: Bench) -> None:
    await bench.table.enable()
    bench.table._stop_heartbeat()
    await bench.link.close()
    regmap = load_register_map("table", "fogcal_table_v1")
    again = ModbusRateTable(bench.link, regmap, bench.clock, heartbeat_period_s=0.5, watchdog_timeout_s=2.0)
    await again.connect()
    await bench.clock.sleep(6.0)
    assert not (await again.read_state()).faulted
    await again.set_rate(10.0, 10.0)
    await again.close()


async def test_map_without_device_time_uses_the_request_midpoint(tmp_path: Path, clock_kind: str) -> None:
    # The same block, but its time register is only an uptime counter, not latched with the angle.
    text = PROFILE.read_text().replace("device_time_us:", "uptime_us:")
    text = text.replace("time: latched", "time: host")
    profile = tmp_path / "no_device_time.yaml"
    profile.write_text(text)
    async for bench in make_bench(clock_kind, str(profile)):
        await bench.clock.sleep(1.5)
        state = await bench.table.read_state()
        assert abs(bench.clock.now_ns() - state.t_ns) <= bench.slack_s * NS_PER_S


def test_a_map_missing_a_role_is_a_one_line_config_error() -> None:
    text = PROFILE.read_text().replace("  ack_sequence: {address: 3, table: input, type: u16}\n", "")
    with pytest.raises(ConfigError, match=r"^bad\.yaml:\d+: fields: no field 'ack_sequence'"):
        table_map(parse_register_map(text, name="bad.yaml"))
    text = PROFILE.read_text().replace("RESET_FAULT: 4, HOME: 5", "RESET_FAULT: 4, HOME: 4")
    with pytest.raises(ConfigError, match=r"device\.command_bits: bit numbers must be distinct"):
        table_map(parse_register_map(text, name="bad.yaml"))


@given(
    offset_ns=st.integers(-(10**18), 10**18),
    delays=st.lists(st.tuples(st.integers(0, 5_000_000), st.integers(0, 5_000_000)), min_size=1, max_size=50),
)
def test_device_clock_mapping_stays_within_every_bound(offset_ns: int, delays: list[tuple[int, int]]) -> None:
    """The device latches between request and reply; the estimate never leaves the tightest bound."""
    mapper = DeviceClockMapper()
    device_us = 1_000_000
    best_rtt = None
    for up_ns, down_ns in delays:
        device_us += 100_000
        latch_ns = device_us * 1000 + offset_ns
        mapped = mapper.to_campaign_ns(device_us, latch_ns - up_ns, latch_ns + down_ns)
        best_rtt = up_ns + down_ns if best_rtt is None else min(best_rtt, up_ns + down_ns)
        assert abs(mapped - latch_ns) <= best_rtt


def test_device_clock_reboot_starts_afresh() -> None:
    mapper = DeviceClockMapper()
    assert mapper.to_campaign_ns(5_000_000, 10_000_000_000, 10_000_000_000) == 10_000_000_000
    assert mapper.to_campaign_ns(1_000, 20_000_000_000, 20_000_000_200) == 20_000_000_100


# -- every profile, over TCP and RTU ---------------------------------------------------------------------
# What the engine needs of any table, whatever its profile declares: the tests above are fogcal_table_v1's
# own (sequence numbers, watchdog, heartbeat, latched time).

COUNTS_PER_REV = 1 << 20
PLAIN = PROFILE.with_name("plain_modbus_table.yaml")


def counts_profile(directory: Path) -> str:
    """The plain table with a 20-bit encoder in place of its float position."""
    text = PLAIN.read_text().replace(
        "angle_deg: {address: 1, table: input, type: f32}",
        "angle_counts: {address: 1, table: input, type: u32}",
    )
    text = text.replace("angle: wrapped", f"angle: counts\n    counts_per_rev: {COUNTS_PER_REV}")
    path = directory / "plain_counts.yaml"
    path.write_text(text)
    return str(path)


def coils_profile(directory: Path) -> str:
    """The plain table commanded by coils in place of its control word."""
    text = PLAIN.read_text()
    control = next(line for line in text.splitlines(True) if line.startswith("  control:"))
    text = text.replace(control, "").replace("control: codes", "control: coils")
    text = text.replace("control_codes:", "control_coils:")
    path = directory / "plain_coils.yaml"
    path.write_text(text)
    return str(path)


VARIANTS = {"plain_counts": counts_profile, "plain_coils": coils_profile}


MODBUS_VARIANTS = [
    ("tcp", "fogcal_table_v1"),
    ("rtu", "fogcal_table_v1"),
    ("tcp", "plain_modbus_table"),
    ("rtu", "plain_modbus_table"),
    ("tcp", "plain_counts"),
    ("tcp", "plain_coils"),
    ("rtu", "plain_coils"),
]


async def modbus_bench(transport: str, name: str, directory: Path) -> AsyncIterator[Bench]:
    profile = VARIANTS[name](directory) if name in VARIANTS else name
    clock = VirtualClock(T0_NS)
    server = TableServer(World(default_truth(), 3, T0_NS), clock, max_rate_dps=300.0, profile=profile)
    if transport == "tcp":
        link = ModbusLink(name="table", transport="tcp", port=await server.start_tcp(), timeout_s=0.3)
    else:
        link = ModbusLink(name="table", transport="rtu", serial_port=await server.start_rtu(), timeout_s=0.3)
    table = ModbusRateTable(
        link, load_register_map("table", profile), clock, heartbeat_period_s=0.5, watchdog_timeout_s=2.0
    )
    await table.connect()
    try:
        yield Bench(clock, server, table, link, slack_s=0.0, mapping_s=0.0)
    finally:
        await table.close()
        await server.stop()


@pytest.fixture(params=MODBUS_VARIANTS, ids=lambda p: f"{p[0]}-{p[1]}")
async def any_bench(request: pytest.FixtureRequest, tmp_path: Path) -> AsyncIterator[Bench]:
    async for made in modbus_bench(*request.param, tmp_path):
        yield made


# -- the contract of any RateTable, Modbus or a plug-in's ----------------------------------------------


class FarEnd(Protocol):
    """A contract bench's far end: what the table was told, and where it truly is."""

    #: Measured rate over commanded rate (the simulated table's rate error).
    rate_factor: float
    #: What the table's angle reading resolves.
    angle_tolerance_deg: float

    def starts(self) -> int: ...

    def last_command(self) -> str: ...

    def truth(self, t_ns: int) -> tuple[float, bool]:
        """The total angle and whether the table moves, at ``t_ns``."""
        ...


class ModbusFarEnd:
    def __init__(self, bench: Bench) -> None:
        self.server = bench.server
        self.rate_factor = RATE_ERROR
        caps = bench.table.map.capabilities
        self.angle_tolerance_deg = {"total": 1e-9, "wrapped": 1e-4, "counts": 360.0 / COUNTS_PER_REV}[
            caps.angle
        ]

    def starts(self) -> int:
        return sum(1 for record in self.server.command_log if record.command == "START")

    def last_command(self) -> str:
        return self.server.command_log[-1].command

    def truth(self, t_ns: int) -> tuple[float, bool]:
        state = self.server.world.table_state(t_ns)
        return state.angle_deg, state.moving


class AerosmithFarEnd:
    """The example plug-in's simulated controller (docs/examples/fogcal-ideal-aerosmith)."""

    CANONICAL: ClassVar[dict[str, str]] = {"STO": "STOP", "JOG": "START", "P": "START"}

    def __init__(self, simulator: Any) -> None:
        self.simulator = simulator
        self.rate_factor = 1.0
        self.angle_tolerance_deg = 1e-6

    def starts(self) -> int:
        return sum(1 for mnemonic in self.simulator.command_log if self.CANONICAL.get(mnemonic) == "START")

    def last_command(self) -> str:
        mnemonic: str = self.simulator.command_log[-1]
        return self.CANONICAL.get(mnemonic, mnemonic)

    def truth(self, t_ns: int) -> tuple[float, bool]:
        axis = self.simulator.state(t_ns)
        return axis.angle_deg, axis.rate_dps != 0.0


@dataclass
class ContractBench:
    clock: Clock
    table: RateTable
    far: FarEnd


PLUGIN = "ideal_aerosmith"
PLUGIN_MISSING = PLUGIN not in installed("table")
NOT_INSTALLED = "the example plug-in is not installed: pip install -e docs/examples/fogcal-ideal-aerosmith"


async def plugin_bench(clock: Clock) -> AsyncIterator[ContractBench]:
    """The example plug-in, built through its entry point, against its own simulator on 127.0.0.1."""
    from fogcal_ideal_aerosmith.simulator import AerosmithSimulator

    simulator = AerosmithSimulator(clock, max_rate_dps=300.0)
    section = {
        "driver": PLUGIN,
        "model": "Ideal Aerosmith 1291BR",
        "serial_number": "sim",
        "limits": {"max_rate_dps": 300.0, "max_accel_dps2": 1000.0},
        "transport": {"host": "127.0.0.1", "port": await simulator.start()},
        "max_rate_dps": 300.0,
        "max_accel_dps2": 1000.0,
    }
    table: RateTable = factory("table", PLUGIN)(section, DriverContext(clock))
    await table.connect()
    try:
        yield ContractBench(clock, table, AerosmithFarEnd(simulator))
    finally:
        await table.close()
        await simulator.stop()


@pytest.fixture(
    params=[
        *MODBUS_VARIANTS,
        pytest.param(
            ("tcp", PLUGIN),
            marks=pytest.mark.skipif(
                PLUGIN_MISSING,
                reason=NOT_INSTALLED,
            ),
        ),
    ],
    ids=lambda p: f"{p[0]}-{p[1]}",
)
async def contract_bench(request: pytest.FixtureRequest, tmp_path: Path) -> AsyncIterator[ContractBench]:
    transport, name = request.param
    if name == PLUGIN:
        async for made in plugin_bench(VirtualClock(T0_NS)):
            yield made
        return
    async for bench in modbus_bench(transport, name, tmp_path):
        yield ContractBench(bench.clock, bench.table, ModbusFarEnd(bench))


async def read_states_at_10_hz_for(clock: Clock, table: RateTable, seconds: float) -> None:
    end_ns = clock.now_ns() + round(seconds * NS_PER_S)
    while clock.now_ns() < end_ns:
        await table.read_state()
        await clock.sleep(0.1)


async def test_any_table_turns_at_rate_and_reports_the_total_angle(contract_bench: ContractBench) -> None:
    bench = contract_bench
    factor = bench.far.rate_factor
    await bench.table.enable()
    await bench.table.set_rate(-100.0, 200.0)
    await bench.clock.sleep(1.0)
    first = await bench.table.read_state()
    assert first.mode == "RATE" and first.moving and first.at_rate
    assert first.rate_dps == pytest.approx(-100.0 * factor, rel=1e-6)
    await read_states_at_10_hz_for(bench.clock, bench.table, 20.0)
    second = await bench.table.read_state()
    elapsed_s = (second.t_ns - first.t_ns) / NS_PER_S
    turned_deg = second.angle_deg - first.angle_deg
    assert turned_deg / elapsed_s == pytest.approx(-100.0 * factor, rel=1e-6)
    assert second.angle_deg < -1900.0, "the angle is total, however the table reports it"
    truth_deg, _ = bench.far.truth(bench.clock.now_ns())
    assert second.angle_deg == pytest.approx(truth_deg, abs=2 * bench.far.angle_tolerance_deg)


async def test_any_table_times_readings_with_their_uncertainty(contract_bench: ContractBench) -> None:
    bench = contract_bench
    await bench.clock.sleep(3.25)
    state = await bench.table.read_state()
    # Virtual time stands still during I/O: the midpoint is exact, and so is the latched time.
    assert state.t_ns == bench.clock.now_ns() and state.t_uncertainty_ns == 0


async def test_any_table_stops_to_rest_and_closes_stopped(contract_bench: ContractBench) -> None:
    bench = contract_bench
    await bench.table.enable()
    await bench.table.set_rate(50.0, 100.0)
    await bench.clock.sleep(2.0)
    await bench.table.stop(25.0)
    assert (await bench.table.read_state()).mode == "IDLE"
    state = await bench.table.wait_at_rest(timeout_s=10.0)
    assert not state.moving and state.rate_dps == 0.0
    await bench.table.set_rate(30.0, 60.0)
    await bench.clock.sleep(1.0)
    await bench.table.close()
    assert bench.far.last_command() == "STOP"
    await bench.clock.sleep(5.0)
    assert not bench.far.truth(bench.clock.now_ns())[1]


async def test_any_table_moves_to_an_angle(contract_bench: ContractBench) -> None:
    bench = contract_bench
    tolerance_deg = bench.far.angle_tolerance_deg
    await bench.table.enable()
    await bench.table.move_to(90.5, 90.0, 180.0)
    assert (await bench.table.read_state()).mode == "POSITION"
    state = await bench.table.wait_at_rest(timeout_s=20.0)
    assert state.in_position and state.angle_deg == pytest.approx(90.5, abs=tolerance_deg)
    await bench.table.move_to(0.0, 90.0, 180.0)
    state = await bench.table.wait_at_rest(timeout_s=20.0)
    assert state.in_position and state.angle_deg == pytest.approx(0.0, abs=tolerance_deg)


async def test_any_table_refuses_an_over_limit_rate_and_nothing_moves(contract_bench: ContractBench) -> None:
    bench = contract_bench
    await bench.table.enable()
    with pytest.raises(TableCommandRejected):
        await bench.table.set_rate(301.0, 20.0)
    await bench.clock.sleep(2.0)
    state = await bench.table.read_state()
    assert not state.moving and state.angle_deg == 0.0 and bench.far.starts() == 0


async def test_any_modbus_table_refuses_a_set_point_beyond_its_profile(any_bench: Bench) -> None:
    await any_bench.table.enable()
    with pytest.raises(TableCommandRejected, match="above the maximum 1000"):
        await any_bench.table.set_rate(5000.0, 20.0)
    assert any_bench.starts() == 0


@pytest.mark.skipif(PLUGIN_MISSING, reason=NOT_INSTALLED)
async def test_the_plugin_table_times_a_real_reading_by_the_host_midpoint() -> None:
    """The one real-clock case of the plug-in: a reading's time is within its request, uncertain by
    half the round trip."""
    clock = RealClock()
    async for bench in plugin_bench(clock):
        for _ in range(5):
            before_ns = clock.now_ns()
            state = await bench.table.read_state()
            after_ns = clock.now_ns()
            assert before_ns <= state.t_ns - state.t_uncertainty_ns + 1
            assert state.t_ns + state.t_uncertainty_ns - 1 <= after_ns
            assert state.t_uncertainty_ns > 0


async def test_any_table_survives_a_lost_reply_without_a_second_start(any_bench: Bench) -> None:
    bench = any_bench
    await bench.table.enable()
    bench.server.faults = _FirstRequestFails("drop")
    await bench.table.set_rate(40.0, 40.0)
    assert bench.starts() == 1 and bench.link.counters.unanswered_writes == 1
    assert (await bench.table.read_state()).mode == "RATE"


async def test_any_table_reports_an_estop_and_needs_release_to_reset(any_bench: Bench) -> None:
    bench = any_bench
    await bench.table.enable()
    await bench.table.set_rate(50.0, 100.0)
    await bench.clock.sleep(1.0)
    bench.server.press_estop()
    state = await bench.table.read_state()
    assert state.estop and state.faulted and state.fault == TableFault.ESTOP and state.mode == "IDLE"
    await bench.table.wait_at_rest(timeout_s=2.0)
    with pytest.raises(TableError):
        await bench.table.reset_fault()
    bench.server.release_estop()
    await bench.table.reset_fault()
    await bench.table.enable()
    state = await bench.table.read_state()
    assert state.enabled and not state.faulted and not state.estop
    await bench.table.set_rate(10.0, 10.0)
    assert (await bench.table.read_state()).moving


@pytest.mark.parametrize(
    ("profile", "host_timed"), [("plain_modbus_table", True), ("fogcal_table_v1", False)]
)
async def test_a_host_timed_reading_carries_half_its_round_trip(profile: str, host_timed: bool) -> None:
    # On a real clock a request takes time: the host's midpoint is uncertain by half of it.
    clock = RealClock()
    server = TableServer(World(default_truth(), 3, clock.now_ns()), clock, profile=profile)
    link = ModbusLink(name="table", transport="tcp", port=await server.start_tcp(), timeout_s=1.0)
    table = ModbusRateTable(
        link, load_register_map("table", profile), clock, heartbeat_period_s=0.5, watchdog_timeout_s=2.0
    )
    await table.connect()
    try:
        for _ in range(5):
            before_ns = clock.now_ns()
            state = await table.read_state()
            after_ns = clock.now_ns()
            assert before_ns <= state.t_ns <= after_ns
            if host_timed:
                assert 0 < state.t_uncertainty_ns <= (after_ns - before_ns + 1) // 2
                assert before_ns <= state.t_ns - state.t_uncertainty_ns + 1
                assert state.t_ns + state.t_uncertainty_ns - 1 <= after_ns
            else:
                assert state.t_uncertainty_ns == 0
    finally:
        await table.close()
        await server.stop()


class _RequestFails(FaultPlan):
    """Request number ``n`` (counted from when the plan is set) gets ``outcome``."""

    def __init__(self, n: int, outcome: Outcome) -> None:
        super().__init__()
        self.n = n
        self.outcome: Outcome = outcome

    def decide(self, t_ns: int, function_code: int | None = None) -> FaultDecision:
        self.counters.decided += 1
        return FaultDecision(self.outcome if self.counters.decided == self.n else "answer")


@pytest.mark.parametrize("transport", ["tcp", "rtu"])
async def test_a_lost_coil_reply_sets_the_coil_again_without_harm(tmp_path: Path, transport: str) -> None:
    async for bench in modbus_bench(transport, "plain_coils", tmp_path):
        # Rate set point and its read-back, acceleration and its read-back, then the RUN coil.
        bench.server.faults = _RequestFails(5, "drop")
        await bench.table.set_rate(20.0, 40.0)
        assert bench.link.counters.unanswered_writes == 1
        assert [r.command for r in bench.server.command_log] == ["START", "START"]
        assert (await bench.table.read_state()).mode == "RATE"
        await bench.clock.sleep(2.0)
        assert (await bench.table.read_state()).rate_dps == pytest.approx(20.0 * RATE_ERROR, rel=1e-6)
