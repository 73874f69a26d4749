"""The simulated rate table: a table profile (``drivers/profiles/table``) served over real Modbus TCP, or
Modbus RTU on a pty (as the simulated chamber's, ``simulators.chamber_server``).

Served by :class:`~simulators.modbus_tcp.ModbusTcpDeviceServer`; this class is its register device. The
register layout, types and limits come from the same YAML map the driver reads; an address outside the
map gets exception 2. Commands act on the :class:`~simulators.world.World` at
``clock.now_ns()``; reads are ``world.table_state`` at that instant, so one read is one latched snapshot.

Controller behaviour (documented for hosts in ``drivers/TABLE_MAP.md``): a command is carried out only
when the command word and a sequence number newer than the acknowledged one arrive in one write; writes
of out-of-range values are refused with exception 3, partial writes of a multi-register value with
exception 2. The watchdog trips when the host heartbeat has not changed for longer than the timeout
while the table is enabled: fault 2 and a controlled stop. Under a virtual clock it is checked in a
clock advance hook, which stops the table at the exact deadline (register the server before anything
that evaluates the world further, e.g. the IMU server); under a real clock it is checked every controller
tick (``tick_s``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from pymodbus.constants import ExcCodes
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers.clock import Clock, Timer, VirtualClock
from drivers.regmap import (
    RegisterBlock,
    RegisterField,
    decode_field,
    encode_field,
    load_register_map,
    raw_value,
)
from drivers.table import DEFAULT_TABLE_PROFILE, TableFault, TableMap, table_map
from simulators.faults import FaultPlan, ModbusFaultInjector
from simulators.modbus_tcp import ModbusTcpDeviceServer, Table
from simulators.serial_pty import RtuOnPty, rtu_action

if TYPE_CHECKING:
    from simulators.world import World

Params = dict[str, float | str]
# The controller's device heartbeat counts its nominal 10 ms ticks of device time, whatever tick a
# scaled real-time run checks the watchdog at: sped up 500 times, a host still sees it move between
# two readings, and 65536 ticks (655 s) are far more than any watchdog timeout (a host waits that long
# before it calls a standing counter frozen).
DEVICE_TICK_US = 10_000


@dataclass(frozen=True)
class CommandRecord:
    """A command the simulated controller received with a new sequence number (or a watchdog trip)."""

    t_ns: int
    command: str
    params: Params = field(default_factory=dict)
    result: str = "ACCEPTED"


class TableServer:
    """Simulated single-axis rate table on Modbus TCP (unit ``unit_id``), backed by ``world``."""

    function_codes = frozenset({3, 4, 6, 16, 23})

    def __init__(
        self,
        world: World,
        clock: Clock,
        *,
        max_rate_dps: float | None = None,
        max_accel_dps2: float | None = None,
        faults: FaultPlan | None = None,
        profile: str = DEFAULT_TABLE_PROFILE,
        unit_id: int = 1,
        tick_s: float = 0.01,
    ) -> None:
        if tick_s <= 0:
            raise ValueError(f"tick_s must be > 0 (got {tick_s})")
        self.world = world
        self.clock = clock
        self.map: TableMap = table_map(load_register_map("table", profile))
        caps = self.map.capabilities
        self._sequenced = caps.commands == "sequenced"
        self._has_watchdog = caps.watchdog == "controller"
        self._dial = caps.angle != "total"
        self._counts_per_rev = caps.counts_per_rev
        # A controller commanded by coils: the coil address of each command.
        self._coil_commands: dict[int, str] = {}
        if caps.control == "coils":
            self.function_codes = type(self).function_codes | {5}
            self._coil_commands = {address: name for name, address in self.map.control_codes.items()}
        drive = world.truth.table
        self.max_rate_dps = self._device_limit("rate_setpoint_dps", max_rate_dps, drive.max_rate_dps)
        self.max_accel_dps2 = self._device_limit("accel_limit_dps2", max_accel_dps2, drive.max_accel_dps2)
        self.unit_id = unit_id
        self.tick_s = tick_s
        self.injector = ModbusFaultInjector(faults, clock)
        self.command_log: list[CommandRecord] = []
        self.boot_ns = clock.now_ns()
        holding = [f for f in self.map.regmap.fields.values() if f.table == "holding"]
        self._holding_fields = sorted(holding, key=lambda f: f.address)
        self._holding = [0] * max(f.end for f in holding)
        self._holding_values: dict[str, float | int | str] = {}
        # The status word's bit values by name; a bit the map lacks is 0 (the flag is not shown).
        flags = (
            *("ENABLED", "MOVING", "AT_RATE", "IN_POSITION", "HOMED"),
            *("FAULT", "ESTOP", "REMOTE", "WATCHDOG_OK"),
        )
        self._status_bit = {
            name: 1 << self.map.status_bits[name] if name in self.map.status_bits else 0 for name in flags
        }
        inputs = [f for f in self.map.regmap.fields.values() if f.table == "input"]
        self._valid_holding = frozenset(a for f in holding for a in range(f.address, f.end))
        self._valid_input = frozenset(a for f in inputs for a in range(f.address, f.end))
        self._mapped_spans: dict[tuple[str, int, int], bool] = {}
        # The input table from address 0, one struct call per poll; a field of the map this controller
        # has no value for reads 0.
        self._input_block = RegisterBlock(inputs, 0, max(f.end for f in inputs))
        # A drive without an enable command is enabled from power-up.
        self._enabled = self.map.always_enabled
        if self._enabled:
            world.table_enable(self.boot_ns, True)
        self._mode = "IDLE"
        self._ack = 0
        self._result = "NONE"
        self._watchdog_tripped = False
        self._estop_pressed = False
        # A frozen controller's Modbus side answers with the input image of the moment it froze.
        self._frozen_inputs: list[int] | None = None
        self._last_heartbeat_ns = self.boot_ns
        self._server: ModbusTcpDeviceServer | None = None
        self._rtu: RtuOnPty | None = None
        self._ticker: Timer | None = None

    @property
    def faults(self) -> FaultPlan | None:
        return self.injector.plan

    @faults.setter
    def faults(self, plan: FaultPlan | None) -> None:
        self.injector.plan = plan

    def _device_limit(self, name: str, value: float | None, physical: float) -> float:
        # The device limit a host sees: at most the map's ceiling and what the simulated drive can do.
        if name not in self.map.regmap.fields:
            return physical if value is None else min(value, physical)
        ceiling = self.map.field(name).maximum
        assert ceiling is not None, f"{name} needs a maximum in the table map"
        ceiling = min(ceiling, physical)
        if value is None:
            return ceiling
        if not 0 < value <= ceiling:
            raise ValueError(f"{name} limit must be in (0, {ceiling:g}] (map and drive limits), got {value}")
        return value

    # -- lifecycle ------------------------------------------------------------------------------------

    async def start_tcp(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Serve on ``host:port`` (0 picks a free port); returns the bound port."""
        if self._server is not None or self._rtu is not None:
            raise RuntimeError("table server already started")
        self._server = ModbusTcpDeviceServer(self, self.injector, unit_id=self.unit_id)
        port = await self._server.start(host, port)
        self._start_controller()
        return port

    async def start_rtu(self, *, baudrate: int = 19200) -> str:
        """Serve Modbus RTU on a pty; return the path the client opens (8N1; ptys ignore the baud rate)."""
        if self._server is not None or self._rtu is not None:
            raise RuntimeError("table server already started")
        self._rtu = await RtuOnPty.start(
            self._rtu_device(), baudrate=baudrate, trace_packet=self.injector.trace_packet
        )
        self._start_controller()
        return self._rtu.client_path

    def _start_controller(self) -> None:
        if isinstance(self.clock, VirtualClock):
            self.clock.add_advance_hook(self._on_advance)
        else:
            self._ticker = self.clock.every(self.tick_s, self._on_tick, name="table controller tick")

    async def stop(self) -> None:
        if self._server is None and self._rtu is None:
            return
        if self._ticker is not None:
            self._ticker.cancel()
            self._ticker = None
        if isinstance(self.clock, VirtualClock):
            self.clock.remove_advance_hook(self._on_advance)
        if self._server is not None:
            await self._server.stop()
            self._server = None
        if self._rtu is not None:
            await self._rtu.stop()
            self._rtu = None

    def _rtu_device(self) -> SimDevice:
        # pymodbus holds a register image per field; every request is answered by ``rtu_action`` from
        # the controller's own registers (the same ones the TCP server serves).
        blocks = {
            table: [
                SimData(
                    f.address, count=f.count, values=0, datatype=DataType.REGISTERS, readonly=not f.writable
                )
                for f in sorted(self.map.regmap.fields.values(), key=lambda f: f.address)
                if f.table == table
            ]
            for table in ("holding", "input")
        }
        placeholder = [SimData(0, count=1, datatype=DataType.INVALID)]
        return SimDevice(
            id=self.unit_id,
            simdata=(
                [
                    SimData(
                        0, count=max(self._coil_commands, default=0) + 1, values=False, datatype=DataType.BITS
                    )
                ],
                [SimData(0, count=1, values=False, datatype=DataType.BITS)],
                blocks["holding"] or placeholder,
                blocks["input"] or placeholder,
            ),
            action=rtu_action(self, self.function_codes, self.injector),
        )

    # -- fault injection --------------------------------------------------------------------------------

    def press_estop(self) -> None:
        """The hardwired emergency stop: the drive brakes hard, fault 1, ESTOP set until released."""
        t_ns = self.clock.now_ns()
        self._estop_pressed = True
        self.world.table_fault(t_ns, TableFault.ESTOP)
        self._enabled = False
        self._mode = "IDLE"
        self.command_log.append(CommandRecord(t_ns, "ESTOP", {}, "FAULT"))

    def release_estop(self) -> None:
        """Release the e-stop button; the fault stays latched until RESET_FAULT."""
        self._estop_pressed = False

    def inject_fault(self, code: TableFault) -> None:
        """A drive-side fault (OVERSPEED, DRIVE, LIMIT): the table brakes hard and reports ``code``."""
        if code in (TableFault.NONE, TableFault.ESTOP, TableFault.WATCHDOG):
            raise ValueError("inject_fault is for drive faults; use press_estop, or stop the heartbeat")
        t_ns = self.clock.now_ns()
        self.world.table_fault(t_ns, code)
        self._enabled = False
        self._mode = "IDLE"
        self.command_log.append(CommandRecord(t_ns, f"FAULT_{code.name}", {}, "FAULT"))

    def freeze_controller(self) -> None:
        """The controller's firmware hangs while its Modbus interface still answers: every input
        register keeps the value of this moment (device heartbeat and time included), writes are taken
        and ignored, its watchdog no longer runs, and the drive goes on doing what it was doing."""
        t_ns = self.clock.now_ns()
        self._frozen_inputs = self._input_registers(t_ns)
        self.command_log.append(CommandRecord(t_ns, "CONTROLLER_FROZEN", {}, "FAULT"))

    # -- watchdog -------------------------------------------------------------------------------------

    def _watchdog_deadline_ns(self) -> int | None:
        if not self._has_watchdog:
            return None
        timeout_ms = self._holding_value("watchdog_timeout_ms")
        # A frozen controller's watchdog no longer runs.
        if not timeout_ms or not self._enabled or self._watchdog_tripped or self._frozen_inputs is not None:
            return None
        return self._last_heartbeat_ns + int(timeout_ms) * 1_000_000

    async def _on_advance(self, t_ns: int) -> None:
        # Trips only once the deadline is strictly in the past, so a heartbeat exactly at it still counts.
        deadline = self._watchdog_deadline_ns()
        if deadline is not None and deadline < t_ns:
            self._trip_watchdog(deadline)

    async def _on_tick(self) -> None:
        self._check_watchdog(self.clock.now_ns())

    def _check_watchdog(self, t_ns: int) -> None:
        deadline = self._watchdog_deadline_ns()
        if deadline is not None and deadline < t_ns:
            self._trip_watchdog(t_ns)

    def _trip_watchdog(self, t_ns: int) -> None:
        accel = self._stop_accel_dps2()
        self._watchdog_tripped = True
        self._mode = "IDLE"
        self.world.table_stop(t_ns, accel)
        self.command_log.append(CommandRecord(t_ns, "WATCHDOG_STOP", {"accel_limit_dps2": accel}, "FAULT"))

    # -- Modbus ---------------------------------------------------------------------------------------

    def _mapped(self, table: Table, address: int, count: int) -> bool:
        # The same spans arrive at every poll: each is checked once.
        key = (table, address, count)
        known = self._mapped_spans.get(key)
        if known is None:
            valid = self._valid_input if table == "input" else self._valid_holding
            known = self._mapped_spans[key] = all(a in valid for a in range(address, address + count))
        return known

    def read_registers(self, table: Table, address: int, count: int) -> list[int] | ExcCodes:
        if not self._mapped(table, address, count):
            return ExcCodes.ILLEGAL_ADDRESS
        t_ns = self.clock.now_ns()
        self._check_watchdog(t_ns)
        if table == "input":
            inputs = self._input_registers(t_ns) if self._frozen_inputs is None else self._frozen_inputs
            return inputs[address : address + count]
        return self._holding[address : address + count]

    def write_registers(self, address: int, values: list[int]) -> ExcCodes | None:
        if not self._mapped("holding", address, len(values)):
            return ExcCodes.ILLEGAL_ADDRESS
        if self._frozen_inputs is not None:
            return None
        t_ns = self.clock.now_ns()
        self._check_watchdog(t_ns)
        return self._write(t_ns, address, values)

    def _write(self, t_ns: int, address: int, values: list[int]) -> ExcCodes | None:
        end = address + len(values)
        touched = [f for f in self._holding_fields if f.address < end and f.end > address]
        if any(f.address < address or f.end > end for f in touched):
            return ExcCodes.ILLEGAL_ADDRESS
        image = list(self._holding)
        image[address:end] = values
        decoded: dict[str, float | int | str] = {}
        for f in touched:
            value = self._valid_value(f, image[f.address : f.end])
            if value is None:
                return ExcCodes.ILLEGAL_VALUE
            decoded[f.name] = value
        if not self._sequenced:
            return self._write_plain(t_ns, image, decoded)
        if ("command" in decoded) != ("command_sequence" in decoded):
            return ExcCodes.ILLEGAL_VALUE
        command = None
        if "command" in decoded:
            command = self._command_name(int(decoded["command"]))
            if command is None:
                return ExcCodes.ILLEGAL_VALUE
            sequence = int(decoded["command_sequence"])
            # Serial-number arithmetic (RFC 1982): only a sequence ahead of the acknowledged one is new, so
            # a late duplicate of an older command is ignored too. An ignored write leaves no trace.
            if not 0 < (sequence - self._ack) % 0x10000 < 0x8000:
                return None
            cmd = self.map.field("command")
            image[cmd.address : cmd.end] = encode_field(cmd, 0)
        if "watchdog_timeout_ms" in decoded or (
            "host_heartbeat" in decoded and decoded["host_heartbeat"] != self._holding_value("host_heartbeat")
        ):
            self._last_heartbeat_ns = t_ns
        self._holding = image
        self._holding_values.clear()
        if command is not None:
            self._result = self._execute(t_ns, command)
            self._ack = int(decoded["command_sequence"])
        return None

    def write_coil(self, address: int, value: bool) -> ExcCodes | None:
        """A command coil: setting it carries out its command (clearing it does nothing)."""
        command = self._coil_commands.get(address)
        if command is None:
            return ExcCodes.ILLEGAL_ADDRESS
        if self._frozen_inputs is not None or not value:
            return None
        t_ns = self.clock.now_ns()
        self._check_watchdog(t_ns)
        self._result = self._execute(t_ns, {"RUN": "START", "MOVE": "START"}.get(command, command), command)
        return None

    def _write_plain(
        self, t_ns: int, image: list[int], decoded: dict[str, float | int | str]
    ) -> ExcCodes | None:
        """A plain controller: every write of the control word carries out its code, which stays there."""
        command = None
        if "control" in decoded:
            codes = {code: name for name, code in self.map.control_codes.items()}
            command = codes.get(int(decoded["control"]))
            if command is None:
                return ExcCodes.ILLEGAL_VALUE
        self._holding = image
        self._holding_values.clear()
        if command is not None:
            self._result = self._execute(
                t_ns, {"RUN": "START", "MOVE": "START"}.get(command, command), command
            )
        return None

    def _valid_value(self, f: RegisterField, registers: list[int]) -> float | int | str | None:
        try:
            value = decode_field(f, registers)
            raw_value(f, value)
        except ValueError:
            return None
        limit = {
            "rate_setpoint_dps": self.max_rate_dps,
            "position_max_rate_dps": self.max_rate_dps,
            "accel_limit_dps2": self.max_accel_dps2,
        }.get(f.name)
        if limit is not None and abs(float(value)) > limit:
            return None
        return value

    def _command_name(self, word: int) -> str | None:
        for name, bit in self.map.command_bits.items():
            if word == 1 << bit:
                return name
        return None

    def _holding_value(self, name: str) -> float | int | str:
        # Read at every poll, changed only by writes (which clear the cache).
        value = self._holding_values.get(name)
        if value is None:
            f = self.map.field(name)
            value = self._holding_values[name] = decode_field(f, self._holding[f.address : f.end])
        return value

    def _stop_accel_dps2(self) -> float:
        if "accel_limit_dps2" not in self.map.regmap.fields:
            return self.max_accel_dps2
        accel = float(self._holding_value("accel_limit_dps2"))
        return accel if accel > 0 else self.max_accel_dps2

    # -- the controller -------------------------------------------------------------------------------

    def _fault_code(self, world_fault: int) -> TableFault:
        if world_fault:
            return TableFault(world_fault)
        return TableFault.WATCHDOG if self._watchdog_tripped else TableFault.NONE

    def _execute(self, t_ns: int, command: str, code: str | None = None) -> str:
        state = self.world.table_state(t_ns)
        fault = self._fault_code(state.fault)
        params: Params = {}
        result = "ACCEPTED"
        if command == "STOP":
            params["accel_limit_dps2"] = accel = self._stop_accel_dps2()
            # After a fault the drive is already braking; a gentler stop must not override it.
            if self._enabled and fault == TableFault.NONE and self._mode != "IDLE":
                self.world.table_stop(t_ns, accel)
            self._mode = "IDLE"
        elif command == "RESET_FAULT":
            if self._estop_pressed:
                result = "REJECTED_ESTOP"
            elif state.moving:
                result = "REJECTED_MOVING"
            else:
                if state.fault:
                    self.world.table_fault(t_ns, TableFault.NONE)
                self._watchdog_tripped = False
                self._last_heartbeat_ns = t_ns
                if self.map.always_enabled and not self._enabled:
                    self.world.table_enable(t_ns, True)
                    self._enabled = True
        elif command == "DISABLE":
            if state.moving:
                result = "REJECTED_MOVING"
            else:
                if self._enabled:
                    self.world.table_enable(t_ns, False)
                self._enabled = False
                self._mode = "IDLE"
        elif self._estop_pressed or fault == TableFault.ESTOP:
            result = "REJECTED_ESTOP"
        elif fault != TableFault.NONE:
            result = "REJECTED_FAULT"
        elif command == "ENABLE":
            if not self._enabled:
                self.world.table_enable(t_ns, True)
            self._enabled = True
            self._last_heartbeat_ns = t_ns
        elif not self._enabled:
            result = "REJECTED_NOT_ENABLED"
        else:
            result = self._start(t_ns, command, params, code)
        self.command_log.append(CommandRecord(t_ns, command, params, result))
        return result

    def _start(self, t_ns: int, command: str, params: Params, code: str | None) -> str:
        if code is not None:
            mode = "RATE" if code == "RUN" else "POSITION"
        else:
            mode = "POSITION" if command == "HOME" else str(self._holding_value("mode"))
        # A controller without an acceleration set point ramps at its own (the drive's) limit.
        has_accel = "accel_limit_dps2" in self.map.regmap.fields
        accel = float(self._holding_value("accel_limit_dps2")) if has_accel else self.max_accel_dps2
        params.update(mode=mode, accel_limit_dps2=accel)
        if mode == "IDLE" or accel <= 0:
            return "REJECTED_PARAMETER"
        if mode == "RATE":
            rate = float(self._holding_value("rate_setpoint_dps"))
            params["rate_setpoint_dps"] = rate
            self.world.table_rate(t_ns, rate, accel)
        else:
            # HOME goes to the index mark at total angle 0, which also unwinds the cable.
            angle = 0.0 if command == "HOME" else float(self._holding_value("position_setpoint_deg"))
            if self._dial:
                # The dial's set point, reached the short way round from where the table is.
                now_deg = self.world.table_state(t_ns).angle_deg
                angle = now_deg + (angle - now_deg % 360.0 + 180.0) % 360.0 - 180.0
            if "position_max_rate_dps" in self.map.regmap.fields:
                max_rate = float(self._holding_value("position_max_rate_dps"))
            else:
                max_rate = abs(float(self._holding_value("rate_setpoint_dps")))
            params.update(position_setpoint_deg=angle, position_max_rate_dps=max_rate)
            if max_rate <= 0:
                return "REJECTED_PARAMETER"
            self.world.table_position(t_ns, angle, max_rate, accel)
        self._mode = mode
        return "ACCEPTED"

    def _input_registers(self, t_ns: int) -> list[int]:
        state = self.world.table_state(t_ns)
        fault = self._fault_code(state.fault)
        timeout_ms = int(self._holding_value("watchdog_timeout_ms")) if self._has_watchdog else 0
        heartbeat_fresh = t_ns - self._last_heartbeat_ns <= timeout_ms * 1_000_000
        bits = self._status_bit
        status = (
            bits["ENABLED"] * self._enabled
            | bits["MOVING"] * state.moving
            | bits["AT_RATE"] * (state.at_rate and self._mode == "RATE")
            | bits["IN_POSITION"] * (state.in_position and self._mode == "POSITION")
            # The simulated encoder is absolute: the angle reference is always valid.
            | bits["HOMED"]
            | bits["FAULT"] * (fault != TableFault.NONE)
            | bits["ESTOP"] * self._estop_pressed
            | bits["REMOTE"]
            | bits["WATCHDOG_OK"] * (timeout_ms > 0 and not self._watchdog_tripped and heartbeat_fresh)
        )
        device_us = (t_ns - self.boot_ns) // 1000
        values: dict[str, float | int | str] = {
            "status": status,
            "fault_code": fault.name,
            "active_mode": self._mode,
            "ack_sequence": self._ack,
            "command_result": self._result,
            "device_heartbeat": (device_us // DEVICE_TICK_US) & 0xFFFF,
            "device_time_us": device_us,
            "angle_deg": state.angle_deg % 360.0 if self._dial else state.angle_deg,
            "rate_dps": state.rate_dps,
            "commanded_rate_dps": state.commanded_rate_dps,
            "max_rate_dps": self.max_rate_dps,
            "max_accel_dps2": self.max_accel_dps2,
        }
        if self._counts_per_rev is not None:
            dial = state.angle_deg % 360.0 / 360.0
            values["angle_counts"] = round(dial * self._counts_per_rev) % self._counts_per_rev
        return self._input_block.encode(values)
