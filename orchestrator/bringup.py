"""Bring-up commands: spin the table and drive the chamber by hand, before any campaign (docs/commands.md).

``fogcal table`` and ``fogcal chamber`` use the drivers a campaign uses, built from the station file the
same way (``orchestrator.commands``). Each refuses what the station's limits forbid before it connects,
and leaves the device safe however it ends: a moving table is stopped and read back at rest; the chamber
keeps an asked set point on a normal exit and goes to the station's safe state on an error or Ctrl-C.

Each command prints states as it goes through ``show`` and returns its last line; errors are
``FogcalError``s, so the command line prints them and picks the exit code.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import TypeVar

import numpy as np

from drivers.chamber import ChamberState
from drivers.clock import RealClock
from drivers.errors import DeviceError, Resumable, UsageError
from drivers.imu import ImuBlock, ImuSource
from drivers.modbus import ModbusError
from drivers.station import Station, load_station
from drivers.table import ModbusRateTable, RateTable, TableError, TableFault, TableState, TableStatus
from orchestrator import eventloop
from orchestrator.commands import build_chamber, build_imu, build_table
from orchestrator.engine import AT_RATE_TIMEOUT_S, STOP_TIMEOUT_S, TURN_TIMEOUT_FACTOR
from procedures.measure.schema import Procedure, Soak

Show = Callable[[str], None]
T = TypeVar("T")

# A bring-up turns the table as gently as a campaign does unless asked otherwise.
DEFAULT_ACCEL_DPS2 = float(Procedure.model_fields["accel_dps2"].default)
# --wait holds out as long as a campaign's soak would, and calls the air there as a soak does.
SOAK = Soak()


class Interrupted(Resumable):
    """Ctrl-C or SIGTERM ended a bring-up command; the device was made safe first."""


def describe_table(state: TableState) -> str:
    flags = "|".join(flag.name or "" for flag in TableStatus if state.status & flag) or "none"
    try:
        fault = TableFault(state.fault).name
    except ValueError:
        fault = str(state.fault)
    return (
        f"angle {state.angle_deg:.2f}°, rate {state.rate_dps:.3f} °/s, mode {state.mode}, "
        f"status {flags}, fault {fault}"
    )


def describe_chamber(state: ChamberState) -> str:
    alarm = "none" if state.alarm == 0 else str(state.alarm)
    return f"air {state.air_c:.2f} °C, set point {state.setpoint_c:.2f} °C, mode {state.mode}, alarm {alarm}"


@contextlib.contextmanager
def _signals_cancel(task: asyncio.Task[T], reasons: list[str], show: Show) -> Iterator[None]:
    """SIGINT/SIGTERM cancel ``task`` once; a second one must not cut the safe stop short."""
    loop = asyncio.get_running_loop()

    def on_signal(signum: int) -> None:
        name = signal.Signals(signum).name
        if reasons:
            show(f"{name}: already stopping; making the device safe")
            return
        reasons.append(name)
        task.cancel()

    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, on_signal, signum)
    try:
        yield
    finally:
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(signum)


def _run(
    body: Callable[[], Awaitable[T]], make_safe: Callable[[], Awaitable[bool]], what: str, show: Show
) -> T:
    """Run ``body``; on Ctrl-C, SIGTERM or an error, ``make_safe`` (True once the device is safe) runs
    before the command ends."""

    async def main() -> T:
        task = asyncio.current_task()
        assert task is not None
        reasons: list[str] = []
        with _signals_cancel(task, reasons, show):
            try:
                return await body()
            except asyncio.CancelledError:
                if not reasons:
                    raise
                task.uncancel()
                show(f"{what}: {reasons[0]}: making it safe")
                left = "left safe" if await make_safe() else "NOT left safe: see to it"
                raise Interrupted(f"{what}: interrupted by {reasons[0]}; {left}") from None
            except BaseException:
                await make_safe()
                raise

    return eventloop.run(main())


# -- the table -----------------------------------------------------------------------------------------


def _check_table_motion(station: Station, rate_dps: float, revs: float | None, accel_dps2: float) -> None:
    """What the station's table limits forbid, refused before anything is connected."""
    limits = station.table.limits
    if not math.isfinite(rate_dps) or rate_dps == 0.0:
        raise UsageError(f"table rate {rate_dps:g}: must be a non-zero number (to stop: fogcal table stop)")
    if abs(rate_dps) > limits.max_rate_dps:
        raise UsageError(
            f"table rate {rate_dps:g} °/s: above the station's table.limits.max_rate_dps "
            f"({limits.max_rate_dps:g} °/s)"
        )
    if not 0.0 < accel_dps2 <= limits.max_accel_dps2:
        raise UsageError(
            f"--accel {accel_dps2:g} °/s²: must be > 0 and at most the station's "
            f"table.limits.max_accel_dps2 ({limits.max_accel_dps2:g} °/s²)"
        )
    if revs is not None and not (math.isfinite(revs) and revs > 0):
        raise UsageError(f"--revs {revs:g}: must be a positive number of revolutions")
    bound = limits.max_total_angle_deg
    if bound is not None:
        if revs is None:
            raise UsageError(
                f"the station bounds the table's angle (table.limits.max_total_angle_deg {bound:g}°, "
                "a cabled IMU): give --revs"
            )
        # Up to speed and back down again turns rate²/accel on top of the revolutions.
        total_deg = revs * 360.0 + rate_dps**2 / accel_dps2
        if total_deg > bound:
            raise UsageError(
                f"--revs {revs:g} at {abs(rate_dps):g} °/s turns about {total_deg:.0f}° with the ramps: "
                f"above the station's table.limits.max_total_angle_deg ({bound:g}°)"
            )


def _table_session(station: Station) -> tuple[RateTable, RealClock]:
    clock = RealClock(speed=station.clock_speed)
    table, _ = build_table(station, clock)
    return table, clock


def _table_driver(table: RateTable, station: Station) -> str:
    """A Modbus table by its profile, any other by its driver."""
    if isinstance(table, ModbusRateTable):
        return f"profile {table.map.regmap.name}"
    return f"driver {station.table.driver}"


async def _stop_at_rest(table: RateTable, accel_dps2: float | None) -> TableState:
    await table.stop(accel_dps2)
    return await table.wait_at_rest(STOP_TIMEOUT_S)


async def _safe_table(table: RateTable, accel_dps2: float | None, show: Show) -> bool:
    """Stop and read back at rest; if the controlled stop fails, the driver's close tries once more."""
    try:
        state = await asyncio.wait_for(_stop_at_rest(table, accel_dps2), STOP_TIMEOUT_S + 10.0)
        show(f"table: at rest: {describe_table(state)}")
        return True
    except (TableError, TimeoutError) as exc:
        show(f"table: stop failed ({exc}); see to the table")
        return False
    finally:
        await table.close()


async def _close_table(table: RateTable) -> bool:
    """The driver's close: a table found moving is stopped (best effort)."""
    await table.close()
    return True


def table_status(station_path: Path, show: Show) -> str:
    """Identity (the station's and the device's limits) and one reading of the table."""
    station = load_station(station_path)
    table, _ = _table_session(station)
    tb = station.table

    async def body() -> str:
        try:
            await table.connect()
            show(
                f"table: {tb.model} (serial {tb.serial_number}), {_table_driver(table, station)}, "
                f"device limits: rate {table.max_rate_dps:g} °/s, acceleration {table.max_accel_dps2:g} °/s²"
            )
            state = await table.read_state()
        finally:
            await table.close()
        return f"table: {describe_table(state)}"

    return _run(body, lambda: _close_table(table), "table", show)


def table_stop(station_path: Path, show: Show) -> str:
    station = load_station(station_path)
    table, _ = _table_session(station)

    async def body() -> str:
        try:
            await table.connect()
            state = await _stop_at_rest(table, None)
        finally:
            await table.close()
        return f"table: stopped: {describe_table(state)}"

    return _run(body, lambda: _close_table(table), "table", show)


def table_rate(
    station_path: Path, rate_dps: float, *, revs: float | None, accel_dps2: float | None, show: Show
) -> str:
    """Turn at ``rate_dps``: ``revs`` revolutions counted from the angle once at rate, then stop and
    return once the table reads at rest; without ``revs``, until Ctrl-C or SIGTERM (exit 3)."""
    station = load_station(station_path)
    accel = (
        accel_dps2 if accel_dps2 is not None else min(DEFAULT_ACCEL_DPS2, station.table.limits.max_accel_dps2)
    )
    _check_table_motion(station, rate_dps, revs, accel)
    table, clock = _table_session(station)
    poll_s = station.table.poll_period_s
    connected = False

    async def make_safe() -> bool:
        return not connected or await _safe_table(table, accel, show)

    async def read_until(done: Callable[[TableState], bool], timeout_s: float, failure: str) -> TableState:
        deadline_ns = clock.now_ns() + timeout_s * 1e9
        while True:
            state = await table.read_state()
            if state.faulted:
                raise TableError(f"table: faulted: {describe_table(state)}")
            if done(state):
                return state
            if clock.now_ns() >= deadline_ns:
                raise TableError(f"table: {failure}: {describe_table(state)}")
            await clock.sleep(poll_s)

    async def body() -> str:
        nonlocal connected
        await table.connect()
        connected = True
        state = await table.read_state()
        if not state.enabled:
            await table.enable()
        show(f"table: ramping to {rate_dps:g} °/s at {accel:g} °/s²")
        await table.set_rate(rate_dps, accel)
        at_rate_s = abs(rate_dps) / accel + AT_RATE_TIMEOUT_S
        state = await read_until(
            lambda s: s.at_rate and math.copysign(1.0, s.rate_dps) == math.copysign(1.0, rate_dps),
            at_rate_s,
            f"not at {rate_dps:g} °/s within {at_rate_s:g} s",
        )
        show(f"table: turning at rate: {describe_table(state)}")
        start_deg = state.angle_deg
        target_deg = math.inf if revs is None else revs * 360.0
        turn_s = math.inf if revs is None else TURN_TIMEOUT_FACTOR * target_deg / abs(rate_dps)
        shown_revs = 0

        def turned_deg(s: TableState) -> float:
            return abs(s.angle_deg - start_deg)

        def progress(s: TableState) -> bool:
            nonlocal shown_revs
            whole = int(turned_deg(s) // 360.0)
            if whole > shown_revs and turned_deg(s) < target_deg:
                shown_revs = whole
                show(f"table: turned {turned_deg(s):.1f}°: {describe_table(s)}")
            return turned_deg(s) >= target_deg

        state = await read_until(
            progress, turn_s, f"did not turn {target_deg:.0f}° at {rate_dps:g} °/s within {turn_s:.0f} s"
        )
        turned = turned_deg(state)
        show(f"table: turned {turned:.1f}° at rate; stopping")
        state = await _stop_at_rest(table, accel)
        await table.close()
        return f"table: at rest after {turned:.1f}° at {rate_dps:g} °/s: {describe_table(state)}"

    return _run(body, make_safe, "table", show)


# -- the chamber ---------------------------------------------------------------------------------------


def chamber_status(station_path: Path, show: Show) -> str:
    station = load_station(station_path)
    ch = station.chamber
    chamber, _ = build_chamber(station, RealClock(speed=station.clock_speed))

    async def body() -> str:
        try:
            await chamber.connect()
            show(f"chamber: {ch.model} (serial {ch.serial_number}), driver {ch.driver}")
            state = await chamber.read_state()
        finally:
            await chamber.close()
        return f"chamber: {describe_chamber(state)}"

    async def close() -> bool:
        await chamber.close()
        return True

    return _run(body, close, "chamber", show)


def chamber_set(station_path: Path, setpoint_c: float, *, wait: bool, show: Show) -> str:
    """Write the set point and switch control on, and leave it so; with ``wait``, until the air is within
    the soak tolerance. On an error or Ctrl-C the chamber goes to the station's safe state."""
    station = load_station(station_path)
    ch = station.chamber
    if not (math.isfinite(setpoint_c) and ch.limits.min_c <= setpoint_c <= ch.limits.max_c):
        raise UsageError(
            f"chamber set point {setpoint_c:g} °C: outside the station's chamber.limits "
            f"({ch.limits.min_c:g}..{ch.limits.max_c:g} °C)"
        )
    clock = RealClock(speed=station.clock_speed)
    chamber, _ = build_chamber(station, clock)
    tolerance_c = SOAK.air_tolerance_c
    timeout_s = SOAK.timeout_h * 3600.0
    connected = False

    async def make_safe() -> bool:
        if not connected:
            return True
        safe = ch.safe_state
        try:
            if safe.setpoint_c is not None:
                await asyncio.wait_for(chamber.set_setpoint(safe.setpoint_c), 10.0)
            await asyncio.wait_for(chamber.set_mode(safe.mode), 10.0)
            where = "off" if safe.mode == "off" else f"{safe.setpoint_c:g} °C, {safe.mode}"
            show(f"chamber: left in the station's safe state ({where})")
            return True
        except (ModbusError, ValueError, TimeoutError) as exc:
            show(f"chamber: could not reach the safe state ({exc}); see to the chamber")
            return False
        finally:
            await chamber.close()

    async def body() -> str:
        nonlocal connected
        await chamber.connect()
        connected = True
        try:
            await chamber.set_setpoint(setpoint_c)
            await chamber.set_mode("auto")
        except ValueError as exc:
            raise DeviceError(f"chamber: {exc}") from None
        state = await chamber.read_state()
        show(f"chamber: set point written, control on: {describe_chamber(state)}")
        if wait:
            deadline_ns = clock.now_ns() + round(timeout_s * 1e9)
            shown_ns = clock.now_ns()
            while abs(state.air_c - setpoint_c) > tolerance_c:
                if state.alarm:
                    raise DeviceError(f"chamber: alarm while waiting: {describe_chamber(state)}")
                if clock.now_ns() >= deadline_ns:
                    raise DeviceError(
                        f"chamber: air not within {tolerance_c:g} °C of {setpoint_c:g} °C after "
                        f"{SOAK.timeout_h:g} h: {describe_chamber(state)}"
                    )
                # A line a minute of chamber time: the air changes over minutes.
                if clock.now_ns() - shown_ns >= 60 * 10**9:
                    shown_ns = clock.now_ns()
                    show(f"chamber: waiting: {describe_chamber(state)}")
                await clock.sleep(ch.poll_period_s)
                state = await chamber.read_state()
        await chamber.close()
        within = f"within {tolerance_c:g} °C: " if wait else ""
        return f"chamber: {within}{describe_chamber(state)}"

    return _run(body, make_safe, "chamber", show)


# -- the IMU -------------------------------------------------------------------------------------------

# One line of rates and counters per real second (more of the station's clock against fogcal simulate).
IMU_REPORT_PERIOD_S = 1.0
# How long a probe listens for the IMU's first frames.
IMU_PROBE_S = 5.0


class _ImuTally:
    """The samples since the last line: their count and sums, for the means a line shows."""

    def __init__(self) -> None:
        self.frames = 0
        self.gyro_sum_dps = np.zeros(3)
        self.accel_sum_g = np.zeros(3)
        self.temperature_sum_c = 0.0

    def add(self, block: ImuBlock) -> None:
        self.frames += len(block)
        self.gyro_sum_dps += block.gyro_dps.sum(axis=0)
        self.accel_sum_g += block.accel_g.sum(axis=0)
        self.temperature_sum_c += float(block.temperature_c.sum())

    def line(self, imu: ImuSource, period_s: float) -> str:
        counters = imu.counters
        seen = (
            f"rejected {counters.rejected}, lost {counters.lost}, resyncs {counters.resyncs}, "
            f"invalid {counters.invalid} (status bits; counted in rejected)"
        )
        if self.frames == 0:
            return f"imu: no frames in {period_s:.3g} s ({counters.bytes} bytes read); {seen}"
        n = self.frames
        gyro = ", ".join(f"{v:+.4f}" for v in self.gyro_sum_dps / n)
        accel = ", ".join(f"{v:+.5f}" for v in self.accel_sum_g / n)
        return (
            f"imu: {n / period_s:.1f} frames/s, gyro [{gyro}] °/s, accel [{accel}] g, "
            f"temperature {self.temperature_sum_c / n:.2f} °C; {seen}"
        )


async def _start_imu(imu: ImuSource) -> None:
    try:
        await imu.start()
    except OSError as exc:
        raise DeviceError(f"imu: cannot open the stream: {exc}") from None


def imu_stream(station_path: Path, seconds: float | None, show: Show) -> str:
    """Decoded means, frames/s and the stream's counters once a (real) second, for ``seconds`` of the
    station's clock or until Ctrl-C."""
    if seconds is not None and not (math.isfinite(seconds) and seconds > 0):
        raise UsageError(f"--seconds {seconds:g}: must be a positive number of seconds")
    station = load_station(station_path)
    clock = RealClock(speed=station.clock_speed)
    imu = build_imu(station, clock)
    tally = _ImuTally()
    imu.add_listener(lambda block: tally.add(block))
    started = False

    async def body() -> str:
        nonlocal tally, started
        await _start_imu(imu)
        started = True
        start_ns = clock.now_ns()
        end_ns = math.inf if seconds is None else start_ns + seconds * 1e9
        frames = 0
        report_s = IMU_REPORT_PERIOD_S * station.clock_speed
        while clock.now_ns() < end_ns:
            period_s = min(report_s, (end_ns - clock.now_ns()) / 1e9)
            await clock.sleep(period_s)
            show(tally.line(imu, period_s))
            frames += tally.frames
            tally = _ImuTally()
        await imu.stop()
        elapsed_s = (clock.now_ns() - start_ns) / 1e9
        c = imu.counters
        return (
            f"imu: {frames} frames in {elapsed_s:.1f} s ({frames / elapsed_s:.1f} frames/s; the station says "
            f"{station.imu.rate_hz:g}), rejected {c.rejected}, lost {c.lost}, resyncs {c.resyncs}, "
            f"invalid {c.invalid}"
        )

    async def make_safe() -> bool:
        if started:
            await imu.stop()
        return True

    return _run(body, make_safe, "imu", show)


# -- the probe -----------------------------------------------------------------------------------------


def probe_station(station_path: Path, show: Show) -> str:
    """Connect to each device, read its identity and state, close again; command nothing.

    Every device is tried even after one fails; a failure is a DeviceError naming each one."""
    station = load_station(station_path)
    clock = RealClock(speed=station.clock_speed)
    chamber, _ = build_chamber(station, clock)
    table, _ = build_table(station, clock)
    imu = build_imu(station, clock)
    tally = _ImuTally()
    imu.add_listener(tally.add)
    ch, tb, im = station.chamber, station.table, station.imu

    async def probe_chamber() -> None:
        try:
            await chamber.connect()
            state = await chamber.read_state()
        finally:
            await chamber.close()
        show(f"chamber: {ch.model} (serial {ch.serial_number}), {ch.driver}: {describe_chamber(state)}")

    async def probe_table() -> None:
        try:
            await table.connect()
            state = await table.read_state()
        finally:
            await table.close()
        show(
            f"table: {tb.model} (serial {tb.serial_number}), {_table_driver(table, station)}: "
            f"{describe_table(state)}"
        )

    async def probe_imu() -> None:
        await _start_imu(imu)
        try:
            deadline_ns = clock.now_ns() + round(IMU_PROBE_S * 1e9)
            while tally.frames == 0 and clock.now_ns() < deadline_ns:
                await clock.sleep(IMU_REPORT_PERIOD_S / 10)
        finally:
            await imu.stop()
        if tally.frames == 0:
            raise DeviceError(f"no frames in {IMU_PROBE_S:g} s ({imu.counters.bytes} bytes read)")
        show(f"imu: {im.model} (serial {im.serial_number}), layout {im.frame_layout}: frames arrive")

    async def body() -> str:
        failed: list[str] = []
        for name, probe in (("chamber", probe_chamber), ("table", probe_table), ("imu", probe_imu)):
            try:
                await probe()
            except (DeviceError, ValueError) as exc:
                show(f"{name}: FAILED: {' '.join(str(exc).split())}")
                failed.append(name)
        if failed:
            raise DeviceError(f"probe: no answer from {', '.join(failed)} (the lines above say why)")
        return "probe: the chamber, the table and the IMU answer"

    async def make_safe() -> bool:
        await table.close()
        return True

    return _run(body, make_safe, "probe", show)
