import asyncio
import contextlib

import pytest

from drivers.clock import NS_PER_S, RealClock, VirtualClock

START_NS = 1_767_225_600 * NS_PER_S  # 2026-01-01T00:00:00Z


async def test_virtual_clock_moves_only_when_waited_on() -> None:
    clock = VirtualClock(START_NS)
    assert clock.now_ns() == START_NS
    await asyncio.sleep(0.01)
    assert clock.now_ns() == START_NS
    await clock.sleep(2.5)
    assert clock.now_ns() == START_NS + 2_500_000_000


async def test_hooks_run_at_every_max_step_and_at_the_end() -> None:
    clock = VirtualClock(START_NS, max_step_s=1.0)
    seen: list[int] = []

    async def hook(t_ns: int) -> None:
        # The clock must not show the new time until every hook has run.
        assert clock.now_ns() < t_ns
        seen.append(t_ns - START_NS)

    clock.add_advance_hook(hook)
    await clock.sleep(2.5)
    assert seen == [1 * NS_PER_S, 2 * NS_PER_S, 2_500_000_000]


async def test_periodic_tasks_run_at_exact_times_without_extra_hooks() -> None:
    clock = VirtualClock(START_NS, max_step_s=1.0)
    ticks: list[int] = []
    hooks: list[int] = []

    async def tick() -> None:
        ticks.append(clock.now_ns() - START_NS)

    async def hook(t_ns: int) -> None:
        hooks.append(t_ns - START_NS)

    clock.add_advance_hook(hook)
    timer = clock.every(0.25, tick)
    await clock.sleep(1.0)
    assert ticks == [250_000_000, 500_000_000, 750_000_000, 1_000_000_000]
    assert hooks == [1_000_000_000]
    timer.cancel()
    await clock.sleep(1.0)
    assert len(ticks) == 4


async def test_only_one_sleeper_at_a_time() -> None:
    clock = VirtualClock(START_NS)

    async def slow_hook(t_ns: int) -> None:
        await asyncio.sleep(0)

    clock.add_advance_hook(slow_hook)
    first = asyncio.create_task(clock.sleep(5))
    await asyncio.sleep(0)
    with pytest.raises(RuntimeError):
        await clock.sleep(1)
    await first


async def test_same_waits_give_the_same_times() -> None:
    async def run() -> list[int]:
        clock = VirtualClock(START_NS, max_step_s=0.7)
        seen: list[int] = []

        async def hook(t_ns: int) -> None:
            seen.append(t_ns)

        clock.add_advance_hook(hook)
        clock.every(0.3, lambda: asyncio.sleep(0))
        for seconds in (0.1, 1.9, 3.33):
            await clock.sleep(seconds)
        return seen

    assert await run() == await run()


async def test_scaled_real_clock_runs_faster_and_sleeps_shorter() -> None:
    clock = RealClock(speed=100.0)
    t0 = clock.now_ns()
    await clock.sleep(1.0)  # 10 ms of real time
    elapsed_s = (clock.now_ns() - t0) / NS_PER_S
    assert elapsed_s >= 1.0


def test_real_clock_offset_continues_a_later_clock() -> None:
    ahead = RealClock(offset_ns=3600 * NS_PER_S)
    assert ahead.now_ns() - RealClock().now_ns() > 3599 * NS_PER_S


async def test_a_timer_can_wake_a_virtual_sleep_and_the_hooks_catch_up_to_it() -> None:
    clock = VirtualClock(START_NS, max_step_s=10.0)
    wake = asyncio.Event()
    hooks: list[int] = []

    async def hook(t_ns: int) -> None:
        hooks.append(t_ns - START_NS)

    async def poll() -> None:
        if clock.now_ns() - START_NS >= 2_300_000_000:
            wake.set()

    clock.add_advance_hook(hook)
    clock.every(0.1, poll)
    await clock.sleep(60.0, wake=wake)
    # Woken by the poll at 2.3 s, not at the end of the 60 s; the world was brought up to 2.3 s.
    assert clock.now_ns() - START_NS == 2_300_000_000
    assert hooks == [2_300_000_000]
    # An event already set returns at once.
    await clock.sleep(5.0, wake=wake)
    assert clock.now_ns() - START_NS == 2_300_000_000


async def test_a_real_sleep_ends_when_woken() -> None:
    clock = RealClock()
    wake = asyncio.Event()
    asyncio.get_running_loop().call_later(0.05, wake.set)
    started = clock.now_ns()
    await clock.sleep(30.0, wake=wake)
    assert wake.is_set()
    assert clock.now_ns() - started < 10 * NS_PER_S


async def test_a_cancelled_real_timer_stops_even_if_its_task_swallows_the_cancellation() -> None:
    # Python 3.11's asyncio.wait_for (awaited by pymodbus for every reply) can swallow a cancellation
    # that arrives as the reply completes; here the task's first run swallows it outright.
    clock = RealClock(speed=100.0)
    runs: list[int] = []
    started = asyncio.Event()

    async def swallowing_task() -> None:
        runs.append(clock.now_ns())
        started.set()
        if len(runs) == 1:
            with contextlib.suppress(asyncio.CancelledError):
                await asyncio.sleep(0.05)

    timer = clock.every(1.0, swallowing_task)
    await started.wait()
    timer.cancel()
    await asyncio.sleep(0.2)
    assert len(runs) == 1, "the timer ran again after it was cancelled"


async def test_a_real_sleep_cancelled_as_it_is_woken_is_cancelled() -> None:
    # A stop (Ctrl-C) that lands in the same loop turn as the wake-up must still stop the sleeper.
    clock = RealClock()
    wake = asyncio.Event()
    woke: list[bool] = []

    async def sleeper() -> None:
        await clock.sleep(10.0, wake=wake)
        woke.append(True)

    task = asyncio.get_running_loop().create_task(sleeper())
    await asyncio.sleep(0)
    wake.set()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert not woke
