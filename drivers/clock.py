"""The clock every layer waits on.

A lab run uses :class:`RealClock`. A dry-run uses :class:`VirtualClock`, whose time moves only when the
engine waits: the simulated world is a pure function of the commands and their virtual times, so a
22-hour campaign runs in seconds and gives the same numbers every time.

Times are integers, nanoseconds since the Unix epoch on the campaign clock. Periods and waits are in
clock seconds.

The virtual clock is a small discrete-event loop. ``sleep`` advances time in steps no longer than
``max_step_s``; at each step it first runs the *advance hooks* (the simulated world produces everything
up to the new time, and the IMU reader is waited for until it has read every frame up to it) and then the
periodic tasks that fall due (table and chamber polls, the watchdog heartbeat). Only one coroutine may
sleep on a virtual clock at a time; periodic work is registered with :meth:`Clock.every` so that it runs
at exact, reproducible times. A sleep may be woken early through an event a periodic task sets (the
engine waits long and is woken by the poll that sees what it waits for): it returns at that task's time,
after the hooks have caught up to it.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import itertools
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Protocol

NS_PER_S = 1_000_000_000

AdvanceHook = Callable[[int], Awaitable[None]]
PeriodicTask = Callable[[], Awaitable[None]]


class Timer(Protocol):
    """A periodic task registered on a clock; ``cancel`` stops it."""

    def cancel(self) -> object: ...


class Clock(Protocol):
    """Time source and wait primitive shared by the engine, drivers and simulators."""

    def now_ns(self) -> int:
        """Current campaign time, ns since the Unix epoch."""
        ...

    async def sleep(self, seconds: float, *, wake: asyncio.Event | None = None) -> None:
        """Wait ``seconds`` of clock time, or less if ``wake`` is (or gets) set."""
        ...

    async def sleep_until(self, t_ns: int, *, wake: asyncio.Event | None = None) -> None:
        """Wait until the clock reads at least ``t_ns``, or until ``wake`` is set."""
        ...

    def every(self, period_s: float, task: PeriodicTask, *, name: str = "") -> Timer:
        """Run ``task`` every ``period_s`` clock seconds (first run one period from now)."""
        ...


class RealClock:
    """Wall-clock time, optionally offset (a resumed campaign's clock continues after its journal)
    and scaled (``speed`` clock seconds per real second, for a lab run against ``fogcal simulate``)."""

    def __init__(self, offset_ns: int = 0, *, speed: float = 1.0) -> None:
        if speed <= 0:
            raise ValueError("speed must be positive")
        self._origin_ns = time.time_ns()
        self._offset_ns = offset_ns
        self.speed = speed

    def now_ns(self) -> int:
        real_ns = time.time_ns()
        if self.speed == 1.0:
            return real_ns + self._offset_ns
        return self._origin_ns + self._offset_ns + round((real_ns - self._origin_ns) * self.speed)

    async def sleep(self, seconds: float, *, wake: asyncio.Event | None = None) -> None:
        real_s = max(0.0, seconds) / self.speed
        if wake is None:
            await asyncio.sleep(real_s)
            return
        # asyncio.timeout, not wait_for: on Python 3.11 wait_for can swallow a cancellation (Ctrl-C, a
        # stop) that arrives as the wake-up does, and the sleeper would carry on.
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(real_s):
                await wake.wait()

    async def sleep_until(self, t_ns: int, *, wake: asyncio.Event | None = None) -> None:
        await self.sleep((t_ns - self.now_ns()) / NS_PER_S, wake=wake)

    def every(self, period_s: float, task: PeriodicTask, *, name: str = "") -> Timer:
        if period_s <= 0:
            raise ValueError("period_s must be positive")

        timer = _RealTimer()

        async def loop() -> None:
            # Scheduled against absolute times so that a slow task does not make the period drift.
            next_ns = self.now_ns() + round(period_s * NS_PER_S)
            while not timer.cancelled:
                await self.sleep_until(next_ns)
                if timer.cancelled:
                    return
                await task()
                next_ns += round(period_s * NS_PER_S)
                next_ns = max(next_ns, self.now_ns())

        timer.task = asyncio.get_running_loop().create_task(loop(), name=name or "clock.every")
        return timer


class _RealTimer:
    """A periodic task on the real clock. Cancelling the asyncio task alone is not enough: on Python
    3.11 a cancellation that arrives as an awaited reply completes is swallowed by
    ``asyncio.wait_for`` (which pymodbus awaits every request in), and the loop would go on. The flag
    ends the loop at its next step whatever the task saw."""

    def __init__(self) -> None:
        self.cancelled = False
        self.task: asyncio.Task[None] | None = None

    def cancel(self) -> None:
        self.cancelled = True
        if self.task is not None:
            self.task.cancel()


@dataclass(order=True)
class _Periodic:
    due_ns: int
    order: int
    period_ns: int = field(compare=False)
    task: PeriodicTask = field(compare=False)
    name: str = field(compare=False)
    cancelled: bool = field(default=False, compare=False)

    def cancel(self) -> None:
        self.cancelled = True


class VirtualClock:
    """Discrete-event clock for dry-runs: time advances only inside :meth:`sleep`."""

    def __init__(self, start_ns: int, *, max_step_s: float = 1.0) -> None:
        if max_step_s <= 0:
            raise ValueError("max_step_s must be positive")
        self._now_ns = start_ns
        self._hooked_ns = start_ns
        self._max_step_ns = round(max_step_s * NS_PER_S)
        self._hooks: list[AdvanceHook] = []
        self._timers: list[_Periodic] = []
        self._order = itertools.count()
        self._sleeping = False

    def now_ns(self) -> int:
        return self._now_ns

    def add_advance_hook(self, hook: AdvanceHook) -> None:
        """Run ``hook(t_ns)`` before the clock shows ``t_ns``; hooks run in the order added."""
        self._hooks.append(hook)

    def remove_advance_hook(self, hook: AdvanceHook) -> None:
        self._hooks.remove(hook)

    def every(self, period_s: float, task: PeriodicTask, *, name: str = "") -> Timer:
        if period_s <= 0:
            raise ValueError("period_s must be positive")
        period_ns = round(period_s * NS_PER_S)
        timer = _Periodic(self._now_ns + period_ns, next(self._order), period_ns, task, name)
        heapq.heappush(self._timers, timer)
        return timer

    async def sleep(self, seconds: float, *, wake: asyncio.Event | None = None) -> None:
        await self.sleep_until(self._now_ns + max(0, round(seconds * NS_PER_S)), wake=wake)

    async def sleep_until(self, t_ns: int, *, wake: asyncio.Event | None = None) -> None:
        if self._sleeping:
            raise RuntimeError("only one coroutine may sleep on a VirtualClock at a time")
        self._sleeping = True
        try:
            # Let socket and pty traffic already under way settle before time moves.
            await asyncio.sleep(0)
            while self._now_ns < t_ns and not (wake is not None and wake.is_set()):
                boundary_ns = min(t_ns, self._hooked_ns + self._max_step_ns)
                next_ns = boundary_ns
                while self._timers and self._timers[0].cancelled:
                    heapq.heappop(self._timers)
                if self._timers and self._timers[0].due_ns < next_ns:
                    next_ns = max(self._timers[0].due_ns, self._now_ns)
                if next_ns == boundary_ns:
                    # The world catches up (and the IMU reader with it) at the end of the wait and at
                    # least every max_step; periodic tasks in between need only the time.
                    await self._advance_to(next_ns)
                else:
                    self._now_ns = next_ns
                await self._run_due_timers()
            if self._hooked_ns < self._now_ns:
                # Woken between steps: the world still catches up to the time the sleeper sees.
                await self._advance_to(self._now_ns)
        finally:
            self._sleeping = False

    async def _advance_to(self, t_ns: int) -> None:
        for hook in list(self._hooks):
            await hook(t_ns)
        self._now_ns = t_ns
        self._hooked_ns = t_ns

    async def _run_due_timers(self) -> None:
        while self._timers and self._timers[0].due_ns <= self._now_ns:
            timer = heapq.heappop(self._timers)
            if timer.cancelled:
                continue
            await timer.task()
            if not timer.cancelled:
                timer.due_ns += timer.period_ns
                timer.order = next(self._order)
                heapq.heappush(self._timers, timer)
