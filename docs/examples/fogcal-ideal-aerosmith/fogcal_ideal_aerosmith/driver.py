"""An Ideal Aerosmith single-axis table as a fogcal :class:`drivers.table.RateTable`.

The public command set (``dialect.py``) has no status and no rate query: the driver keeps what it
commanded (servo, mode, rate, target), reads the angle with ``PPO?`` and derives the rest:

- the total angle: the dial angle unwrapped (polls closer than half a turn);
- the rate: the angle's change over at least ``rate_base_s`` (a reading whose previous one is older
  than twice that queries the angle twice, ``rate_base_s`` apart), so a reading's rate is a mean
  over the last ``rate_base_s`` or a little more;
- moving: that rate above ``rest_rate_dps``, or a move not yet at its angle; at rate and in
  position: within tolerance of what was commanded;
- time: the host's request/reply midpoint, uncertain by half the round trip.

It cannot see an e-stop, a drive fault or a watchdog: the controller reports none in the public
command set. Every command is idempotent (a rate, a target, a stop, servo on or off), so a command
whose reply was lost is sent again after reconnecting.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Mapping
from typing import Annotated, Any

from pydantic import Field

from drivers.clock import Clock
from drivers.config import StrictModel
from drivers.modbus import ModbusCounters
from drivers.plugins import DriverContext
from drivers.station import TableSection
from drivers.table import TableCommandRejected, TableError, TableState, TableStatus
from fogcal_ideal_aerosmith import dialect

log = logging.getLogger(__name__)

_ENABLED, _MOVING, _AT_RATE, _IN_POSITION = (
    int(TableStatus[name]) for name in ("ENABLED", "MOVING", "AT_RATE", "IN_POSITION")
)


class Transport(StrictModel):
    """TCP to the controller's Ethernet port, or to a serial-to-TCP adaptor on its RS-232 port."""

    host: Annotated[str, Field(min_length=1)]
    port: Annotated[int, Field(ge=1, le=65535)]


class Settings(TableSection):
    """The station's ``table`` section with ``driver: ideal_aerosmith`` (README.md)."""

    transport: Transport
    # The controller's own limits (its manual): a rate or acceleration above them is not sent.
    max_rate_dps: Annotated[float, Field(gt=0)]
    max_accel_dps2: Annotated[float, Field(gt=0)]
    timeout_s: Annotated[float, Field(gt=0)] = 1.0
    rate_base_s: Annotated[float, Field(gt=0, le=1.0)] = 0.1
    rest_rate_dps: Annotated[float, Field(gt=0)] = 0.001
    at_rate_tolerance_dps: Annotated[float, Field(gt=0)] = 0.01
    in_position_tolerance_deg: Annotated[float, Field(gt=0)] = 0.001


def make_table(section: Mapping[str, Any], context: DriverContext) -> AerosmithTable:
    """The ``fogcal.tables`` entry point ``ideal_aerosmith``."""
    settings = context.validate(Settings, section)
    table = AerosmithTable(settings, context.clock)
    context.count_link(table.counters)
    return table


class AerosmithTable:
    """:class:`drivers.table.RateTable` over the ASCII dialect (module docstring)."""

    def __init__(self, settings: Settings, clock: Clock) -> None:
        self.settings = settings
        self.clock = clock
        self.max_rate_dps = settings.max_rate_dps
        self.max_accel_dps2 = settings.max_accel_dps2
        self.counters = ModbusCounters()
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._lock = asyncio.Lock()
        self._connected = False
        self._servo_on = False
        self._mode = "IDLE"
        self._rate_setpoint_dps = 0.0
        self._target_deg = 0.0
        self._angle_deg: float | None = None
        # The reading the rate is measured from: (campaign ns, total angle).
        self._base: tuple[int, float] | None = None
        self._rate_dps = 0.0

    # -- the link ---------------------------------------------------------------------------------

    async def _open(self) -> None:
        transport = self.settings.transport
        try:
            self._reader, self._writer = await asyncio.wait_for(
                asyncio.open_connection(transport.host, transport.port), self.settings.timeout_s
            )
        except (OSError, TimeoutError) as exc:
            raise TableError(f"rate table: cannot reach {transport.host}:{transport.port}: {exc}") from None

    async def _drop(self) -> None:
        writer, self._reader, self._writer = self._writer, None, None
        if writer is not None:
            writer.close()
            try:
                await writer.wait_closed()
            except OSError as exc:
                log.debug("rate table: closing the link: %s", exc)

    async def _exchange(self, command: str) -> str:
        """One command and its reply; after a lost reply, once more on a new connection."""
        async with self._lock:
            try:
                return await self._once(command)
            except TableError as exc:
                log.warning("%s; reconnecting", exc)
            self.counters.retries += 1
            self.counters.reconnects += 1
            return await self._once(command)

    async def _once(self, command: str) -> str:
        if self._writer is None:
            await self._open()
        assert self._reader is not None and self._writer is not None
        self.counters.requests += 1
        try:
            self._writer.write(command.encode(dialect.ENCODING) + dialect.TERMINATOR)
            line = await asyncio.wait_for(self._reader.readuntil(dialect.TERMINATOR), self.settings.timeout_s)
            return line[: -len(dialect.TERMINATOR)].decode(dialect.ENCODING).strip()
        except (OSError, TimeoutError, asyncio.IncompleteReadError, UnicodeDecodeError) as exc:
            self.counters.timeouts += isinstance(exc, TimeoutError)
            await self._drop()
            raise TableError(f"rate table: {command}: no answer ({exc!r})") from None

    async def _act(self, command: str) -> None:
        reply = await self._exchange(command)
        if reply:
            raise TableCommandRejected(f"rate table: {command} refused: {reply}")

    # -- RateTable --------------------------------------------------------------------------------

    async def connect(self) -> None:
        state = await self.read_state()
        self._connected = True
        # Found turning, it was started by someone: treat it as in rate mode, so close() stops it.
        if state.moving:
            self._mode = "RATE"

    async def close(self) -> None:
        try:
            if self._connected:
                state = await self.read_state()
                if state.moving or self._mode != "IDLE":
                    await self.stop()
                    state = await self.read_state()
                if self._servo_on and not state.moving:
                    await self.disable()
        except TableError as exc:
            log.warning("rate table: while closing: %s", exc)
        finally:
            self._connected = False
            await self._drop()

    async def read_state(self) -> TableState:
        t_ns, uncertainty_ns, total_deg = await self._read_angle()
        base = self._base
        if base is None or t_ns - base[0] > 2 * self._rate_base_ns:
            await self.clock.sleep(self.settings.rate_base_s)
            base = (t_ns, total_deg)
            t_ns, uncertainty_ns, total_deg = await self._read_angle()
        if t_ns - base[0] >= self._rate_base_ns:
            self._rate_dps = (total_deg - base[1]) / ((t_ns - base[0]) / 1e9)
            self._base = (t_ns, total_deg)
        return TableState(
            t_ns=t_ns,
            angle_deg=total_deg,
            rate_dps=self._rate_dps,
            status=self._status(total_deg),
            fault=0,
            mode=self._mode,
            commanded_rate_dps=self._rate_setpoint_dps if self._mode == "RATE" else 0.0,
            t_uncertainty_ns=uncertainty_ns,
        )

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
            await self.clock.sleep(self.settings.poll_period_s)

    async def enable(self) -> None:
        await self._act(f"{dialect.SERVO} 1")
        self._servo_on = True

    async def disable(self) -> None:
        if (await self.read_state()).moving:
            raise TableCommandRejected("rate table: servo off refused: the table is moving")
        await self._act(f"{dialect.SERVO} 0")
        self._servo_on = False

    async def set_rate(self, rate_dps: float, accel_dps2: float) -> None:
        self._check_limits(rate_dps, accel_dps2)
        await self._act(f"{dialect.ACCELERATION} {dialect.number(accel_dps2)}")
        await self._act(f"{dialect.JOG} {dialect.number(rate_dps)}")
        self._mode, self._rate_setpoint_dps = "RATE", rate_dps

    async def move_to(self, angle_deg: float, max_rate_dps: float, accel_dps2: float) -> None:
        """Go to ``angle_deg`` on the dial, the short way round, at the controller's own positioning
        speed: the public commands set none (``max_rate_dps`` is only checked against the limit)."""
        self._check_limits(max_rate_dps, accel_dps2)
        await self._act(f"{dialect.ACCELERATION} {dialect.number(accel_dps2)}")
        await self._act(f"{dialect.POSITION}{dialect.number(angle_deg % 360.0)}")
        self._mode, self._target_deg = "POSITION", angle_deg

    async def stop(self, accel_dps2: float | None = None) -> None:
        if accel_dps2 is not None:
            self._check_limits(0.0, accel_dps2)
            await self._act(f"{dialect.ACCELERATION} {dialect.number(accel_dps2)}")
        await self._act(dialect.STOP)
        self._mode, self._rate_setpoint_dps = "IDLE", 0.0

    async def reset_fault(self) -> None:
        """The controller reports no faults in the public command set: there is none to reset."""

    # -- internals --------------------------------------------------------------------------------

    @property
    def _rate_base_ns(self) -> int:
        return round(self.settings.rate_base_s * 1e9)

    async def _read_angle(self) -> tuple[int, int, float]:
        sent_ns = self.clock.now_ns()
        reply = await self._exchange(dialect.POSITION_QUERY)
        received_ns = self.clock.now_ns()
        try:
            dial_deg = float(reply) % 360.0
        except ValueError:
            raise TableError(f"rate table: {dialect.POSITION_QUERY} answered {reply!r}") from None
        last = self._angle_deg
        total = dial_deg if last is None else last + (dial_deg - last + 180.0) % 360.0 - 180.0
        self._angle_deg = total
        return (sent_ns + received_ns) // 2, (received_ns - sent_ns + 1) // 2, total

    def _status(self, total_deg: float) -> int:
        status = _ENABLED if self._servo_on else 0
        off_deg = abs((total_deg - self._target_deg + 180.0) % 360.0 - 180.0)
        arrived = self._mode == "POSITION" and off_deg <= self.settings.in_position_tolerance_deg
        turning = abs(self._rate_dps) > self.settings.rest_rate_dps
        # The rate is measured over the last rate_base_s: a move just commanded has none yet.
        if turning or (self._mode == "POSITION" and not arrived):
            status |= _MOVING
        elif arrived:
            status |= _IN_POSITION
        if self._mode == "RATE" and abs(self._rate_dps - self._rate_setpoint_dps) <= (
            self.settings.at_rate_tolerance_dps
        ):
            status |= _AT_RATE
        return status

    def _check_limits(self, rate_dps: float, accel_dps2: float) -> None:
        if abs(rate_dps) > self.max_rate_dps or not 0 < accel_dps2 <= self.max_accel_dps2:
            raise TableCommandRejected(
                f"rate table: rate {rate_dps:g} °/s at {accel_dps2:g} °/s² not sent: the controller's "
                f"limits are {self.max_rate_dps:g} °/s and {self.max_accel_dps2:g} °/s²"
            )
