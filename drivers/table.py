"""Single-axis rate table: the :class:`RateTable` interface and its Modbus driver.

The Modbus map is ours (``profiles/table/fogcal_table_v1.yaml``, explained in ``TABLE_MAP.md``). Every
command is one FC16 write of ``[parameters..., command, command_sequence]`` with a new sequence number;
the table executes a sequence number at most once, so a command whose reply was lost can be sent again
with the same number without being applied twice. The driver never assumes a command landed: it reads
the acknowledged sequence number, the command result and the resulting state back.

Times: a state's ``t_ns`` is on the campaign clock. The table latches its own microsecond clock with the
angle; the driver maps it onto the campaign clock with an offset that is kept inside the bounds every
request gives (the latch happened between sending the request and receiving the reply), so the mapped
time is as good as the best round trip seen and follows a drifting device clock. A map without
``device_time_us`` gets the request/reply midpoint instead.
"""

from __future__ import annotations

import enum
import functools
import itertools
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Literal, NoReturn, Protocol

from pydantic import Field, model_validator

from drivers.clock import Clock, Timer
from drivers.config import ConfigError, FieldValueError, StrictModel, format_field, line_of
from drivers.errors import DeviceError
from drivers.modbus import ModbusError, ModbusLink
from drivers.regmap import RegisterBlock, RegisterField, RegisterMap, encode_field

log = logging.getLogger(__name__)

# The profile of a station file that names none, and of the simulated table.
DEFAULT_TABLE_PROFILE = "fogcal_table_v1"


class TableStatus(enum.IntFlag):
    """Bits of :attr:`TableState.status` (the ``/table/state`` status word), whatever the device map."""

    ENABLED = 1 << 0
    MOVING = 1 << 1
    AT_RATE = 1 << 2
    IN_POSITION = 1 << 3
    HOMED = 1 << 4
    FAULT = 1 << 5
    ESTOP = 1 << 6
    REMOTE = 1 << 7
    WATCHDOG_OK = 1 << 8


# Plain ints for the state properties, read at every 10 Hz poll (IntFlag arithmetic is slow).
_ENABLED, _MOVING, _AT_RATE, _IN_POSITION, _ESTOP, _FAULT = (
    int(TableStatus[name]) for name in ("ENABLED", "MOVING", "AT_RATE", "IN_POSITION", "ESTOP", "FAULT")
)


class TableFault(enum.IntEnum):
    """Fault codes of :attr:`TableState.fault`."""

    NONE = 0
    ESTOP = 1
    WATCHDOG = 2
    OVERSPEED = 3
    DRIVE = 4
    LIMIT = 5


@dataclass(frozen=True)
class TableState:
    """One consistent table reading: total unwrapped angle, rate, status bits and fault at ``t_ns``."""

    t_ns: int
    angle_deg: float
    rate_dps: float
    status: int
    fault: int
    mode: str = "IDLE"
    commanded_rate_dps: float = 0.0
    # Half the round trip of the reading when ``t_ns`` is the host's request midpoint; 0 when latched.
    t_uncertainty_ns: int = 0

    @property
    def enabled(self) -> bool:
        return bool(self.status & _ENABLED)

    @property
    def moving(self) -> bool:
        return bool(self.status & _MOVING)

    @property
    def at_rate(self) -> bool:
        return bool(self.status & _AT_RATE)

    @property
    def in_position(self) -> bool:
        return bool(self.status & _IN_POSITION)

    @property
    def estop(self) -> bool:
        return bool(self.status & _ESTOP)

    @property
    def faulted(self) -> bool:
        return self.fault != TableFault.NONE or bool(self.status & _FAULT)


class TableError(DeviceError):
    """The table could not be reached, refused a command or did not follow it; the message is one line."""


class TableControllerFrozen(TableError):
    """The table answers, but its controller's heartbeat counter stands still: it no longer acts on
    anything, commands included (a table that was turning turns on)."""


class TableCommandRejected(TableError):
    """The table answered a command with a refusal (Modbus exception or a rejected command result)."""


class RateTable(Protocol):
    """A single-axis rate table. Angles in degrees (total, unwrapped), rates in °/s, accelerations in °/s².

    Commands return once the table has acknowledged them and its state shows them in effect (not once
    the motion is complete); they raise :class:`TableError` otherwise.

    ``max_rate_dps`` and ``max_accel_dps2`` are the controller's own limits once connected (0: unknown).
    """

    max_rate_dps: float
    max_accel_dps2: float

    async def connect(self) -> None: ...

    async def close(self) -> None:
        """Stop the table if it is moving (best effort), then release the link."""
        ...

    async def read_state(self) -> TableState: ...

    async def enable(self) -> None:
        """Arm the watchdog, start the heartbeat and enable the drive."""
        ...

    async def disable(self) -> None:
        """Disable the drive (refused while moving) and stop the heartbeat."""
        ...

    async def set_rate(self, rate_dps: float, accel_dps2: float) -> None:
        """Rate mode: ramp at ``accel_dps2`` to ``rate_dps``."""
        ...

    async def move_to(self, angle_deg: float, max_rate_dps: float, accel_dps2: float) -> None:
        """Position mode: trapezoidal move to the total angle ``angle_deg``."""
        ...

    async def stop(self, accel_dps2: float | None = None) -> None:
        """Controlled deceleration to rest (at ``accel_dps2``, or the last acceleration limit)."""
        ...

    async def reset_fault(self) -> None: ...

    async def wait_at_rest(self, timeout_s: float) -> TableState:
        """Poll until the table is not moving; TableError after ``timeout_s`` clock seconds."""
        ...


# -- the map's roles -----------------------------------------------------------------------------------

# Fields every table has, whatever it can do: a rate set point, a status word, the angle and the rate.
ALWAYS_HOLDING = ("rate_setpoint_dps", "position_setpoint_deg")
ALWAYS_SNAPSHOT = ("status", "rate_dps")
# v1's fields, needed by the capabilities that use them.
SEQUENCED_HOLDING = ("command_sequence",)
SEQUENCED_SNAPSHOT = ("ack_sequence", "command_result")
BITS_HOLDING = ("position_max_rate_dps", "accel_limit_dps2", "mode", "command")
WATCHDOG_HOLDING = ("watchdog_timeout_ms", "host_heartbeat")
COMMANDS = ("ENABLE", "DISABLE", "START", "STOP", "RESET_FAULT", "HOME")
# A control register's codes: RUN turns at the rate set point, MOVE goes to the position set point.
CONTROL_CODES = ("RUN", "STOP", "RESET_FAULT", "MOVE", "ENABLE", "DISABLE")
REQUIRED_CODES = ("RUN", "STOP", "RESET_FAULT", "MOVE")
MODES = ("IDLE", "RATE", "POSITION")
RESULTS = ("NONE", "ACCEPTED")


class Capabilities(StrictModel):
    """What the controller has (``device.capabilities`` of a profile); the defaults are fogcal_table_v1.

    ``commands``: ``sequenced`` (command word + sequence number, acknowledged with a result) or
    ``verified`` (parameters and the control register written, then read back). ``time``: ``latched``
    (``device_time_us`` latched with the angle) or ``host`` (the request/reply midpoint, uncertain by
    half the round trip). ``watchdog``: ``controller`` (armed and fed by the host) or ``none``.
    ``heartbeat``: ``counter`` (``device_heartbeat``, a frozen controller is detected) or ``none``.
    ``angle``: ``total`` (unwrapped degrees), ``wrapped`` (degrees in [0, 360)) or ``counts``
    (``angle_counts`` within one revolution of ``counts_per_rev``). ``control``: ``bits`` (one bit per
    command in ``command``, v1), ``codes`` (a code per command in the ``control`` register) or
    ``coils`` (a coil per command, set to carry it out).
    """

    commands: Literal["sequenced", "verified"] = "sequenced"
    time: Literal["latched", "host"] = "latched"
    watchdog: Literal["controller", "none"] = "controller"
    heartbeat: Literal["counter", "none"] = "counter"
    angle: Literal["total", "wrapped", "counts"] = "total"
    counts_per_rev: Annotated[int, Field(ge=2)] | None = None
    control: Literal["bits", "codes", "coils"] = "bits"

    @model_validator(mode="before")
    @classmethod
    def _known(cls, data: Any) -> Any:
        if isinstance(data, dict):
            for key in data:
                if key not in cls.model_fields:
                    allowed = ", ".join(cls.model_fields)
                    raise FieldValueError((str(key),), f"unknown capability (allowed: {allowed})")
        return data

    @model_validator(mode="after")
    def _consistent(self) -> Capabilities:
        if (self.angle == "counts") != (self.counts_per_rev is not None):
            raise FieldValueError(("counts_per_rev",), "needed with angle: counts, and only then")
        if self.commands == "sequenced" and self.control != "bits":
            raise FieldValueError(
                ("control",), "commands: sequenced needs control: bits (the v1 command word)"
            )
        return self


class _Snapshot(StrictModel):
    first: str
    last: str


class _DeviceSection(StrictModel):
    capabilities: Capabilities = Capabilities()
    command_bits: dict[str, int] | None = None
    control_codes: dict[str, int] | None = None
    control_coils: dict[str, int] | None = None
    status_bits: dict[str, int] = Field(min_length=1)
    snapshot: _Snapshot


@dataclass(frozen=True)
class TableMap:
    """A rate-table register map with its roles checked: capabilities, command and status bits (or
    control codes, or coil addresses, by command), the snapshot block."""

    regmap: RegisterMap
    command_bits: Mapping[str, int]
    status_bits: Mapping[str, int]
    snapshot: tuple[RegisterField, ...]
    capabilities: Capabilities
    control_codes: Mapping[str, int]

    @property
    def snapshot_address(self) -> int:
        return self.snapshot[0].address

    @property
    def snapshot_count(self) -> int:
        return self.snapshot[-1].end - self.snapshot[0].address

    @property
    def snapshot_table(self) -> Literal["holding", "input"]:
        return self.snapshot[0].table

    @property
    def always_enabled(self) -> bool:
        """A drive without an enable command is enabled whenever it is free of faults."""
        return self.capabilities.control != "bits" and "ENABLE" not in self.control_codes

    def field(self, name: str) -> RegisterField:
        return self.regmap.field(name)

    def decode_snapshot(self, registers: list[int]) -> dict[str, Any]:
        """Decoded snapshot fields from the registers of one read of the snapshot block."""
        return self.snapshot_block.decode(registers)

    @functools.cached_property
    def snapshot_block(self) -> RegisterBlock:
        """The snapshot's fields as one block (decoded at 10 Hz for a whole campaign)."""
        return RegisterBlock(self.snapshot, self.snapshot_address, self.snapshot_count)

    def canonical_status(self, device_status: int) -> int:
        """The device's status word translated bit by bit (by name) into :class:`TableStatus`."""
        status = 0
        for bit, canonical in self._status_translation:
            if device_status >> bit & 1:
                status |= canonical
        return status

    @functools.cached_property
    def _status_translation(self) -> tuple[tuple[int, int], ...]:
        return tuple((bit, int(TableStatus[name])) for name, bit in self.status_bits.items())


def table_map(regmap: RegisterMap) -> TableMap:
    """Check that ``regmap`` is a usable rate-table map; ConfigError (file, line, field) if not."""
    device = regmap.device_section(_DeviceSection)
    caps = device.capabilities
    holding = [*ALWAYS_HOLDING]
    snapshot_names = [*ALWAYS_SNAPSHOT, "angle_counts" if caps.angle == "counts" else "angle_deg"]
    if caps.commands == "sequenced":
        holding += SEQUENCED_HOLDING
        snapshot_names += SEQUENCED_SNAPSHOT
    if caps.control == "bits":
        holding += BITS_HOLDING
        snapshot_names.append("active_mode")
    elif caps.control == "codes":
        holding.append("control")
    if caps.watchdog == "controller":
        holding += WATCHDOG_HOLDING
    if caps.time == "latched":
        snapshot_names.append("device_time_us")
    if caps.heartbeat == "counter":
        snapshot_names.append("device_heartbeat")
    for name in holding:
        regmap.check_field(name, ("fields",), writable=True)
    for name in snapshot_names:
        regmap.check_field(name, ("fields",))
    for name in ("accel_limit_dps2", "position_max_rate_dps"):
        if name in regmap.fields:
            regmap.check_field(name, ("fields", name), writable=True)
    _check_enums(regmap, caps)
    command_bits = _bit_table(regmap, "command_bits", device.command_bits, COMMANDS, caps.control == "bits")
    codes = _code_table(regmap, "control_codes", device.control_codes, caps.control == "codes")
    coils = _code_table(regmap, "control_coils", device.control_coils, caps.control == "coils")
    status_bits = _bit_table(regmap, "status_bits", device.status_bits, tuple(TableStatus.__members__), True)
    needed_bits = ["MOVING", "IN_POSITION", *(["ENABLED"] if "ENABLE" in codes or command_bits else [])]
    for name in needed_bits:
        if name not in status_bits:
            _bad(regmap, ("device", "status_bits"), f"{name} is missing")
    first = regmap.check_field(device.snapshot.first, ("device", "snapshot", "first"))
    last = regmap.check_field(device.snapshot.last, ("device", "snapshot", "last"))
    if first.table != last.table:
        _bad(regmap, ("device", "snapshot"), "first and last must be in the same register table")
    in_table = [f for f in regmap.fields.values() if f.table == first.table]
    snapshot = tuple(
        sorted((f for f in in_table if first.address <= f.address <= last.address), key=_address)
    )
    for before, after in itertools.pairwise(snapshot):
        if after.address != before.end:
            _bad(regmap, ("device", "snapshot"), f"the snapshot block has a gap before {after.name}")
    optional = [name for name in ("fault_code", "commanded_rate_dps") if name in regmap.fields]
    for name in [*snapshot_names, *(n for n in optional if regmap.field(n).table == first.table)]:
        if regmap.field(name) not in snapshot:
            _bad(regmap, ("device", "snapshot"), f"the snapshot block must contain {name}")
    return TableMap(regmap, command_bits, status_bits, snapshot, caps, codes or coils)


def _check_enums(regmap: RegisterMap, caps: Capabilities) -> None:
    checks: list[tuple[str, tuple[str, ...]]] = []
    if caps.commands == "sequenced":
        checks.append(("command_result", RESULTS))
    if caps.control == "bits":
        checks += [("mode", MODES), ("active_mode", MODES)]
    for name, allowed in checks:
        known = regmap.field(name).enum
        if known is None or not set(allowed) <= set(known):
            _bad(regmap, ("fields", name, "enum"), f"must be an enum with at least {', '.join(allowed)}")
    if "fault_code" in regmap.fields:
        for name, raw in (regmap.field("fault_code").enum or {}).items():
            if name not in TableFault.__members__ or TableFault[name] != raw:
                _bad(regmap, ("fields", "fault_code", "enum", name), "fault codes must be as in TABLE_MAP.md")


def _bit_table(
    regmap: RegisterMap, key: str, bits: dict[str, int] | None, allowed: tuple[str, ...], needed: bool
) -> dict[str, int]:
    if bits is None:
        if needed:
            _bad(regmap, ("device",), f"{key} is missing")
        return {}
    if not needed:
        _bad(regmap, ("device", key), "only with control: bits; leave it out")
    for name, bit in bits.items():
        if name not in allowed:
            _bad(regmap, ("device", key, name), f"unknown name (allowed: {', '.join(allowed)})")
        if not 0 <= bit <= 15:
            _bad(regmap, ("device", key, name), f"bit number must be 0..15 (got {bit})")
    if len(set(bits.values())) != len(bits):
        _bad(regmap, ("device", key), "bit numbers must be distinct")
    if key == "command_bits":
        for name in COMMANDS:
            if name not in bits:
                _bad(regmap, ("device", key), f"{name} is missing")
    return dict(bits)


def _code_table(regmap: RegisterMap, key: str, codes: dict[str, int] | None, needed: bool) -> dict[str, int]:
    """A code (``control_codes``) or a coil address (``control_coils``) per command."""
    where = ("device", key)
    kind = "codes" if key == "control_codes" else "coils"
    if codes is None:
        if needed:
            _bad(regmap, ("device",), f"{key} is missing (needed with control: {kind})")
        return {}
    if not needed:
        _bad(regmap, where, f"only with control: {kind}; leave it out")
    for name, code in codes.items():
        if name not in CONTROL_CODES:
            _bad(regmap, (*where, name), f"unknown name (allowed: {', '.join(CONTROL_CODES)})")
        if not 0 <= code <= 0xFFFF:
            _bad(regmap, (*where, name), f"must be 0..65535 (got {code})")
    if len(set(codes.values())) != len(codes):
        _bad(regmap, where, f"{kind} must be distinct")
    for name in REQUIRED_CODES:
        if name not in codes:
            _bad(regmap, where, f"{name} is missing")
    if ("ENABLE" in codes) != ("DISABLE" in codes):
        _bad(regmap, where, "ENABLE and DISABLE go together")
    return dict(codes)


def _address(f: RegisterField) -> int:
    return f.address


def _bad(regmap: RegisterMap, where: tuple[str, ...], message: str) -> NoReturn:
    raise ConfigError(regmap.source, line_of(regmap.lines, where), format_field(where), message)


class DeviceClockMapper:
    """Maps a device's microsecond clock onto the campaign clock.

    Each reading bounds the offset (campaign − device): the device latched its time between the request
    going out (``sent_ns``) and the reply coming in (``received_ns``). The estimate starts at the first
    midpoint and is then moved only as far as a new bound demands, so it converges to the tightest round
    trip seen and tracks drift. A device clock that runs backwards (a reboot) starts the estimate afresh.
    """

    def __init__(self) -> None:
        self._offset_ns: int | None = None
        self._last_device_ns = -1

    def to_campaign_ns(self, device_us: int, sent_ns: int, received_ns: int) -> int:
        device_ns = device_us * 1000
        low, high = sent_ns - device_ns, received_ns - device_ns
        if self._offset_ns is None or device_ns < self._last_device_ns:
            self._offset_ns = (low + high) // 2
        else:
            self._offset_ns = min(max(self._offset_ns, low), high)
        self._last_device_ns = device_ns
        return device_ns + self._offset_ns


# -- the Modbus driver ---------------------------------------------------------------------------------


class ModbusRateTable:
    """:class:`RateTable` over the fogcal Modbus map (``ModbusLink`` does the retries and reconnects).

    The watchdog is armed with ``watchdog_timeout_s`` and fed every ``heartbeat_period_s`` clock seconds
    (``clock.every``) while the table is enabled; if this process stops feeding it, the table stops
    itself. Command writes are not retried blindly: after an unanswered write the acknowledged sequence
    number is read back, and only if the command did not land is it sent again, with the same sequence
    number (``command_attempts`` sends at most).
    """

    def __init__(
        self,
        link: ModbusLink,
        regmap: RegisterMap,
        clock: Clock,
        *,
        heartbeat_period_s: float,
        watchdog_timeout_s: float,
        poll_period_s: float = 0.1,
        command_attempts: int = 3,
    ) -> None:
        if not 0 < heartbeat_period_s <= watchdog_timeout_s / 2:
            raise ValueError(
                f"heartbeat_period_s must be > 0 and at most half of watchdog_timeout_s "
                f"(got {heartbeat_period_s} and {watchdog_timeout_s})"
            )
        if not 0 < watchdog_timeout_s <= 65.535:
            raise ValueError(f"watchdog_timeout_s must be in (0, 65.535] (got {watchdog_timeout_s})")
        if poll_period_s <= 0 or command_attempts < 1:
            raise ValueError("poll_period_s must be > 0 and command_attempts >= 1")
        self.link = link
        self.map = table_map(regmap)
        self.clock = clock
        self.heartbeat_period_s = heartbeat_period_s
        self.watchdog_timeout_s = watchdog_timeout_s
        self.poll_period_s = poll_period_s
        self.command_attempts = command_attempts
        self.max_rate_dps = 0.0
        self.max_accel_dps2 = 0.0
        self.heartbeat_failures = 0
        self._ack = 0
        self._heartbeat_count = 0
        self._heartbeat: Timer | None = None
        self._clock_mapper = DeviceClockMapper()
        self._connected = False
        # The controller's tick counter: (value, campaign ns it was first read, campaign ns last read).
        self._device_beat: tuple[int, int, int] | None = None
        caps = self.map.capabilities
        self._sequenced = caps.commands == "sequenced"
        self._latched = caps.time == "latched"
        self._has_watchdog = caps.watchdog == "controller"
        self._has_beat = caps.heartbeat == "counter"
        self._coils = caps.control == "coils"
        self._angle_scale = 360.0 / caps.counts_per_rev if caps.counts_per_rev else 1.0
        self._angle_name = "angle_counts" if caps.angle == "counts" else "angle_deg"
        self._unwrap = caps.angle != "total"
        self._last_angle_deg: float | None = None
        # Without a mode register, the mode is what this host last commanded.
        self._mode = "IDLE"

    # -- connection -------------------------------------------------------------------------------

    async def connect(self) -> None:
        try:
            await self.link.connect()
            await self._read_limits()
            _, state = await self._read()
        except ModbusError as exc:
            raise TableError(f"rate table: {exc}") from None
        self._connected = True
        # A table found turning without a mode register was started by someone: stop it on close.
        self._mode = "RATE" if state.moving else "IDLE"
        # A table left enabled by an earlier session (or running on) must not trip its watchdog now.
        if state.enabled or state.moving:
            await self._start_heartbeat()

    async def _read_limits(self) -> None:
        """The device's limits: its limit registers if it has them, else the set points' maxima."""
        regmap = self.map.regmap
        reported = [name for name in ("max_rate_dps", "max_accel_dps2") if name in regmap.fields]
        limits = await self.link.read_fields(regmap, reported) if reported else {}
        for name, setpoint in (("max_rate_dps", "rate_setpoint_dps"), ("max_accel_dps2", "accel_limit_dps2")):
            if name in limits:
                value = float(limits[name])
            else:
                maximum = regmap.fields[setpoint].maximum if setpoint in regmap.fields else None
                value = float(maximum) if maximum is not None else 0.0
            setattr(self, name, value)

    async def close(self) -> None:
        try:
            if self._connected:
                state = await self.read_state()
                if state.moving or state.mode != "IDLE":
                    await self.stop()
                    state = await self.read_state()
                if state.enabled and not state.moving:
                    await self.disable()
        except TableError as exc:
            log.warning("rate table: while closing: %s", exc)
        finally:
            self._stop_heartbeat()
            self._connected = False
            await self.link.close()

    # -- telemetry --------------------------------------------------------------------------------

    async def read_state(self) -> TableState:
        try:
            _, state = await self._read()
        except ModbusError as exc:
            raise TableError(f"rate table: {exc}") from None
        return state

    async def wait_at_rest(self, timeout_s: float) -> TableState:
        deadline_ns = self.clock.now_ns() + round(timeout_s * 1e9)
        while True:
            state = await self.read_state()
            if not state.moving:
                return state
            if self.clock.now_ns() >= deadline_ns:
                raise TableError(
                    f"rate table: not at rest after {timeout_s:g} s (rate {state.rate_dps:.3f} °/s)"
                )
            await self.clock.sleep(self.poll_period_s)

    # -- commands ---------------------------------------------------------------------------------

    async def enable(self) -> None:
        await self._start_heartbeat()
        if self.map.always_enabled:
            return
        try:
            await self._command("ENABLE", {}, lambda s: s.enabled, "enabled")
        except TableError:
            self._stop_heartbeat()
            raise

    async def disable(self) -> None:
        if not self.map.always_enabled:
            await self._command("DISABLE", {}, lambda s: not s.enabled, "disabled")
        self._stop_heartbeat()

    async def set_rate(self, rate_dps: float, accel_dps2: float) -> None:
        params: dict[str, float | str] = {"rate_setpoint_dps": rate_dps, "accel_limit_dps2": accel_dps2}
        if self._sequenced:
            params["mode"] = "RATE"
        await self._command(
            self._start_command("RATE"),
            params,
            lambda s: s.mode == "RATE",
            "in rate mode",
            stop_on_failure=True,
        )

    async def move_to(self, angle_deg: float, max_rate_dps: float, accel_dps2: float) -> None:
        params: dict[str, float | str]
        if self._sequenced:
            params = {
                "position_setpoint_deg": angle_deg,
                "position_max_rate_dps": max_rate_dps,
                "rate_setpoint_dps": 0.0,
                "accel_limit_dps2": accel_dps2,
                "mode": "POSITION",
            }
        else:
            # A dial controller goes the short way to a set point on its dial.
            target = angle_deg % 360.0 if self._unwrap else angle_deg
            speed = "position_max_rate_dps" if "position_max_rate_dps" in self.map.regmap.fields else None
            params = {"position_setpoint_deg": target, speed or "rate_setpoint_dps": max_rate_dps}
            params["accel_limit_dps2"] = accel_dps2
        await self._command(
            self._start_command("POSITION"),
            params,
            lambda s: s.mode == "POSITION",
            "in position mode",
            stop_on_failure=True,
        )

    async def stop(self, accel_dps2: float | None = None) -> None:
        params: dict[str, float | str] = {}
        if accel_dps2 is not None:
            params = (
                {"accel_limit_dps2": accel_dps2, "mode": "IDLE"}
                if self._sequenced
                else {"accel_limit_dps2": accel_dps2}
            )
        await self._command("STOP", params, lambda s: s.mode == "IDLE", "stopping (mode IDLE)")

    async def reset_fault(self) -> None:
        await self._command("RESET_FAULT", {}, lambda s: not s.faulted, "free of faults")

    def _start_command(self, mode: str) -> str:
        if self._sequenced:
            return "START"
        return "RUN" if mode == "RATE" else "MOVE"

    # -- internals --------------------------------------------------------------------------------

    async def _read(self) -> tuple[dict[str, Any], TableState]:
        sent_ns = self.clock.now_ns()
        registers = await self.link.read_registers(
            self.map.snapshot_table, self.map.snapshot_address, self.map.snapshot_count
        )
        received_ns = self.clock.now_ns()
        try:
            snapshot = self.map.decode_snapshot(registers)
        except ValueError as exc:
            raise ModbusError(f"rate table snapshot: {exc}") from None
        if self._sequenced:
            # Every reading refreshes the acknowledged sequence, so a command after another host's (or
            # an earlier session's) still gets a new number.
            self._ack = int(snapshot["ack_sequence"])
        if self._has_beat:
            self._check_controller_beat(int(snapshot["device_heartbeat"]), received_ns)
        uncertainty_ns = 0
        if self._latched:
            t_ns = self._clock_mapper.to_campaign_ns(int(snapshot["device_time_us"]), sent_ns, received_ns)
        else:
            t_ns = (sent_ns + received_ns) // 2
            uncertainty_ns = (received_ns - sent_ns + 1) // 2
        status = self.map.canonical_status(int(snapshot["status"]))
        if "fault_code" in snapshot:
            fault = int(TableFault[str(snapshot["fault_code"])])
        else:
            fault = _fault_from_status(status)
        if self.map.always_enabled and not fault:
            status |= _ENABLED
        if "active_mode" in snapshot:
            mode = str(snapshot["active_mode"])
        else:
            # A fault stops the drive, as a controller with a mode register reports IDLE.
            if fault:
                self._mode = "IDLE"
            mode = self._mode
        state = TableState(
            t_ns=t_ns,
            angle_deg=self._angle(snapshot[self._angle_name]),
            rate_dps=float(snapshot["rate_dps"]),
            status=status,
            fault=fault,
            mode=mode,
            commanded_rate_dps=float(snapshot.get("commanded_rate_dps", 0.0)),
            t_uncertainty_ns=uncertainty_ns,
        )
        return snapshot, state

    def _angle(self, raw: float | int | str) -> float:
        """The total angle: as read, or unwrapped from a dial reading (polls closer than half a turn)."""
        if not self._unwrap:
            return float(raw)
        dial_deg = float(raw) * self._angle_scale % 360.0
        last = self._last_angle_deg
        total = dial_deg if last is None else last + (dial_deg - last + 180.0) % 360.0 - 180.0
        self._last_angle_deg = total
        return total

    def _check_controller_beat(self, beat: int, now_ns: int) -> None:
        """TableControllerFrozen once the controller's heartbeat counter has stood still for longer than
        the watchdog timeout (what the controller itself allows the host). Readings further apart than
        that start afresh: a 16-bit tick counter may have come round to the same value between them."""
        limit_ns = round(self.watchdog_timeout_s * 1e9)
        last = self._device_beat
        if last is None or beat != last[0] or now_ns - last[2] > limit_ns:
            self._device_beat = (beat, now_ns, now_ns)
            return
        self._device_beat = (beat, last[1], now_ns)
        if now_ns - last[1] > limit_ns:
            raise TableControllerFrozen(
                f"rate table: controller frozen: its heartbeat has stood at {beat} for "
                f"{(now_ns - last[1]) / 1e9:.1f} s "
                "while it still answers; it may be turning and will not obey a stop: use the e-stop"
            )

    def _command_registers(
        self, command: str, params: Mapping[str, float | str], sequence: int
    ) -> tuple[int, list[int]]:
        values: dict[str, float | int | str] = dict(params)
        values["command"] = 1 << self.map.command_bits[command]
        values["command_sequence"] = sequence
        fields = sorted((self.map.field(name) for name in values), key=lambda f: f.address)
        registers: list[int] = []
        for before, after in itertools.pairwise(fields):
            if after.address != before.end:
                raise ValueError(
                    f"{command}: fields {before.name} and {after.name} are not adjacent in the map"
                )
        for field in fields:
            try:
                registers += encode_field(field, values[field.name])
            except ValueError as exc:
                raise TableCommandRejected(f"rate table: {command} not sent: {exc}") from None
        return fields[0].address, registers

    async def _command(
        self,
        command: str,
        params: Mapping[str, float | str],
        confirm: Callable[[TableState], bool],
        expected: str,
        *,
        stop_on_failure: bool = False,
    ) -> None:
        try:
            if self._sequenced:
                await self._send_confirmed(command, params, confirm, expected)
            else:
                await self._write_verified(command, params, confirm, expected)
        except TableError:
            if stop_on_failure:
                await self._attempt_stop()
            raise

    async def _send_confirmed(
        self,
        command: str,
        params: Mapping[str, float | str],
        confirm: Callable[[TableState], bool],
        expected: str,
    ) -> None:
        if not self._connected:
            raise TableError(f"rate table: {command} before connect()")
        sequence = (self._ack + 1) & 0xFFFF
        address, registers = self._command_registers(command, params, sequence)
        snapshot: dict[str, Any] | None = None
        try:
            for attempt in range(1, self.command_attempts + 1):
                try:
                    await self.link.write_registers(address, registers, verify=False)
                    break
                except ModbusError as exc:
                    if exc.exception_code is not None:
                        raise TableCommandRejected(self._refusal(command, params, str(exc))) from None
                    # No reply: whether the command landed is only known from the acknowledgement.
                    snapshot, _ = await self._read()
                    if int(snapshot["ack_sequence"]) == sequence:
                        break
                    if attempt == self.command_attempts:
                        raise TableError(
                            f"rate table: {command} (sequence {sequence}) not acknowledged after "
                            f"{attempt} sends: {exc}"
                        ) from None
            snapshot, state = await self._read()
        except ModbusError as exc:
            raise TableError(f"rate table: {command}: {exc}") from None
        ack = int(snapshot["ack_sequence"])
        if ack != sequence:
            raise TableError(
                f"rate table: {command} sent with sequence {sequence} but the table acknowledges {ack}"
            )
        result = str(snapshot["command_result"])
        if result != "ACCEPTED":
            raise TableCommandRejected(
                f"rate table: {command} rejected: {result} (state: {_describe(state)})"
            )
        if not confirm(state):
            raise TableError(
                f"rate table: {command} acknowledged but the table is not {expected} ({_describe(state)})"
            )

    async def _write_verified(
        self,
        command: str,
        params: Mapping[str, float | str],
        confirm: Callable[[TableState], bool],
        expected: str,
    ) -> None:
        """Without sequence numbers: each parameter, then the control code, written and read back (a
        lost reply is settled by the read-back, and writing a value twice does no harm); or the
        parameters, then the command's coil set."""
        if not self._connected:
            raise TableError(f"rate table: {command} before connect()")
        writes: list[tuple[RegisterField, list[int]]] = []
        values = {name: value for name, value in params.items() if name in self.map.regmap.fields}
        coil = self.map.control_codes[command] if self._coils else None
        if coil is None:
            values["control"] = self.map.control_codes[command]
        for name, value in values.items():
            field = self.map.field(name)
            try:
                writes.append((field, encode_field(field, value)))
            except ValueError as exc:
                raise TableCommandRejected(f"rate table: {command} not sent: {exc}") from None
        try:
            for field, registers in writes:
                await self.link.write_registers(field.address, registers)
            if coil is not None:
                await self._set_coil(coil)
            self._mode = {"RUN": "RATE", "MOVE": "POSITION", "STOP": "IDLE"}.get(command, self._mode)
            _, state = await self._read()
        except ModbusError as exc:
            if exc.exception_code is not None:
                raise TableCommandRejected(self._refusal(command, params, str(exc))) from None
            raise TableError(f"rate table: {command}: {exc}") from None
        if not confirm(state):
            raise TableError(
                f"rate table: {command} written but the table is not {expected} ({_describe(state)})"
            )

    async def _set_coil(self, coil: int) -> None:
        """Set a command coil, again after a lost reply: carrying out a command twice does no harm."""
        for attempt in range(1, self.command_attempts + 1):
            try:
                await self.link.write_coil(coil, True)
                return
            except ModbusError as exc:
                if exc.exception_code is not None or attempt == self.command_attempts:
                    raise

    def _refusal(self, command: str, params: Mapping[str, float | str], message: str) -> str:
        limits = f"limits: rate {self.max_rate_dps:g} °/s, acceleration {self.max_accel_dps2:g} °/s²"
        shown = ", ".join(f"{k}={v}" for k, v in params.items())
        return f"rate table: {command} ({shown}) refused: {message} ({limits})"

    async def _attempt_stop(self) -> None:
        send = self._send_confirmed if self._sequenced else self._write_verified
        try:
            await send("STOP", {}, lambda s: s.mode == "IDLE", "stopping (mode IDLE)")
        except TableError as exc:
            log.error("rate table: stop after a failed command also failed: %s", exc)

    async def _start_heartbeat(self) -> None:
        if self._heartbeat is not None or not self._has_watchdog:
            return
        try:
            await self.link.write_field(
                self.map.regmap, "watchdog_timeout_ms", round(self.watchdog_timeout_s * 1000)
            )
        except ModbusError as exc:
            raise TableError(f"rate table: arming the watchdog: {exc}") from None
        await self._feed_heartbeat()
        self._heartbeat = self.clock.every(self.heartbeat_period_s, self._feed_heartbeat, name="heartbeat")

    def _stop_heartbeat(self) -> None:
        if self._heartbeat is not None:
            self._heartbeat.cancel()
            self._heartbeat = None

    async def _feed_heartbeat(self) -> None:
        self._heartbeat_count = (self._heartbeat_count + 1) & 0xFFFF
        try:
            await self.link.write_field(
                self.map.regmap, "host_heartbeat", self._heartbeat_count, verify=False
            )
        except ModbusError as exc:
            # The table's watchdog is the safety net for a link that stays down; keep trying meanwhile.
            self.heartbeat_failures += 1
            log.warning("rate table: heartbeat not delivered: %s", exc)


def _fault_from_status(status: int) -> int:
    """A table without fault codes: its e-stop and fault bits, the fault unknown beyond that."""
    if status & _ESTOP:
        return TableFault.ESTOP
    return TableFault.DRIVE if status & _FAULT else TableFault.NONE


def _describe(state: TableState) -> str:
    flags = "|".join(flag.name or "" for flag in TableStatus if state.status & flag) or "none"
    return (
        f"mode {state.mode}, status {flags}, fault {TableFault(state.fault).name}, "
        f"rate {state.rate_dps:.3f} °/s, angle {state.angle_deg:.3f}°"
    )
