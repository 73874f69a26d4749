"""The simulated chamber controller, backed by the simulated world.

The register layout comes from the same chamber profile the driver reads (``watlow_f4t`` by default),
so every address, type, word order, scale and enum is stated once. Reads of the process value come from
``world.chamber_state(clock.now_ns())``; set-point and mode writes go to the world at ``clock.now_ns()``.
Holding registers only (FC 3, 6, 16), unit id 1; an address outside the profile gets exception 2, a
value the controller would refuse (outside the set-point range, unknown enum, a multi-register value
written in part) exception 3 — exception 2 for the partial write, as it addresses half a value.

Served over Modbus TCP on 127.0.0.1 and over Modbus RTU on a pty: two ``os.openpty()`` pairs joined by
an in-process byte pump (a socat pty pair without the extra process); the server opens one slave, the
client gets the other slave's path.
"""

from __future__ import annotations

from typing import Any, Protocol

from pymodbus.constants import ExcCodes
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers.chamber import ChamberFields, chamber_fields
from drivers.regmap import RegisterField, RegisterMap, decode_field, encode_field, load_register_map
from simulators.faults import FaultPlan, ModbusFaultInjector
from simulators.modbus_tcp import ModbusTcpDeviceServer, Table
from simulators.serial_pty import RtuOnPty, rtu_action

HOLDING_FUNCTIONS = (3, 6, 16)


class ChamberWorld(Protocol):
    """What a simulated chamber controller needs of the world: the air, and its set point and mode."""

    revision: int

    def chamber_state(self, t_ns: int) -> Any: ...

    def set_chamber_setpoint(self, t_ns: int, setpoint_c: float) -> None: ...

    def set_chamber_mode(self, t_ns: int, mode: str) -> None: ...


class NowClock(Protocol):
    def now_ns(self) -> int: ...


class ChamberServer:
    """A simulated chamber controller speaking a chamber profile over Modbus TCP and/or RTU (the
    register device of :class:`~simulators.modbus_tcp.ModbusTcpDeviceServer`; pymodbus serves RTU)."""

    # FC4 is understood, but the profile has no input registers: exception 2, as the real controller.
    function_codes = frozenset((*HOLDING_FUNCTIONS, 4))

    def __init__(
        self,
        world: ChamberWorld,
        clock: NowClock,
        *,
        faults: FaultPlan | None = None,
        profile: str = "watlow_f4t",
        unit_id: int = 1,
    ) -> None:
        self.world = world
        self.clock = clock
        self.regmap: RegisterMap = load_register_map("chamber", profile)
        self.roles: ChamberFields = chamber_fields(self.regmap)
        self.unit_id = unit_id
        self.injector = ModbusFaultInjector(faults, clock)
        self._tcp: ModbusTcpDeviceServer | None = None
        self._rtu: RtuOnPty | None = None
        self._touched: dict[tuple[int, int], list[RegisterField]] = {}
        holding = [f for f in self.regmap.fields.values() if f.table == "holding"]
        self._readable = frozenset(a for f in holding for a in range(f.address, f.end))
        self._writable = frozenset(a for f in holding if f.writable for a in range(f.address, f.end))
        self._latch: tuple[tuple[int, int], dict[str, float | int | str], dict[str, list[int]]] | None = None

    @property
    def faults(self) -> FaultPlan | None:
        return self.injector.plan

    @faults.setter
    def faults(self, plan: FaultPlan | None) -> None:
        self.injector.plan = plan

    async def start_tcp(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Listen on ``host:port`` (0 picks a free port); return the bound port."""
        if self._tcp is not None:
            raise RuntimeError("the TCP server is already running")
        server = ModbusTcpDeviceServer(self, self.injector, unit_id=self.unit_id)
        bound = await server.start(host, port)
        self._tcp = server
        return bound

    async def start_rtu(self, *, baudrate: int = 19200) -> str:
        """Serve Modbus RTU on a pty; return the path the client opens (8N1; ptys ignore the baud rate)."""
        if self._rtu is not None:
            raise RuntimeError("the RTU server is already running")
        self._rtu = await RtuOnPty.start(
            self._device(), baudrate=baudrate, trace_packet=self.injector.trace_packet
        )
        return self._rtu.client_path

    async def stop(self) -> None:
        """Stop this instance's servers (never the pymodbus class-level singletons)."""
        if self._tcp is not None:
            await self._tcp.stop()
            self._tcp = None
        if self._rtu is not None:
            await self._rtu.stop()
            self._rtu = None

    # -- the device -----------------------------------------------------------------------------

    def _device(self) -> SimDevice:
        holding = [_block(f) for f in self.regmap.fields.values() if f.table == "holding"]
        inputs = [_block(f) for f in self.regmap.fields.values() if f.table == "input"]
        # SimDevice needs at least one entry per block; an invalid register answers exception 2.
        placeholder = [SimData(0, count=1, datatype=DataType.INVALID)]
        return SimDevice(
            id=self.unit_id,
            simdata=(
                [SimData(0, count=1, values=False, datatype=DataType.BITS)],
                [SimData(0, count=1, values=False, datatype=DataType.BITS)],
                holding or placeholder,
                inputs or placeholder,
            ),
            action=rtu_action(self, self.function_codes, self.injector),
        )

    def read_registers(self, table: Table, address: int, count: int) -> list[int] | ExcCodes:
        if table != "holding" or not all(a in self._readable for a in range(address, address + count)):
            return ExcCodes.ILLEGAL_ADDRESS
        values, encoded = self._latched(self.clock.now_ns())
        registers = [0] * count
        for field in self._touched_fields(address, count):
            if field.name not in values:
                continue
            words = encoded.get(field.name)
            if words is None:
                words = encoded[field.name] = encode_field(field, values[field.name])
            for i, word in enumerate(words):
                if 0 <= field.address + i - address < count:
                    registers[field.address + i - address] = word
        return registers

    def write_registers(self, address: int, values: list[int]) -> ExcCodes | None:
        if not all(a in self._writable for a in range(address, address + len(values))):
            return ExcCodes.ILLEGAL_ADDRESS
        return self._write(self.clock.now_ns(), address, values, self._touched_fields(address, len(values)))

    def _touched_fields(self, address: int, count: int) -> list[RegisterField]:
        touched = self._touched.get((address, count))
        if touched is None:
            touched = self._touched[(address, count)] = [
                f
                for f in self.regmap.fields.values()
                if f.table == "holding" and f.address < address + count and f.end > address
            ]
        return touched

    def _latched(self, t_ns: int) -> tuple[dict[str, float | int | str], dict[str, list[int]]]:
        """The values at ``t_ns`` and their encodings so far, shared by the requests of one poll (a
        profile's fields span several requests) until time moves or the world takes a command."""
        key = (t_ns, self.world.revision)
        if self._latch is None or self._latch[0] != key:
            self._latch = (key, self._values(t_ns), {})
        return self._latch[1], self._latch[2]

    def _values(self, t_ns: int) -> dict[str, float | int | str]:
        state = self.world.chamber_state(t_ns)
        roles = self.roles
        setpoint = float(state.setpoint_c)
        values: dict[str, float | int | str] = {
            roles.air.name: float(state.air_c),
            roles.setpoint.name: setpoint,
        }
        if roles.mode is not None:
            values[roles.mode.name] = str(state.mode)
        if roles.alarm is not None:
            values[roles.alarm.name] = int(state.alarm) if state.alarm else roles.alarm_idle
        # Read-only companions some controllers expose (F4T: SP range, working SP, active mode).
        fields = self.regmap.fields
        if "setpoint_min_c" in fields and roles.setpoint.minimum is not None:
            values["setpoint_min_c"] = roles.setpoint.minimum
        if "setpoint_max_c" in fields and roles.setpoint.maximum is not None:
            values["setpoint_max_c"] = roles.setpoint.maximum
        if "working_setpoint_c" in fields:
            # The simulated loop has no set-point ramp: the working set point is the set point.
            values["working_setpoint_c"] = setpoint
        if "control_mode_active" in fields and roles.mode is not None:
            values["control_mode_active"] = values[roles.mode.name]
        return values

    def _write(
        self, t_ns: int, address: int, values: list[int], touched: list[RegisterField]
    ) -> ExcCodes | None:
        decoded: dict[str, float | int | str] = {}
        for field in touched:
            if field.address < address or field.end > address + len(values):
                return ExcCodes.ILLEGAL_ADDRESS
            if not field.writable:
                return ExcCodes.ILLEGAL_ADDRESS
            offset = field.address - address
            try:
                value = decode_field(field, values[offset : offset + field.count])
                encode_field(field, value)  # the profile's range and enum checks
            except ValueError:
                return ExcCodes.ILLEGAL_VALUE
            decoded[field.name] = value
        roles = self.roles
        if roles.mode is not None and decoded.get(roles.mode.name) == "manual":
            # The simulated loop has no manual output power; the controller refuses the mode.
            return ExcCodes.ILLEGAL_VALUE
        for name, value in decoded.items():
            if name == roles.setpoint.name:
                self.world.set_chamber_setpoint(t_ns, float(value))
            elif roles.mode is not None and name == roles.mode.name:
                self.world.set_chamber_mode(t_ns, str(value))
        return None


def _block(field: RegisterField) -> SimData:
    return SimData(
        field.address, count=field.count, values=0, datatype=DataType.REGISTERS, readonly=not field.writable
    )
