"""ModbusLink against a real pymodbus server on 127.0.0.1: codecs, spans, retries, reconnects, writes."""

from __future__ import annotations

import socket
from collections.abc import AsyncIterator
from dataclasses import dataclass, field

import pytest
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers.clock import VirtualClock
from drivers.modbus import ModbusError, ModbusLink
from drivers.regmap import parse_register_map
from simulators.faults import FaultDecision, FaultPlan, ModbusFaultInjector

START_NS = 1_700_000_000_000_000_000

MAP = parse_register_map(
    """\
name: test_device
fields:
  speed: {address: 0, type: f32, word_order: big, writable: true, minimum: -100, maximum: 100}
  count: {address: 2, type: u32, writable: true}
  mode: {address: 4, type: enum, writable: true, enum: {idle: 0, run: 1}}
  far: {address: 10, type: i16, scale: 0.1, writable: true}
  temperature: {address: 0, table: input, type: f64, word_order: big}
  flags: {address: 4, table: input, type: bits}
""",
    name="test_device.yaml",
)


@dataclass
class Device:
    """A plain register device; records the function codes it was asked for."""

    clock: VirtualClock
    plan: FaultPlan | None = None
    clamp_writes_to: int | None = None
    requests: list[tuple[int, int, int]] = field(default_factory=list)
    server: ModbusTcpServer | None = None
    port: int = 0

    async def action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        if function_code == 6 and set_values is None:
            return None  # pymodbus reads the register back to build the FC6 echo: not a request
        self.requests.append((function_code, address, count))
        refused = await self.injector.gate(function_code)
        if refused is not None:
            return refused
        if set_values is not None and self.clamp_writes_to is not None:
            for i, value in enumerate(set_values):
                set_values[i] = min(int(value), self.clamp_writes_to)
        return None

    async def start(self, port: int = 0) -> None:
        self.injector = ModbusFaultInjector(self.plan, self.clock)
        device = SimDevice(
            id=1,
            simdata=(
                [SimData(0, count=1, values=False, datatype=DataType.BITS)],
                [SimData(0, count=1, values=False, datatype=DataType.BITS)],
                [
                    SimData(0, count=5, values=0, datatype=DataType.REGISTERS),
                    SimData(10, count=1, values=0, datatype=DataType.REGISTERS),
                ],
                [
                    SimData(0, values=[0x4037, 0, 0, 0], datatype=DataType.REGISTERS),
                    SimData(4, values=0b101, datatype=DataType.REGISTERS),
                ],
            ),
            action=self.action,
        )
        self.server = ModbusTcpServer(
            device, address=("127.0.0.1", port), trace_packet=self.injector.trace_packet
        )
        await self.server.serve_forever(background=True)
        self.injector.attach_tcp(self.server)
        self.port = self.server.transport.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        assert self.server is not None
        await self.server.shutdown()


@pytest.fixture
async def device() -> AsyncIterator[Device]:
    dev = Device(VirtualClock(START_NS), plan=FaultPlan(seed=7))
    await dev.start()
    yield dev
    await dev.stop()


def make_link(port: int, **kwargs: object) -> ModbusLink:
    options: dict[str, object] = {"timeout_s": 0.15, "read_retries": 3, "reconnect_backoff_s": (0.01, 0.05)}
    options.update(kwargs)
    return ModbusLink(name="dev", transport="tcp", port=port, **options)  # type: ignore[arg-type]


@pytest.fixture
async def link(device: Device) -> AsyncIterator[ModbusLink]:
    link = make_link(device.port)
    await link.connect()
    yield link
    await link.close()


async def test_fields_roundtrip_with_fc16_and_fc6(device: Device, link: ModbusLink) -> None:
    await link.write_field(MAP, "speed", -12.5)
    await link.write_field(MAP, "count", 70000)
    await link.write_field(MAP, "mode", "run")
    await link.write_field(MAP, "far", -3.2)
    values = await link.read_fields(MAP, ["mode", "speed", "far", "count", "temperature", "flags"])
    assert values == {
        "mode": "run",
        "speed": -12.5,
        "far": -3.2,
        "count": 70000,
        "temperature": 23.0,
        "flags": 0b101,
    }
    assert list(values) == ["mode", "speed", "far", "count", "temperature", "flags"]
    writes = [fc for fc, _, _ in device.requests if fc in (6, 16)]
    assert writes == [16, 16, 6, 6]
    assert await link.read_registers("holding", 0, 2) == [0xC148, 0x0000]


async def test_read_fields_sends_one_request_per_contiguous_span(device: Device, link: ModbusLink) -> None:
    await link.read_fields(MAP, ["speed", "count", "mode", "far", "temperature", "flags"])
    assert device.requests == [(3, 0, 5), (3, 10, 1), (4, 0, 5)]
    assert link.counters.requests == 3


async def test_exception_reply_is_a_modbus_error_naming_device_and_address(
    device: Device, link: ModbusLink
) -> None:
    with pytest.raises(ModbusError) as caught:
        await link.read_registers("holding", 5, 2)
    assert caught.value.exception_code == 2
    message = str(caught.value)
    assert (
        message
        == f"dev (tcp 127.0.0.1:{device.port} unit 1): read holding 5 x2: exception 2 (illegal data address)"
    )
    assert link.counters.exceptions == 1
    assert link.counters.retries == 0


async def test_device_busy_exception_is_not_retried(device: Device, link: ModbusLink) -> None:
    assert device.plan is not None
    device.plan.exception_replies(6)
    with pytest.raises(ModbusError, match=r"exception 6 \(device busy\)"):
        await link.read_fields(MAP, ["speed"])
    assert link.counters.requests == 1


async def test_dropped_replies_are_retried_and_counted(device: Device, link: ModbusLink) -> None:
    assert device.plan is not None
    device.plan.drop_replies(0.3)
    for _ in range(12):
        assert await link.read_fields(MAP, ["temperature"]) == {"temperature": 23.0}
    assert device.plan.counters.dropped > 0
    assert link.counters.timeouts == device.plan.counters.dropped
    assert link.counters.retries == device.plan.counters.dropped
    assert link.counters.requests == 12 + link.counters.retries
    # Each timeout drops the connection so that a late reply cannot answer the next request.
    assert link.counters.reconnects == link.counters.timeouts


async def test_reads_give_up_after_the_retries(device: Device, link: ModbusLink) -> None:
    assert device.plan is not None
    device.plan.mute(START_NS)
    with pytest.raises(ModbusError, match=r"read input 0 x4: no reply within 0.15 s after 4 attempts"):
        await link.read_registers("input", 0, 4)
    assert link.counters.timeouts == 4
    assert link.counters.retries == 3
    device.plan.clear()
    assert await link.read_registers("input", 4, 1) == [0b101]


async def test_write_is_never_repeated_and_an_unanswered_one_is_resolved_by_read_back(
    device: Device, link: ModbusLink
) -> None:
    assert device.plan is not None
    device.plan.drop_replies(1.0, functions={6, 16})
    await link.write_field(MAP, "count", 7)
    assert [fc for fc, _, _ in device.requests] == [16, 3]
    assert link.counters.unanswered_writes == 1
    assert (await link.read_fields(MAP, ["count"]))["count"] == 7
    device.requests.clear()
    device.plan.drop_replies(1.0)
    with pytest.raises(
        ModbusError, match=r"write 2 x2: no reply .*outcome unknown \(not repeated\), read-back failed"
    ):
        await link.write_field(MAP, "count", 8)
    assert [fc for fc, _, _ in device.requests] == [16, 3, 3, 3, 3]
    with pytest.raises(ModbusError, match=r"write 2 x2: no reply within 0.15 s; outcome unknown"):
        await link.write_field(MAP, "count", 9, verify=False)


class LostWriteRequests(FaultPlan):
    """The next ``count`` write requests never reach the device (nothing carried out, no reply)."""

    def __init__(self, count: int) -> None:
        super().__init__(seed=1)
        self.remaining = count

    def decide(self, t_ns: int, function_code: int | None = None) -> FaultDecision:
        if self.remaining and function_code in (6, 16):
            self.remaining -= 1
            return FaultDecision("mute")
        return super().decide(t_ns, function_code)


async def test_an_unanswered_write_that_did_not_arrive_is_an_error_not_a_repeat() -> None:
    lossy = Device(VirtualClock(START_NS), plan=LostWriteRequests(1))
    await lossy.start()
    try:
        lossy_link = make_link(lossy.port)
        await lossy_link.connect()
        with pytest.raises(ModbusError, match=r"read-back \[0, 0\] shows the write \[7, 0\] did not arrive"):
            await lossy_link.write_field(MAP, "count", 7)
        # Sent once, then only read back: the link never repeats a write on its own.
        assert [fc for fc, _, _ in lossy.requests] == [16, 3]
        await lossy_link.close()
    finally:
        await lossy.stop()


async def test_failed_verify_raises(device: Device, link: ModbusLink) -> None:
    device.clamp_writes_to = 100
    with pytest.raises(
        ModbusError, match=r"write 2 x2: verify failed, wrote \[500, 0\], read back \[100, 0\]"
    ):
        await link.write_field(MAP, "count", 500)
    await link.write_field(MAP, "count", 600, verify=False)


async def test_exception_reply_to_a_write(device: Device, link: ModbusLink) -> None:
    with pytest.raises(ModbusError, match=r"write 5 x1: exception 2"):
        await link.write_registers(5, [1])
    assert [fc for fc, _, _ in device.requests] == []  # refused before the action: the address is invalid


async def test_out_of_range_values_are_rejected_before_sending(device: Device, link: ModbusLink) -> None:
    with pytest.raises(ValueError, match="above the maximum 100"):
        await link.write_field(MAP, "speed", 101.0)
    with pytest.raises(ValueError, match="read-only"):
        await link.write_field(MAP, "temperature", 1.0)
    with pytest.raises(ValueError, match="not 16-bit"):
        await link.write_registers(0, [0x10000])
    assert link.counters.requests == 0


async def test_reconnects_after_the_device_restarts(device: Device, link: ModbusLink) -> None:
    assert await link.read_registers("input", 4, 1) == [0b101]
    await device.stop()
    with pytest.raises(ModbusError, match="after 4 attempts"):
        await link.read_registers("input", 4, 1)
    await device.start(port=device.port)
    assert await link.read_registers("input", 4, 1) == [0b101]
    assert link.counters.reconnects >= 1
    assert link.connected


async def test_disconnect_window_closes_the_connection_and_the_link_recovers(
    device: Device, link: ModbusLink
) -> None:
    assert device.plan is not None
    device.plan.disconnect(START_NS, START_NS + 5_000_000_000)
    with pytest.raises(ModbusError):
        await link.read_registers("input", 4, 1)
    assert device.plan.counters.disconnects >= 1
    await device.clock.sleep(6.0)
    assert await link.read_registers("input", 4, 1) == [0b101]
    assert link.counters.reconnects >= 1


async def test_connect_to_nothing_is_a_modbus_error() -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        free_port = probe.getsockname()[1]
    link = make_link(free_port)
    with pytest.raises(ModbusError, match=rf"dev \(tcp 127.0.0.1:{free_port} unit 1\): cannot connect"):
        await link.connect()
    with pytest.raises(ModbusError, match="read holding 0 x1: cannot connect after 4 attempts"):
        await link.read_registers("holding", 0, 1)
    assert link.counters.connect_failures == 5
    await link.close()


def test_constructor_rejects_bad_settings() -> None:
    with pytest.raises(ValueError, match="needs serial_port"):
        ModbusLink(name="x", transport="rtu")
    with pytest.raises(ValueError, match="transport must be"):
        ModbusLink(name="x", transport="udp")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="reconnect_backoff_s"):
        ModbusLink(name="x", transport="tcp", reconnect_backoff_s=(1.0, 0.5))
    with pytest.raises(ValueError, match="timeout_s"):
        ModbusLink(name="x", transport="tcp", timeout_s=0)
