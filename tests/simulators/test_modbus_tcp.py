"""The simulators' Modbus TCP server, byte for byte over a loopback socket, and with pymodbus's client."""

from __future__ import annotations

import asyncio
import struct
from collections.abc import AsyncIterator
from dataclasses import dataclass, field

import pytest
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.constants import ExcCodes

from drivers.clock import VirtualClock
from simulators.faults import FaultPlan, ModbusFaultInjector
from simulators.modbus_tcp import ModbusTcpDeviceServer, Table

START_NS = 1_700_000_000_000_000_000


@dataclass
class Registers:
    """Holding 0..9 (9 read-only), input 100..103; records writes in order."""

    function_codes: frozenset[int] = frozenset({3, 4, 6, 16, 23})
    holding: list[int] = field(default_factory=lambda: [0] * 10)
    writes: list[tuple[int, list[int]]] = field(default_factory=list)

    def read_registers(self, table: Table, address: int, count: int) -> list[int] | ExcCodes:
        if table == "input":
            if address < 100 or address + count > 104:
                return ExcCodes.ILLEGAL_ADDRESS
            return [0x1000 + a for a in range(address, address + count)]
        if address + count > len(self.holding):
            return ExcCodes.ILLEGAL_ADDRESS
        return self.holding[address : address + count]

    def write_registers(self, address: int, values: list[int]) -> ExcCodes | None:
        if address + len(values) > 9:
            return ExcCodes.ILLEGAL_ADDRESS
        if any(v > 1000 for v in values):
            return ExcCodes.ILLEGAL_VALUE
        self.writes.append((address, values))
        self.holding[address : address + len(values)] = values
        return None


@dataclass
class Served:
    device: Registers
    server: ModbusTcpDeviceServer
    plan: FaultPlan
    port: int


@pytest.fixture
async def served() -> AsyncIterator[Served]:
    device = Registers()
    plan = FaultPlan(seed=3)
    server = ModbusTcpDeviceServer(device, ModbusFaultInjector(plan, VirtualClock(START_NS)), unit_id=1)
    port = await server.start("127.0.0.1", 0)
    yield Served(device, server, plan, port)
    await server.stop()


def frame(transaction_id: int, pdu: bytes, unit_id: int = 1) -> bytes:
    return struct.pack(">HHHB", transaction_id, 0, len(pdu) + 1, unit_id) + pdu


async def replies(port: int, data: bytes, count: int) -> list[tuple[int, bytes]]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        writer.write(data)
        await writer.drain()
        out = []
        for _ in range(count):
            header = await asyncio.wait_for(reader.readexactly(7), 5.0)
            transaction_id, protocol_id, length, _unit = struct.unpack(">HHHB", header)
            assert protocol_id == 0
            out.append((transaction_id, await reader.readexactly(length - 1)))
        return out
    finally:
        writer.close()


async def test_pipelined_requests_in_one_segment_are_answered_in_order(served: Served) -> None:
    data = (
        frame(1, struct.pack(">BHHB2H", 16, 2, 2, 4, 7, 8))
        + frame(2, struct.pack(">BHH", 3, 2, 2))
        + frame(3, struct.pack(">BHH", 4, 101, 2))
        + frame(4, struct.pack(">BHH", 6, 5, 42))
    )
    got = await replies(served.port, data, 4)
    assert got == [
        (1, struct.pack(">BHH", 16, 2, 2)),
        (2, struct.pack(">BB2H", 3, 4, 7, 8)),
        (3, struct.pack(">BB2H", 4, 4, 0x1065, 0x1066)),
        (4, struct.pack(">BHH", 6, 5, 42)),  # FC6: the echo of the request
    ]
    assert served.device.writes == [(2, [7, 8]), (5, [42])]


async def test_a_frame_split_across_segments_is_reassembled(served: Served) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", served.port)
    request = frame(9, struct.pack(">BHH", 3, 0, 3))
    for byte in request:
        writer.write(bytes([byte]))
        await writer.drain()
        await asyncio.sleep(0)
    header = await asyncio.wait_for(reader.readexactly(7), 5.0)
    assert struct.unpack(">HHHB", header)[0] == 9
    assert await reader.readexactly(8) == struct.pack(">BB3H", 3, 6, 0, 0, 0)
    writer.close()


@pytest.mark.parametrize(
    ("pdu", "unit", "expected"),
    [
        (struct.pack(">BHH", 1, 0, 1), 1, (0x81, 1)),  # coils: not served
        (struct.pack(">BHH", 3, 8, 5), 1, (0x83, 2)),  # past the holding registers
        (struct.pack(">BHH", 3, 0, 0), 1, (0x83, 3)),  # count 0
        (struct.pack(">BHH", 3, 0, 126), 1, (0x83, 3)),  # count above 125
        (struct.pack(">BHH", 3, 65535, 2), 1, (0x83, 2)),  # wraps past 65535
        (struct.pack(">BHHB1H", 16, 0, 2, 2, 5), 1, (0x90, 3)),  # byte count disagrees with count
        (struct.pack(">BHH", 6, 9, 1), 1, (0x86, 2)),  # read-only register
        (struct.pack(">BHH", 6, 0, 5000), 1, (0x86, 3)),  # refused value
        (struct.pack(">BHH", 3, 0, 1), 7, (0x83, 0x0B)),  # another unit: gateway target failed
    ],
)
async def test_exception_replies(served: Served, pdu: bytes, unit: int, expected: tuple[int, int]) -> None:
    ((_, reply),) = await replies(served.port, frame(5, pdu, unit), 1)
    assert tuple(reply) == expected
    assert served.device.writes == []


async def test_fc23_writes_before_it_reads(served: Served) -> None:
    pdu = struct.pack(">BHHHHB2H", 23, 0, 4, 1, 2, 4, 11, 12)
    ((_, reply),) = await replies(served.port, frame(6, pdu), 1)
    assert reply == struct.pack(">BB4H", 23, 8, 0, 11, 12, 0)


async def test_a_header_that_is_not_modbus_closes_the_connection(served: Served) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", served.port)
    writer.write(struct.pack(">HHHB", 1, 5, 6, 1) + struct.pack(">BHH", 3, 0, 1))
    await writer.drain()
    assert await asyncio.wait_for(reader.read(100), 5.0) == b""
    writer.close()


async def test_a_delayed_reply_holds_back_the_ones_behind_it(served: Served) -> None:
    served.plan.delay_replies(0.2, end_ns=START_NS + 1)
    data = frame(1, struct.pack(">BHH", 6, 0, 1)) + frame(2, struct.pack(">BHH", 6, 0, 2))
    got = await replies(served.port, data, 2)
    assert [t for t, _ in got] == [1, 2]
    assert served.device.writes == [(0, [1]), (0, [2])]
    assert served.plan.counters.delayed == 2


async def test_a_dropped_reply_is_still_carried_out(served: Served) -> None:
    served.plan.drop_replies(1.0, functions={6})
    data = frame(1, struct.pack(">BHH", 6, 3, 9)) + frame(2, struct.pack(">BHH", 3, 3, 1))
    got = await replies(served.port, data, 1)
    assert got == [(2, struct.pack(">BBH", 3, 2, 9))]
    assert served.device.writes == [(3, [9])]


async def test_a_disconnect_window_cuts_the_link_and_carries_nothing_out(served: Served) -> None:
    served.plan.disconnect(START_NS, START_NS + 1)
    reader, writer = await asyncio.open_connection("127.0.0.1", served.port)
    writer.write(frame(1, struct.pack(">BHH", 6, 0, 1)))
    await writer.drain()
    assert await asyncio.wait_for(reader.read(100), 5.0) == b""
    writer.close()
    assert served.device.writes == []


async def test_pymodbus_client_round_trip(served: Served) -> None:
    client = AsyncModbusTcpClient("127.0.0.1", port=served.port, timeout=2, retries=0)
    await client.connect()
    try:
        assert not (await client.write_registers(0, [1, 2, 3], device_id=1)).isError()
        response = await client.read_holding_registers(0, count=4, device_id=1)
        assert response.registers == [1, 2, 3, 0]
        response = await client.read_input_registers(100, count=4, device_id=1)
        assert response.registers == [0x1064, 0x1065, 0x1066, 0x1067]
        error = await client.read_holding_registers(9, count=3, device_id=1)
        assert error.isError() and error.exception_code == 2
    finally:
        client.close()
