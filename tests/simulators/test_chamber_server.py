"""The simulated chamber seen by a plain pymodbus client: layout from the profile, exceptions, faults."""

from __future__ import annotations

from collections.abc import AsyncIterator

import pytest
from pymodbus.client import AsyncModbusTcpClient

from drivers.clock import VirtualClock
from drivers.regmap import decode_field, encode_field, load_register_map
from simulators.chamber_server import ChamberServer
from simulators.faults import FaultPlan
from simulators.truth import default_truth
from simulators.world import World

START_NS = 1_700_000_000_000_000_000
NS = 1_000_000_000
F4T = load_register_map("chamber", "watlow_f4t")
Served = tuple[ChamberServer, AsyncModbusTcpClient, World, VirtualClock]


@pytest.fixture
async def served() -> AsyncIterator[Served]:
    clock = VirtualClock(START_NS)
    world = World(default_truth(), seed=5, start_ns=START_NS)
    server = ChamberServer(world, clock, faults=FaultPlan(seed=1))
    port = await server.start_tcp()
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=0.3, retries=0, reconnect_delay=0)
    assert await client.connect()
    yield server, client, world, clock
    client.close()
    await server.stop()


async def read(client: AsyncModbusTcpClient, name: str) -> float | int | str:
    field = F4T.field(name)
    response = await client.read_holding_registers(field.address, count=field.count, device_id=1)
    assert not response.isError(), response
    return decode_field(field, response.registers)


async def exception_code(reply: object) -> int:
    assert reply is not None and reply.isError()  # type: ignore[attr-defined]
    return int(reply.exception_code)  # type: ignore[attr-defined]


async def test_every_profile_field_reads_what_the_world_says(served: Served) -> None:
    _, client, world, clock = served
    truth = world.chamber_state(clock.now_ns())
    assert await read(client, "air_c") == pytest.approx(truth.air_c, abs=1e-4)
    assert await read(client, "setpoint_c") == pytest.approx(truth.setpoint_c, abs=1e-4)
    assert await read(client, "working_setpoint_c") == pytest.approx(truth.setpoint_c, abs=1e-4)
    assert await read(client, "control_mode") == "auto"
    assert await read(client, "control_mode_active") == "auto"
    assert await read(client, "alarm_1_state") == 61  # Watlow "None"
    assert await read(client, "setpoint_min_c") == F4T.field("setpoint_c").minimum
    assert await read(client, "setpoint_max_c") == F4T.field("setpoint_c").maximum
    world.set_chamber_alarm(clock.now_ns(), 7)
    await clock.sleep(1.0)
    assert await read(client, "alarm_1_state") == 7


async def test_writes_reach_the_world_at_the_clock_time(served: Served) -> None:
    _, client, world, clock = served
    await clock.sleep(100.0)
    setpoint = F4T.field("setpoint_c")
    reply = await client.write_registers(setpoint.address, encode_field(setpoint, -20.0), device_id=1)
    assert not reply.isError()
    assert world.chamber_state(clock.now_ns()).setpoint_c == -20.0
    mode = F4T.field("control_mode")
    assert not (await client.write_register(mode.address, 62, device_id=1)).isError()
    assert world.chamber_state(clock.now_ns()).mode == "off"
    assert await read(client, "control_mode_active") == "off"


async def test_illegal_addresses_get_exception_2(served: Served) -> None:
    _, client, _, _ = served
    assert await exception_code(await client.read_holding_registers(0, count=1, device_id=1)) == 2
    assert await exception_code(await client.read_holding_registers(65535, count=1, device_id=1)) == 2
    assert await exception_code(await client.read_holding_registers(2820, count=3, device_id=1)) == 2
    assert await exception_code(await client.read_input_registers(2820, count=2, device_id=1)) == 2
    # The process value is read-only; half a float cannot be written.
    assert await exception_code(await client.write_registers(2820, [0, 0x41C8], device_id=1)) == 2
    assert await exception_code(await client.write_register(2783, 0x41C8, device_id=1)) == 2


async def test_values_the_controller_refuses_get_exception_3(served: Served) -> None:
    _, client, world, clock = served
    before = world.chamber_state(clock.now_ns()).setpoint_c
    too_hot = [0x0000, 0x4348]  # 200.0 °C, above the profile's 180 °C
    assert await exception_code(await client.write_registers(2782, too_hot, device_id=1)) == 3
    assert await exception_code(await client.write_register(2730, 63, device_id=1)) == 3  # not a mode enum
    assert (
        await exception_code(await client.write_register(2730, 54, device_id=1)) == 3
    )  # manual: not simulated
    assert world.chamber_state(clock.now_ns()).setpoint_c == before


async def test_an_unknown_unit_id_gets_an_exception_not_silence(served: Served) -> None:
    _, client, _, _ = served
    reply = await client.read_holding_registers(2820, count=2, device_id=2)
    assert reply.isError()


async def test_fault_plan_can_be_set_while_running(served: Served) -> None:
    server, client, _, clock = served
    server.faults = FaultPlan().exception_replies(4, end_ns=START_NS + 10 * NS)
    assert await exception_code(await client.read_holding_registers(2820, count=2, device_id=1)) == 4
    await clock.sleep(10.0)
    assert not (await client.read_holding_registers(2820, count=2, device_id=1)).isError()


async def test_two_servers_stop_independently() -> None:
    clock = VirtualClock(START_NS)
    world = World(default_truth(), seed=5, start_ns=START_NS)
    first, second = ChamberServer(world, clock), ChamberServer(world, clock)
    ports = [await first.start_tcp(), await second.start_tcp()]
    path = await first.start_rtu()
    assert ports[0] != ports[1] and path.startswith("/dev/pts/")
    await first.stop()
    client = AsyncModbusTcpClient("127.0.0.1", port=ports[1], timeout=0.3, retries=0, reconnect_delay=0)
    assert await client.connect()
    assert not (await client.read_holding_registers(2820, count=2, device_id=1)).isError()
    client.close()
    stopped = AsyncModbusTcpClient("127.0.0.1", port=ports[0], timeout=0.3, retries=0, reconnect_delay=0)
    assert not await stopped.connect()
    await second.stop()


async def test_the_legacy_f4_profile_is_served_in_tenths() -> None:
    clock = VirtualClock(START_NS)
    world = World(default_truth(), seed=5, start_ns=START_NS)
    server = ChamberServer(world, clock, profile="watlow_f4")
    port = await server.start_tcp()
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=0.3, retries=0, reconnect_delay=0)
    assert await client.connect()
    assert not (await client.write_register(300, 0x10000 - 405, device_id=1)).isError()
    assert world.chamber_state(clock.now_ns()).setpoint_c == -40.5
    reply = await client.read_holding_registers(100, count=1, device_id=1)
    assert reply.registers[0] == round(world.chamber_state(clock.now_ns()).air_c * 10) & 0xFFFF
    client.close()
    await server.stop()
