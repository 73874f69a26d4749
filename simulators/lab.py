"""The whole simulated station on one clock: world, chamber, table, IMU and fixture servers.

A dry-run starts a :class:`SimLab` in process on the virtual clock and talks to it with the real drivers
over Modbus TCP on 127.0.0.1 and a real pty; ``fogcal simulate`` runs one in scaled real time as a
separate process. :meth:`SimLab.station` describes the station in the station-file format, so the same
``fogcal run`` code drives it.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from drivers.clock import Clock, RealClock, VirtualClock
from drivers.frames import SIMULATED_LAYOUT
from drivers.imu import ImuSource
from drivers.regmap import builtin_profiles
from drivers.table import DEFAULT_TABLE_PROFILE
from simulators.chamber_server import ChamberServer
from simulators.espec_server import EspecServer
from simulators.faults import FaultPlan
from simulators.fixture import SimulatedFixture
from simulators.imu_server import ImuFaults, SerialImuServer
from simulators.link import LatencyLink, attach_barrier
from simulators.table_server import TableServer
from simulators.truth import Truth
from simulators.world import World

# The simulated equipment's limits, as a lab's station file would state them.
CHAMBER_LIMITS = {"min_c": -70.0, "max_c": 180.0, "max_ramp_c_per_min": 5.0}
TABLE_LIMITS = {"max_rate_dps": 500.0, "max_accel_dps2": 200.0}
SERIAL_BAUDRATE = 921600
CHAMBER_POLL_PERIOD_S = 10.0
# Real-time mode (``fogcal simulate``). Scaled time shrinks real-time margins by the speed: even the
# table watchdog's largest timeout (u16 ms of device time, 65.535 s) is 131 ms of real time at 500×. The
# printed station asks for a timeout of REALTIME_MARGIN_REAL_S real seconds (at most the register's
# maximum, at least the 1 s default) so that a run process's ordinary stalls (an fsync, a fit, a loaded
# machine) do not trip it. The IMU gets no such margin: like a UART nobody reads, it loses what the pty
# (~20 kB, 2.5 s of frames) has no room for, and the run counts lost frames. A transmit buffer sized in
# real time would instead hand the reader frames many lab seconds late, which is worse than losing
# them: the reader fits sample times from arrival times, so they would be skewed without a trace.
REALTIME_MARGIN_REAL_S = 0.5
WATCHDOG_MAX_S = 65.535
# The table controller checks its watchdog, and the IMU writes a burst of frames, every
# REALTIME_TICK_REAL_S of real time whatever the speed (a fixed 10 ms clock tick would be 20 µs of real
# time at 500×: a busy loop). A burst holds at most IMU_MAX_BURST_S of lab time (100 frames, 4 kB at
# 200 Hz): the reader's cost is mostly per block, so tiny bursts at high speed would starve it.
REALTIME_TICK_REAL_S = 0.01
IMU_MAX_BURST_S = 0.5
CONTROLLER_TICK_S = 0.01
# Unit k > 0 of a several-unit lab has its own noise: world seed = seed + k·UNIT_SEED_STRIDE (unit 0 keeps
# the lab's seed, so that a lab of one unit is the one-unit lab).
UNIT_SEED_STRIDE = 7_919
# The simulated chamber controllers, by the station file's chamber.protocol.
CHAMBER_MODELS = {"modbus": "simulated Watlow F4T chamber", "espec_p300": "simulated ESPEC P-300 chamber"}


class SimLab:
    """World plus servers; ``start()`` binds everything to 127.0.0.1 and ephemeral ports."""

    def __init__(
        self,
        truth: Truth,
        seed: int,
        clock: Clock,
        *,
        start_ns: int | None = None,
        initial_pose: str | None = None,
        chamber_faults: FaultPlan | None = None,
        table_faults: FaultPlan | None = None,
        imu_faults: ImuFaults | None = None,
        chamber_protocol: str = "modbus",
        table_profile: str = DEFAULT_TABLE_PROFILE,
        imu_layout: str = SIMULATED_LAYOUT,
        units: Sequence[Truth] | None = None,
    ) -> None:
        """``units``: the truths of several units on the fixture (``truth`` is then the first's lab:
        thermal, table and station); each unit has a world of its own that follows the first world's
        chamber, table and fixture commands, and an IMU server of its own (``imu_faults``: the first
        unit's)."""
        if chamber_protocol not in CHAMBER_MODELS:
            raise ValueError(f"chamber protocol {chamber_protocol!r}; simulated: {', '.join(CHAMBER_MODELS)}")
        self.truth = truth
        self.seed = seed
        self.clock = clock
        start = clock.now_ns() if start_ns is None else start_ns
        unit_truths = list(units) if units is not None else [truth]
        self.worlds = [World(t, seed + k * UNIT_SEED_STRIDE, start) for k, t in enumerate(unit_truths)]
        self.world = self.worlds[0]
        for follower in self.worlds[1:]:
            self.world.add_follower(follower)
        if initial_pose is not None:
            self.world.set_pose(self.world.start_ns, initial_pose)
        self.chamber_protocol = chamber_protocol
        self.chamber: ChamberServer | EspecServer
        if chamber_protocol == "espec_p300":
            self.chamber = EspecServer(
                self.world,
                clock,
                faults=chamber_faults,
                low_c=CHAMBER_LIMITS["min_c"],
                high_c=CHAMBER_LIMITS["max_c"],
            )
        else:
            self.chamber = ChamberServer(self.world, clock, faults=chamber_faults)
        self.table = TableServer(
            self.world,
            clock,
            max_rate_dps=TABLE_LIMITS["max_rate_dps"],
            max_accel_dps2=TABLE_LIMITS["max_accel_dps2"],
            faults=table_faults,
            profile=table_profile,
            tick_s=_realtime_tick_s(clock, CONTROLLER_TICK_S),
        )
        self.table_profile = table_profile
        self.imus = [
            SerialImuServer(world, imu_layout, faults=imu_faults if k == 0 else None)
            for k, world in enumerate(self.worlds)
        ]
        self.imu = self.imus[0]
        # A layout file is named by its absolute path: the station file is read from another directory.
        self.imu_layout = (
            imu_layout if imu_layout in builtin_profiles("imu") else str(Path(imu_layout).resolve())
        )
        self.fixture = SimulatedFixture(self.world, clock)
        self.chamber_port = 0
        self.table_port = 0
        self.fixture_port = 0
        self._realtime: asyncio.Task[None] | None = None
        self._link: LatencyLink | None = None

    async def start(self) -> None:
        self.chamber_port = await self.chamber.start_tcp("127.0.0.1", 0)
        self.table_port = await self.table.start_tcp("127.0.0.1", 0)
        self.fixture_port = await self.fixture.start("127.0.0.1", 0)

    def attach_reader(
        self, clock: VirtualClock, reader: ImuSource, *, lab_timing: bool = False, unit: int = 0
    ) -> None:
        """Connect a dry-run's ``reader`` to simulated IMU ``unit``: through the byte barrier, or with
        ``lab_timing`` late by a seeded latency and jitter (see :mod:`simulators.link`; the first unit's
        only)."""
        if lab_timing:
            if unit != 0:
                raise ValueError("--lab-timing simulates one unit")
            self._link = LatencyLink(clock, self.imu, reader, seed=self.seed)
            self._link.start()
        else:
            attach_barrier(clock, self.imus[unit], reader)

    def start_realtime_imu(self) -> None:
        """Emit IMU frames as the (scaled real-time) clock passes, like a free-running device: the world
        runs on the clock itself (speed 1 relative to it), frames the pty has no room for are lost."""
        if isinstance(self.clock, VirtualClock):
            raise RuntimeError("real-time IMU output needs a RealClock; a dry-run uses attach_reader()")
        tick_s = min(_realtime_tick_s(self.clock, CONTROLLER_TICK_S), IMU_MAX_BURST_S)
        self._realtime = asyncio.get_running_loop().create_task(
            self.imu.run_realtime(self.clock, 1.0, tick_s=tick_s, clock_origin_ns=self.world.start_ns)
        )

    async def stop(self) -> None:
        if self._link is not None:
            self._link.stop()
            self._link = None
        if self._realtime is not None:
            self._realtime.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._realtime
            self._realtime = None
        for stop in (self.fixture.stop, self.table.stop, self.chamber.stop):
            with contextlib.suppress(Exception):
                await stop()
        for imu in self.imus:
            imu.close()

    def station(self, *, name: str = "fogcal simulated station", clock_speed: float = 1.0) -> dict[str, Any]:
        """The station file of this lab (docs/station.md): real transports pointing at the simulators."""
        s = self.truth.station
        station: dict[str, Any] = {
            "name": name,
            "latitude_deg": s.latitude_deg,
            "height_m": s.height_m,
        }
        if s.gravity_mps2 is not None:
            station["gravity_mps2"] = s.gravity_mps2
        units = [
            {
                "model": world.truth.imu.model,
                "serial_number": world.truth.imu.serial,
                "rate_hz": world.truth.imu.rate_hz,
                "transport": {"kind": "serial", "port": imu.slave_path, "baudrate": SERIAL_BAUDRATE},
                "frame_layout": self.imu_layout,
                "cabled": False,
            }
            for world, imu in zip(self.worlds, self.imus, strict=True)
        ]
        if len(units) > 1:
            for unit, world in zip(units, self.worlds, strict=True):
                # The fixture's drawing: where each seat is.
                unit["lever_arm_m"] = list(world.truth.imu.lever_arm_m)
        under_test: dict[str, Any] = {"imu": units[0]} if len(units) == 1 else {"imus": units}
        station.update(
            {
                **under_test,
                "chamber": {
                    "model": CHAMBER_MODELS[self.chamber_protocol],
                    "serial_number": "SIM-CHAMBER-1",
                    **self._chamber_link(),
                    # docs/mcap-format.md asks >= 0.1 Hz; a chamber's air changes over minutes.
                    "poll_period_s": CHAMBER_POLL_PERIOD_S,
                    "limits": dict(CHAMBER_LIMITS),
                    "safe_state": {"setpoint_c": 20.0, "mode": "auto"},
                },
                "table": {
                    "model": "simulated single-axis rate table",
                    "serial_number": "SIM-TABLE-1",
                    "transport": {"kind": "tcp", "host": "127.0.0.1", "port": self.table_port, "unit_id": 1},
                    "profile": self.table_profile,
                    "limits": dict(TABLE_LIMITS),
                },
                "fixture": {"model": "simulated hexahedron fixture", "serial_number": "SIM-FIXTURE-1"},
                "operator": {
                    "kind": "fixture",
                    "name": "simulated fixture",
                    "host": "127.0.0.1",
                    "port": self.fixture_port,
                },
            }
        )
        if clock_speed != 1.0:
            station["clock_speed"] = clock_speed
            station["table"].update(_realtime_watchdog(clock_speed))
        elif isinstance(self.clock, VirtualClock):
            # On the virtual clock the host cannot freeze while the table turns (time stands still with
            # it), so the watchdog only needs to be armed; fewer heartbeats keep the dry-run's clock loop
            # short (the frozen-host case is tested against fogcal simulate, in real time).
            station["table"].update({"watchdog_timeout_s": 10.0, "heartbeat_period_s": 2.0})
        return station

    def _chamber_link(self) -> dict[str, Any]:
        """The station's chamber protocol, transport and profile."""
        if self.chamber_protocol == "espec_p300":
            return {
                "protocol": "espec_p300",
                "transport": {"kind": "tcp", "host": "127.0.0.1", "port": self.chamber_port},
            }
        return {
            "transport": {"kind": "tcp", "host": "127.0.0.1", "port": self.chamber_port, "unit_id": 1},
            "profile": "watlow_f4t",
        }

    def station_yaml(self, **kwargs: Any) -> str:
        return yaml.safe_dump(self.station(**kwargs), sort_keys=False)


def _realtime_tick_s(clock: Clock, tick_s: float) -> float:
    """A controller tick in clock seconds: ``tick_s``, but never shorter than REALTIME_TICK_REAL_S of
    real time on a sped-up real clock."""
    if isinstance(clock, RealClock):
        return max(tick_s, REALTIME_TICK_REAL_S * clock.speed)
    return tick_s


def _realtime_watchdog(clock_speed: float) -> dict[str, float]:
    """Table watchdog settings (clock seconds) of a station running ``clock_speed`` times real time."""
    timeout_s = round(min(WATCHDOG_MAX_S, max(1.0, REALTIME_MARGIN_REAL_S * clock_speed)), 3)
    # The driver's default ratio: five heartbeats per timeout.
    return {"watchdog_timeout_s": timeout_s, "heartbeat_period_s": round(timeout_s / 5, 3)}
