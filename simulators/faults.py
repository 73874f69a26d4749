"""Fault injection for the simulated Modbus devices (chamber and rate table).

A :class:`FaultPlan` says what goes wrong and when, in times of the server's clock (so it works under
the virtual clock of a dry-run and a real clock alike): replies dropped at random (seeded), replies
delayed, exception replies, the link cut for an interval, or the device going silent for good. The test
or dry-run builds the plan and may change it while the server runs.

:class:`ModbusFaultInjector` applies a plan to a server: per request it decides (seeded) what happens,
and it can cut every attached server's connections.
"""

from __future__ import annotations

import asyncio
import random
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from typing import Literal, Protocol

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer

Outcome = Literal["answer", "drop", "exception", "disconnect", "mute"]


class _NowClock(Protocol):
    def now_ns(self) -> int: ...


@dataclass(frozen=True)
class FaultWindow:
    """``start_ns <= t < end_ns``; ``None`` leaves that side open."""

    start_ns: int | None = None
    end_ns: int | None = None

    def contains(self, t_ns: int) -> bool:
        return (self.start_ns is None or t_ns >= self.start_ns) and (
            self.end_ns is None or t_ns < self.end_ns
        )


@dataclass(frozen=True)
class FaultDecision:
    """What to do with one request: answer (maybe after ``delay_s``), drop the reply, reply an exception,
    cut the link, or stay silent."""

    outcome: Outcome = "answer"
    delay_s: float = 0.0
    exception_code: int | None = None


@dataclass
class FaultCounters:
    decided: int = 0
    dropped: int = 0
    delayed: int = 0
    exceptions: int = 0
    disconnects: int = 0
    muted: int = 0


@dataclass
class FaultPlan:
    """Faults a simulated Modbus device injects; the seeded RNG makes random drops reproducible."""

    seed: int = 0
    drops: list[tuple[float, FaultWindow, frozenset[int] | None]] = field(default_factory=list)
    delays: list[tuple[float, FaultWindow]] = field(default_factory=list)
    exceptions: list[tuple[int, float, FaultWindow, frozenset[int] | None]] = field(default_factory=list)
    disconnects: list[FaultWindow] = field(default_factory=list)
    mute_from_ns: int | None = None
    counters: FaultCounters = field(default_factory=FaultCounters)

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)

    def drop_replies(
        self,
        fraction: float,
        *,
        start_ns: int | None = None,
        end_ns: int | None = None,
        functions: Collection[int] | None = None,
    ) -> FaultPlan:
        """Drop this fraction of replies (the request is still carried out: the reply is what is lost),
        optionally only for the given function codes (e.g. ``{6, 16}``: replies to writes)."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"drop fraction must be 0..1 (got {fraction})")
        self.drops.append((fraction, FaultWindow(start_ns, end_ns), _codes(functions)))
        return self

    def delay_replies(
        self, delay_s: float, *, start_ns: int | None = None, end_ns: int | None = None
    ) -> FaultPlan:
        """Answer every request ``delay_s`` real seconds late (slow device or slow serial line)."""
        if delay_s < 0:
            raise ValueError(f"delay_s must be >= 0 (got {delay_s})")
        self.delays.append((delay_s, FaultWindow(start_ns, end_ns)))
        return self

    def exception_replies(
        self,
        code: int,
        *,
        fraction: float = 1.0,
        start_ns: int | None = None,
        end_ns: int | None = None,
        functions: Collection[int] | None = None,
    ) -> FaultPlan:
        """Answer with Modbus exception ``code`` (e.g. 6, device busy) instead of carrying the request out."""
        if not 1 <= code <= 255:
            raise ValueError(f"exception code must be 1..255 (got {code})")
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"exception fraction must be 0..1 (got {fraction})")
        self.exceptions.append((code, fraction, FaultWindow(start_ns, end_ns), _codes(functions)))
        return self

    def disconnect(self, start_ns: int, end_ns: int) -> FaultPlan:
        """Cut the link during ``start_ns <= t < end_ns``: TCP connections are closed, RTU goes silent."""
        if end_ns <= start_ns:
            raise ValueError("disconnect needs end_ns > start_ns")
        self.disconnects.append(FaultWindow(start_ns, end_ns))
        return self

    def mute(self, start_ns: int) -> FaultPlan:
        """Stop answering for good from ``start_ns`` (a hung controller)."""
        self.mute_from_ns = start_ns
        return self

    def clear(self) -> None:
        """Remove every fault (the counters are kept)."""
        self.drops.clear()
        self.delays.clear()
        self.exceptions.clear()
        self.disconnects.clear()
        self.mute_from_ns = None

    def silent_at(self, t_ns: int) -> bool:
        """True while the device sends nothing at all (muted or disconnected)."""
        muted = self.mute_from_ns is not None and t_ns >= self.mute_from_ns
        return muted or any(window.contains(t_ns) for window in self.disconnects)

    def decide(self, t_ns: int, function_code: int | None = None) -> FaultDecision:
        """The fate of one request arriving at ``t_ns`` (``function_code`` for function-specific faults)."""
        self.counters.decided += 1
        if any(window.contains(t_ns) for window in self.disconnects):
            self.counters.disconnects += 1
            return FaultDecision("disconnect")
        if self.mute_from_ns is not None and t_ns >= self.mute_from_ns:
            self.counters.muted += 1
            return FaultDecision("mute")
        delay_s = sum(delay for delay, window in self.delays if window.contains(t_ns))
        if delay_s > 0:
            self.counters.delayed += 1
        for code, fraction, window, functions in self.exceptions:
            if not window.contains(t_ns) or not _applies(functions, function_code):
                continue
            if fraction >= 1.0 or self._rng.random() < fraction:
                self.counters.exceptions += 1
                return FaultDecision("exception", delay_s, code)
        for fraction, window, functions in self.drops:
            if not window.contains(t_ns) or not _applies(functions, function_code):
                continue
            if fraction >= 1.0 or self._rng.random() < fraction:
                self.counters.dropped += 1
                return FaultDecision("drop", delay_s)
        return FaultDecision("answer", delay_s)


def _codes(functions: Collection[int] | None) -> frozenset[int] | None:
    return None if functions is None else frozenset(functions)


def _applies(functions: frozenset[int] | None, function_code: int | None) -> bool:
    return functions is None or function_code in functions


_ANSWER = FaultDecision()


class ModbusFaultInjector:
    """Applies a :class:`FaultPlan` (or none) to the simulated devices' servers: our Modbus TCP server
    (:mod:`simulators.modbus_tcp`) asks :meth:`decide` per request; a pymodbus server built on
    ``SimDevice`` (the chamber's RTU link) calls :meth:`gate` in its action and is constructed with
    ``trace_packet=injector.trace_packet``."""

    def __init__(self, plan: FaultPlan | None, clock: _NowClock) -> None:
        self.plan = plan
        self._clock = clock
        self._suppress_next_reply = False
        self._closers: list[Callable[[], None]] = []
        self._tcp_servers: dict[int, Callable[[], None]] = {}

    def decide(self, function_code: int | None = None) -> FaultDecision:
        """The fate of one request arriving now (call once per request: random faults draw from the
        plan's seeded stream)."""
        if self.plan is None:
            return _ANSWER
        return self.plan.decide(self._clock.now_ns(), function_code)

    def silent_now(self) -> bool:
        """True while the device sends nothing (muted or disconnected): checked again at reply time."""
        return self.plan is not None and self.plan.silent_at(self._clock.now_ns())

    def add_closer(self, close_connections: Callable[[], None]) -> None:
        """Let disconnect windows cut a server's client connections."""
        self._closers.append(close_connections)

    def remove_closer(self, close_connections: Callable[[], None]) -> None:
        if close_connections in self._closers:
            self._closers.remove(close_connections)

    def close_connections(self) -> None:
        for close in list(self._closers):
            close()

    def attach_tcp(self, server: ModbusTcpServer) -> None:
        """Let disconnect windows close a pymodbus server's client connections."""

        def close() -> None:
            for connection in list(server.active_connections.values()):
                connection.close()

        self._tcp_servers[id(server)] = close
        self.add_closer(close)

    def detach(self, server: ModbusTcpServer) -> None:
        close = self._tcp_servers.pop(id(server), None)
        if close is not None:
            self.remove_closer(close)

    async def gate(self, function_code: int | None = None) -> ExcCodes | None:
        """Call first in a pymodbus device ``action``; a returned code must be returned by the action.

        ``None`` means carry the request out (its reply may still be dropped).
        """
        decision = self.decide(function_code)
        if decision.delay_s > 0:
            await asyncio.sleep(decision.delay_s)
        if decision.outcome == "exception":
            assert decision.exception_code is not None
            return ExcCodes(decision.exception_code)
        if decision.outcome == "drop":
            self._suppress_next_reply = True
        elif decision.outcome in ("disconnect", "mute"):
            # Not carried out; the failure code never leaves the device because the reply is suppressed.
            self._suppress_next_reply = True
            if decision.outcome == "disconnect":
                asyncio.get_running_loop().call_soon(self.close_connections)
            return ExcCodes.DEVICE_FAILURE
        return None

    def trace_packet(self, sending: bool, data: bytes) -> bytes:
        """pymodbus ``trace_packet`` hook: an empty result sends nothing."""
        if not sending:
            return data
        suppress = self._suppress_next_reply or self.silent_now()
        # The action and the send run without an await between them, so the flag belongs to this reply.
        self._suppress_next_reply = False
        return b"" if suppress else data
