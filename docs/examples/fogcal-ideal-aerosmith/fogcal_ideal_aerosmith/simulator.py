"""A simulated Ideal Aerosmith controller: the dialect of ``dialect.py`` over TCP on 127.0.0.1.

One axis on the caller's clock (a virtual one in tests): the rate ramps at the ACL acceleration to the
JOG rate, or to rest after STO (a move's too); a position move turns at ``position_rate_dps`` the
short way round to the dial angle. Every reply is computed from the clock's time when the command
arrives, so on a virtual clock the state is exact. It refuses (a non-empty reply, an assumption of
this example) an unknown command, a rate above its limit and motion with the servo off.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from dataclasses import dataclass, field

from drivers.clock import Clock
from fogcal_ideal_aerosmith import dialect


@dataclass
class Axis:
    """The true state of the table, advanced analytically between two times."""

    t_ns: int
    angle_deg: float = 0.0
    rate_dps: float = 0.0
    accel_dps2: float = 10.0
    mode: str = "IDLE"  # IDLE, RATE or POSITION
    target_rate_dps: float = 0.0
    target_deg: float = 0.0

    def advance(self, t_ns: int, position_rate_dps: float) -> None:
        dt_s = (t_ns - self.t_ns) / 1e9
        self.t_ns = t_ns
        if dt_s <= 0:
            return
        if self.mode == "POSITION":
            remaining = self.target_deg - self.angle_deg
            step = position_rate_dps * dt_s
            if abs(remaining) <= step:
                self.angle_deg, self.rate_dps, self.mode = self.target_deg, 0.0, "IDLE"
            else:
                self.rate_dps = math.copysign(position_rate_dps, remaining)
                self.angle_deg += self.rate_dps * dt_s
            return
        target = self.target_rate_dps if self.mode == "RATE" else 0.0
        change = target - self.rate_dps
        ramp_s = abs(change) / self.accel_dps2
        accel = math.copysign(self.accel_dps2, change)
        if dt_s <= ramp_s:
            self.angle_deg += self.rate_dps * dt_s + 0.5 * accel * dt_s**2
            self.rate_dps += accel * dt_s
        else:
            self.angle_deg += self.rate_dps * ramp_s + 0.5 * accel * ramp_s**2 + target * (dt_s - ramp_s)
            self.rate_dps = target


@dataclass
class AerosmithSimulator:
    """The controller; ``start()`` returns its TCP port, ``command_log`` the mnemonics obeyed."""

    clock: Clock
    max_rate_dps: float = 1000.0
    position_rate_dps: float = 30.0
    servo_on: bool = False
    command_log: list[str] = field(default_factory=list)
    # The next this many commands are obeyed, but the connection closes before their reply.
    lost_replies: int = 0

    def __post_init__(self) -> None:
        self.axis = Axis(self.clock.now_ns())
        self._server: asyncio.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self._sessions: set[asyncio.Task[None]] = set()

    def state(self, t_ns: int) -> Axis:
        """The axis at ``t_ns`` (the truth a test compares the driver's readings with)."""
        self.axis.advance(t_ns, self.position_rate_dps)
        return self.axis

    async def start(self) -> int:
        self._server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        port: int = self._server.sockets[0].getsockname()[1]
        return port

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            for writer in list(self._writers):
                writer.close()
            # Each session ends on its closed connection, before the caller's loop may close.
            await asyncio.gather(*self._sessions, return_exceptions=True)
            await self._server.wait_closed()
            self._server = None

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._writers.add(writer)
        session = asyncio.current_task()
        assert session is not None
        self._sessions.add(session)
        try:
            while line := await reader.readuntil(dialect.TERMINATOR):
                reply = self.answer(line[: -len(dialect.TERMINATOR)].decode(dialect.ENCODING).strip())
                if self.lost_replies > 0:
                    self.lost_replies -= 1
                    break
                writer.write(reply.encode(dialect.ENCODING) + dialect.TERMINATOR)
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError, UnicodeDecodeError):
            pass
        finally:
            self._sessions.discard(session)
            self._writers.discard(writer)
            writer.close()
            with contextlib.suppress(ConnectionError):
                await writer.wait_closed()

    def answer(self, command: str) -> str:
        """The reply to one command line: the empty line for an action done, a value for a query."""
        axis = self.state(self.clock.now_ns())
        if command == dialect.POSITION_QUERY:
            return dialect.number(axis.angle_deg % 360.0)
        mnemonic, _, argument = command.partition(" ")
        if command.startswith(dialect.POSITION):
            mnemonic, argument = dialect.POSITION, command[len(dialect.POSITION) :]
        try:
            value = float(argument) if argument else None
        except ValueError:
            return f"ERR bad number {argument!r}"
        refusal = self._refusal(mnemonic, value)
        if refusal:
            return refusal
        self.command_log.append(mnemonic)
        if mnemonic == dialect.SERVO:
            self.servo_on = value == 1
        elif mnemonic == dialect.ACCELERATION:
            assert value is not None
            axis.accel_dps2 = value
        elif mnemonic == dialect.JOG:
            assert value is not None
            axis.mode, axis.target_rate_dps = "RATE", value
        elif mnemonic == dialect.POSITION:
            assert value is not None
            dial_deg = axis.angle_deg % 360.0
            short_way = (value - dial_deg + 180.0) % 360.0 - 180.0
            axis.mode, axis.target_deg = "POSITION", axis.angle_deg + short_way
        else:
            axis.mode = "IDLE"
        return ""

    def _refusal(self, mnemonic: str, value: float | None) -> str:
        needs_value = (dialect.SERVO, dialect.ACCELERATION, dialect.JOG, dialect.POSITION)
        if mnemonic not in (*needs_value, dialect.STOP):
            return f"ERR unknown command {mnemonic!r}"
        if (mnemonic in needs_value) != (value is not None):
            return f"ERR {mnemonic}: a number {'is needed' if value is None else 'is not taken'}"
        if mnemonic == dialect.JOG and value is not None and abs(value) > self.max_rate_dps:
            return f"ERR JOG {value:g}: above the limit {self.max_rate_dps:g}"
        if mnemonic == dialect.ACCELERATION and value is not None and value <= 0:
            return "ERR ACL: must be > 0"
        if mnemonic in (dialect.JOG, dialect.POSITION) and not self.servo_on:
            return f"ERR {mnemonic}: servo off"
        return ""
