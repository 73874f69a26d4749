"""Serial lines of the simulated lab: a pty pair a simulator serves on and a driver opens like a port.

A controller's serial link (the chamber's and the table's Modbus RTU, the ESPEC's ASCII) is a pty: the
simulator holds one slave, the driver opens the other by its path, and :class:`PtyPump` joins the two
masters, so each side sees a real tty (raw, 8N1; a pty ignores the baud rate).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import tty
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any, cast

from pymodbus import FramerType
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusSerialServer

from simulators.faults import ModbusFaultInjector
from simulators.modbus_tcp import CoilDevice, RegisterDevice

RtuAction = Callable[
    [int, int, int, int, list[int], list[int] | list[bool] | None], Coroutine[None, None, ExcCodes | None]
]


class PtyPump:
    """Two pty pairs joined master to master: whatever one slave's user writes, the other slave reads."""

    def __init__(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._server_master, self._server_slave = os.openpty()
        self._client_master, self._client_slave = os.openpty()
        for fd in (self._server_slave, self._client_slave):
            tty.setraw(fd)
        for fd in (self._server_master, self._client_master):
            os.set_blocking(fd, False)
        self.server_path = os.ttyname(self._server_slave)
        self.client_path = os.ttyname(self._client_slave)
        self._loop.add_reader(self._server_master, self._forward, self._server_master, self._client_master)
        self._loop.add_reader(self._client_master, self._forward, self._client_master, self._server_master)

    def _forward(self, source: int, target: int) -> None:
        try:
            data = os.read(source, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            # EIO: nobody has the slave open at the moment; nothing to forward.
            return
        with contextlib.suppress(BlockingIOError):
            # A full pty buffer (nobody reading) loses bytes, like an unread serial line.
            os.write(target, data)

    def close(self) -> None:
        for fd in (self._server_master, self._client_master):
            self._loop.remove_reader(fd)
        for fd in (self._server_master, self._client_master, self._server_slave, self._client_slave):
            with contextlib.suppress(OSError):
                os.close(fd)


@dataclass
class RtuOnPty:
    """A pymodbus RTU server on a :class:`PtyPump`; ``client_path`` is what the driver opens."""

    pump: PtyPump
    server: ModbusSerialServer

    @classmethod
    async def start(
        cls, device: Any, *, baudrate: int, trace_packet: Callable[[bool, bytes], bytes] | None = None
    ) -> RtuOnPty:
        pump = PtyPump()
        server = ModbusSerialServer(
            device,
            framer=FramerType.RTU,
            port=pump.server_path,
            baudrate=baudrate,
            parity="N",
            stopbits=1,
            trace_packet=trace_packet,
        )
        try:
            await server.serve_forever(background=True)
        except BaseException:
            pump.close()
            raise
        return cls(pump, server)

    @property
    def client_path(self) -> str:
        return self.pump.client_path

    async def stop(self) -> None:
        try:
            await self.server.shutdown()
        finally:
            self.pump.close()


def rtu_action(
    device: RegisterDevice, function_codes: frozenset[int], injector: ModbusFaultInjector
) -> RtuAction:
    """The ``SimDevice`` action of a simulated controller on RTU: every request answered from the
    controller's own registers (the ones its TCP server serves), through its fault injector. FC5 goes to
    the device's coils, so only a :class:`CoilDevice` may list it in ``function_codes``."""

    async def action(
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        if function_code not in function_codes:
            return ExcCodes.ILLEGAL_FUNCTION
        # pymodbus reads the register back after an FC6 write to build the echo: one request, one decision.
        if not (function_code == 6 and set_values is None):
            refused = await injector.gate(function_code)
            if refused is not None:
                return refused
        if function_code == 5:
            # pymodbus calls again without values to build its echo.
            coils = cast(CoilDevice, device)
            return None if set_values is None else coils.write_coil(address, bool(set_values[0]))
        if set_values is not None:
            return device.write_registers(address, [int(v) for v in set_values])
        result = device.read_registers("input" if function_code == 4 else "holding", address, count)
        if isinstance(result, ExcCodes):
            return result
        offset = address - start_address
        registers[offset : offset + count] = result
        return None

    return action
