"""The simulated rate table over real Modbus TCP on 127.0.0.1, driven by a raw pymodbus client."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass

import pytest
from pymodbus.client import AsyncModbusTcpClient

from drivers.clock import NS_PER_S, RealClock, VirtualClock
from drivers.regmap import decode_field, encode_field, load_register_map
from drivers.table import TableFault, TableStatus
from simulators.table_server import TableServer
from simulators.truth import default_truth
from simulators.world import World

T0_NS = 1_767_225_600 * NS_PER_S
MAP = load_register_map("table", "fogcal_table_v1")
RATE_ERROR = 1 + default_truth().table.rate_error_ppm * 1e-6


def regs(name: str, value: float | int | str) -> list[int]:
    return encode_field(MAP.field(name), value)


@dataclass
class Rig:
    clock: VirtualClock | RealClock
    world: World
    server: TableServer
    client: AsyncModbusTcpClient
    seq: int = 0

    async def snapshot(self) -> dict[str, float | int | str]:
        reply = await self.client.read_input_registers(0, count=22, device_id=1)
        assert not reply.isError(), reply
        return {
            f.name: decode_field(f, reply.registers[f.address : f.end])
            for f in MAP.fields.values()
            if f.table == "input"
        }

    async def command(self, name: str, *params: tuple[str, float | int | str], seq: int | None = None) -> int:
        """Write ``[params..., command, seq]`` in one FC16; returns the exception code or 0."""
        bits = {"ENABLE": 0, "DISABLE": 1, "START": 2, "STOP": 3, "RESET_FAULT": 4, "HOME": 5}
        if seq is None:
            self.seq += 1
            seq = self.seq
        values: list[int] = []
        for field, value in params:
            values += regs(field, value)
        values += [1 << bits[name], seq]
        address = MAP.field(params[0][0]).address if params else MAP.field("command").address
        reply = await self.client.write_registers(address, values, device_id=1)
        return int(reply.exception_code) if reply.isError() else 0

    async def rate(self, rate_dps: float, accel_dps2: float) -> int:
        return await self.command(
            "START", ("rate_setpoint_dps", rate_dps), ("accel_limit_dps2", accel_dps2), ("mode", "RATE")
        )


async def make_rig(clock: VirtualClock | RealClock, **server_args: float) -> AsyncIterator[Rig]:
    world = World(default_truth(), 7, clock.now_ns())
    server = TableServer(world, clock, **server_args)  # type: ignore[arg-type]
    port = await server.start_tcp()
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
    assert await client.connect()
    try:
        yield Rig(clock, world, server, client)
    finally:
        client.close()
        await server.stop()


@pytest.fixture
async def rig() -> AsyncIterator[Rig]:
    async for made in make_rig(VirtualClock(T0_NS), max_rate_dps=300.0):
        yield made


async def test_first_and_last_registers_and_illegal_addresses(rig: Rig) -> None:
    holding = await rig.client.read_holding_registers(0, count=15, device_id=1)
    assert holding.registers == [0] * 15
    inputs = await rig.client.read_input_registers(21, count=1, device_id=1)
    assert not inputs.isError()
    limits = await rig.snapshot()
    assert limits["max_rate_dps"] == 300.0 and limits["max_accel_dps2"] == 500.0
    for reply in (
        await rig.client.read_holding_registers(15, count=1, device_id=1),
        await rig.client.read_holding_registers(14, count=2, device_id=1),
        await rig.client.read_input_registers(22, count=1, device_id=1),
        await rig.client.read_input_registers(50, count=1, device_id=1),
    ):
        assert reply.isError() and reply.exception_code == 2
    coils = await rig.client.read_coils(0, count=1, device_id=1)
    assert coils.isError() and coils.exception_code == 1


async def test_power_up_snapshot(rig: Rig) -> None:
    snap = await rig.snapshot()
    status = int(snap["status"])
    assert status == TableStatus.HOMED | TableStatus.REMOTE
    assert snap["fault_code"] == "NONE" and snap["active_mode"] == "IDLE"
    assert snap["ack_sequence"] == 0 and snap["command_result"] == "NONE"
    assert snap["device_time_us"] == 0 and snap["angle_deg"] == 0.0


async def test_enable_acknowledges_and_command_word_self_clears(rig: Rig) -> None:
    assert await rig.command("ENABLE") == 0
    snap = await rig.snapshot()
    assert snap["ack_sequence"] == 1 and snap["command_result"] == "ACCEPTED"
    assert int(snap["status"]) & TableStatus.ENABLED
    word = await rig.client.read_holding_registers(13, count=2, device_id=1)
    assert word.registers == [0, 1]


async def test_rate_command_ramps_at_the_accel_limit(rig: Rig) -> None:
    await rig.command("ENABLE")
    assert await rig.rate(90.0, 45.0) == 0
    snap = await rig.snapshot()
    assert snap["active_mode"] == "RATE" and int(snap["status"]) & TableStatus.MOVING
    await rig.clock.sleep(1.9)
    assert not int((await rig.snapshot())["status"]) & TableStatus.AT_RATE
    await rig.clock.sleep(0.2)
    snap = await rig.snapshot()
    assert int(snap["status"]) & TableStatus.AT_RATE
    assert snap["rate_dps"] == pytest.approx(90.0 * RATE_ERROR, rel=1e-7)
    assert snap["device_time_us"] == 2_100_000
    # The table ramps at the limit to commanded × (1 + error): angle = w·t − w²/(2a).
    true_rate = 90.0 * RATE_ERROR
    assert snap["angle_deg"] == pytest.approx(true_rate * 2.1 - true_rate**2 / 90.0, abs=1e-9)
    assert snap["device_heartbeat"] == 210


async def test_stale_and_late_duplicate_sequences_are_ignored(rig: Rig) -> None:
    await rig.command("ENABLE", seq=5)
    assert await rig.rate(10.0, 20.0) == 0  # seq 1 is behind 5: answered normally, ignored
    snap = await rig.snapshot()
    assert snap["ack_sequence"] == 5 and snap["active_mode"] == "IDLE"
    holding = await rig.client.read_holding_registers(8, count=2, device_id=1)
    assert holding.registers == [0, 0], "an ignored write leaves no trace"
    rate = (("rate_setpoint_dps", 10.0), ("accel_limit_dps2", 20.0), ("mode", "RATE"))
    assert await rig.command("START", *rate, seq=6) == 0
    assert await rig.command("START", *rate, seq=6) == 0
    starts = [r for r in rig.server.command_log if r.command == "START"]
    assert len(starts) == 1
    # A sequence number wrapping past 65535 is still new; one from "behind" is not.
    assert await rig.command("STOP", seq=6 + 0x7FFF) == 0
    assert (await rig.snapshot())["ack_sequence"] == 6 + 0x7FFF
    assert await rig.command("STOP", seq=6) == 0
    assert (await rig.snapshot())["ack_sequence"] == 6 + 0x7FFF


@pytest.mark.parametrize(
    ("address", "values", "code"),
    [
        (8, [*regs("rate_setpoint_dps", 299.0)[:1]], 2),  # half a float
        (9, [0, 0], 2),  # straddles two floats
        (13, [1 << 0], 3),  # command word without its sequence number
        (14, [9], 3),  # sequence number without a command
        (13, [0b11, 1], 3),  # two commands at once
        (13, [0, 1], 3),  # no command at all
        (12, [7], 3),  # unknown mode
        (8, [0x7FC0, 0], 3),  # NaN rate
        (8, [*regs("position_max_rate_dps", 301.0)], 3),  # above the device's 300 °/s
        (10, [*regs("accel_limit_dps2", 600.0)], 3),  # above the drive's 500 °/s²
        (6, [*regs("position_max_rate_dps", 301.0)], 3),
    ],
)
async def test_malformed_writes_are_refused_and_change_nothing(
    rig: Rig, address: int, values: list[int], code: int
) -> None:
    before = (await rig.client.read_holding_registers(0, count=15, device_id=1)).registers
    reply = await rig.client.write_registers(address, values, device_id=1)
    assert reply.isError() and reply.exception_code == code
    after = (await rig.client.read_holding_registers(0, count=15, device_id=1)).registers
    assert after == before
    assert rig.server.command_log == []


async def test_over_limit_rate_command_is_refused_without_motion(rig: Rig) -> None:
    await rig.command("ENABLE")
    assert await rig.rate(300.5, 20.0) == 3
    await rig.clock.sleep(1.0)
    snap = await rig.snapshot()
    assert snap["ack_sequence"] == 1 and snap["rate_dps"] == 0.0 and snap["angle_deg"] == 0.0
    single = await rig.client.write_register(1, 7, device_id=1)
    assert not single.isError(), "FC6 on an ordinary register works"


async def test_state_dependent_refusals_are_results(rig: Rig) -> None:
    await rig.rate(10.0, 20.0)
    assert (await rig.snapshot())["command_result"] == "REJECTED_NOT_ENABLED"
    await rig.command("ENABLE")
    await rig.command("START", ("mode", "IDLE"))
    assert (await rig.snapshot())["command_result"] == "REJECTED_PARAMETER"
    await rig.command("START", ("accel_limit_dps2", 0.0), ("mode", "RATE"))
    assert (await rig.snapshot())["command_result"] == "REJECTED_PARAMETER"
    await rig.rate(10.0, 20.0)
    await rig.command("DISABLE")
    snap = await rig.snapshot()
    assert snap["command_result"] == "REJECTED_MOVING" and int(snap["status"]) & TableStatus.ENABLED


async def test_position_move_and_home(rig: Rig) -> None:
    await rig.command("ENABLE")
    await rig.command(
        "START",
        ("position_setpoint_deg", 725.5),
        ("position_max_rate_dps", 100.0),
        ("rate_setpoint_dps", 0.0),
        ("accel_limit_dps2", 200.0),
        ("mode", "POSITION"),
    )
    assert (await rig.snapshot())["active_mode"] == "POSITION"
    await rig.clock.sleep(8.0)
    snap = await rig.snapshot()
    assert snap["angle_deg"] == 725.5 and int(snap["status"]) & TableStatus.IN_POSITION
    await rig.command("HOME")
    await rig.clock.sleep(8.0)
    snap = await rig.snapshot()
    assert snap["angle_deg"] == 0.0 and not int(snap["status"]) & TableStatus.MOVING
    assert rig.server.command_log[-1].params["position_setpoint_deg"] == 0.0


async def test_stop_then_disable(rig: Rig) -> None:
    await rig.command("ENABLE")
    await rig.rate(50.0, 100.0)
    await rig.clock.sleep(2.0)
    await rig.command("STOP", ("accel_limit_dps2", 25.0), ("mode", "IDLE"))
    await rig.clock.sleep(1.9)
    assert int((await rig.snapshot())["status"]) & TableStatus.MOVING
    await rig.clock.sleep(0.2)
    snap = await rig.snapshot()
    assert not int(snap["status"]) & TableStatus.MOVING and snap["active_mode"] == "IDLE"
    await rig.command("DISABLE")
    assert not int((await rig.snapshot())["status"]) & TableStatus.ENABLED


async def test_watchdog_trips_at_the_deadline_in_virtual_time(rig: Rig) -> None:
    await rig.client.write_register(0, 1500, device_id=1)
    await rig.command("ENABLE")
    await rig.rate(20.0, 40.0)
    await rig.clock.sleep(1.0)
    await rig.client.write_register(1, 1, device_id=1)
    heartbeat_ns = rig.clock.now_ns()
    await rig.clock.sleep(1.5)
    assert int((await rig.snapshot())["status"]) & TableStatus.WATCHDOG_OK, "not longer than the timeout yet"
    await rig.clock.sleep(0.5)
    snap = await rig.snapshot()
    assert snap["fault_code"] == "WATCHDOG" and snap["active_mode"] == "IDLE"
    assert not int(snap["status"]) & TableStatus.WATCHDOG_OK
    trip = rig.server.command_log[-1]
    assert trip.command == "WATCHDOG_STOP" and trip.t_ns == heartbeat_ns + 1_500_000_000
    await rig.clock.sleep(1.0)
    assert not int((await rig.snapshot())["status"]) & TableStatus.MOVING
    await rig.rate(20.0, 40.0)
    assert (await rig.snapshot())["command_result"] == "REJECTED_FAULT"
    await rig.command("RESET_FAULT")
    snap = await rig.snapshot()
    assert snap["fault_code"] == "NONE" and snap["command_result"] == "ACCEPTED"


async def test_watchdog_does_not_trip_while_disabled(rig: Rig) -> None:
    await rig.client.write_register(0, 500, device_id=1)
    await rig.clock.sleep(5.0)
    assert (await rig.snapshot())["fault_code"] == "NONE"


async def test_estop_brakes_and_blocks_reset_until_released(rig: Rig) -> None:
    await rig.command("ENABLE")
    await rig.rate(100.0, 100.0)
    await rig.clock.sleep(2.0)
    rig.server.press_estop()
    snap = await rig.snapshot()
    assert snap["fault_code"] == "ESTOP"
    assert int(snap["status"]) & TableStatus.ESTOP and not int(snap["status"]) & TableStatus.ENABLED
    await rig.clock.sleep(0.5)  # 100 °/s at the drive's 500 °/s² fault deceleration: 0.2 s
    assert not int((await rig.snapshot())["status"]) & TableStatus.MOVING
    await rig.command("RESET_FAULT")
    assert (await rig.snapshot())["command_result"] == "REJECTED_ESTOP"
    await rig.command("ENABLE")
    assert (await rig.snapshot())["command_result"] == "REJECTED_ESTOP"
    rig.server.release_estop()
    await rig.command("RESET_FAULT")
    await rig.command("ENABLE")
    snap = await rig.snapshot()
    assert snap["fault_code"] == "NONE" and int(snap["status"]) & TableStatus.ENABLED


async def test_injected_drive_fault_is_reported(rig: Rig) -> None:
    await rig.command("ENABLE")
    await rig.rate(30.0, 100.0)
    await rig.clock.sleep(1.0)
    rig.server.inject_fault(TableFault.OVERSPEED)
    snap = await rig.snapshot()
    assert snap["fault_code"] == "OVERSPEED" and int(snap["status"]) & TableStatus.FAULT
    with pytest.raises(ValueError, match="drive faults"):
        rig.server.inject_fault(TableFault.WATCHDOG)


async def test_watchdog_in_real_time() -> None:
    async for rig in make_rig(RealClock(), tick_s=0.01):
        await rig.client.write_register(0, 100, device_id=1)
        await rig.command("ENABLE")
        await rig.rate(5.0, 50.0)
        deadline = asyncio.get_running_loop().time() + 5.0
        while (await rig.snapshot())["fault_code"] != "WATCHDOG":
            assert asyncio.get_running_loop().time() < deadline, "watchdog never tripped"
            await asyncio.sleep(0.02)
        assert rig.server.command_log[-1].command == "WATCHDOG_STOP"
        assert math.isfinite(float((await rig.snapshot())["angle_deg"]))
