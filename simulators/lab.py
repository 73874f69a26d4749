"""The whole simulated station on one clock: world, chamber, table, IMU and fixture servers.

A dry-run starts a :class:`SimLab` in process on the virtual clock and talks to it with the real drivers
over Modbus TCP on 127.0.0.1 and a real pty; ``fogcal simulate`` runs one in scaled real time as a
separate process. :meth:`SimLab.station` describes the station in the station-file format, so the same
``fogcal run`` code drives it.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

import yaml

from drivers.clock import Clock, VirtualClock
from drivers.imu import ImuSource
from simulators.chamber_server import ChamberServer
from simulators.faults import FaultPlan
from simulators.fixture import SimulatedFixture
from simulators.imu_server import ImuFaults, SerialImuServer
from simulators.table_server import TableServer
from simulators.truth import Truth
from simulators.world import World

# The simulated equipment's limits, as a lab's station file would state them.
CHAMBER_LIMITS = {"min_c": -70.0, "max_c": 180.0, "max_ramp_c_per_min": 5.0}
TABLE_LIMITS = {"max_rate_dps": 500.0, "max_accel_dps2": 200.0}
SERIAL_BAUDRATE = 921600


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
    ) -> None:
        self.truth = truth
        self.seed = seed
        self.clock = clock
        self.world = World(truth, seed, clock.now_ns() if start_ns is None else start_ns)
        if initial_pose is not None:
            self.world.set_pose(self.world.start_ns, initial_pose)
        self.chamber = ChamberServer(self.world, clock, faults=chamber_faults)
        self.table = TableServer(
            self.world,
            clock,
            max_rate_dps=TABLE_LIMITS["max_rate_dps"],
            max_accel_dps2=TABLE_LIMITS["max_accel_dps2"],
            faults=table_faults,
        )
        self.imu = SerialImuServer(self.world, "fogcal_sim", faults=imu_faults)
        self.fixture = SimulatedFixture(self.world, clock)
        self.chamber_port = 0
        self.table_port = 0
        self.fixture_port = 0
        self._realtime: asyncio.Task[None] | None = None

    async def start(self) -> None:
        self.chamber_port = await self.chamber.start_tcp("127.0.0.1", 0)
        self.table_port = await self.table.start_tcp("127.0.0.1", 0)
        self.fixture_port = await self.fixture.start("127.0.0.1", 0)

    def attach_reader(self, clock: VirtualClock, reader: ImuSource) -> None:
        """Dry-run barrier: each clock advance produces the IMU bytes up to the new time, then waits until
        ``reader`` has read and handed on every one of them."""

        async def produce_and_drain(t_ns: int) -> None:
            sent = await self.imu.produce_until(t_ns)
            await reader.wait_for_bytes(sent)

        clock.add_advance_hook(produce_and_drain)

    def start_realtime_imu(self) -> None:
        """Emit IMU frames as the (scaled real-time) clock passes, like a free-running device."""
        self._realtime = asyncio.get_running_loop().create_task(self.imu.run_realtime(self.clock, 1.0))

    async def stop(self) -> None:
        if self._realtime is not None:
            self._realtime.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._realtime
            self._realtime = None
        for stop in (self.fixture.stop, self.table.stop, self.chamber.stop):
            with contextlib.suppress(Exception):
                await stop()
        self.imu.close()

    def station(self, *, name: str = "fogcal simulated station", clock_speed: float = 1.0) -> dict[str, Any]:
        """The station file of this lab (DESIGN §8): real transports pointing at the simulators."""
        s = self.truth.station
        station: dict[str, Any] = {
            "name": name,
            "latitude_deg": s.latitude_deg,
            "height_m": s.height_m,
        }
        if s.gravity_mps2 is not None:
            station["gravity_mps2"] = s.gravity_mps2
        station.update(
            {
                "imu": {
                    "model": self.truth.imu.model,
                    "serial_number": self.truth.imu.serial,
                    "rate_hz": self.truth.imu.rate_hz,
                    "transport": {"kind": "serial", "port": self.imu.slave_path, "baudrate": SERIAL_BAUDRATE},
                    "frame_layout": "fogcal_sim",
                    "cabled": False,
                },
                "chamber": {
                    "model": "simulated Watlow F4T chamber",
                    "serial_number": "SIM-CHAMBER-1",
                    "transport": {
                        "kind": "tcp",
                        "host": "127.0.0.1",
                        "port": self.chamber_port,
                        "unit_id": 1,
                    },
                    "profile": "watlow_f4t",
                    "limits": dict(CHAMBER_LIMITS),
                    "safe_state": {"setpoint_c": 20.0, "mode": "auto"},
                },
                "table": {
                    "model": "simulated single-axis rate table",
                    "serial_number": "SIM-TABLE-1",
                    "transport": {"kind": "tcp", "host": "127.0.0.1", "port": self.table_port, "unit_id": 1},
                    "profile": "fogcal_table_v1",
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
        return station

    def station_yaml(self, **kwargs: Any) -> str:
        return yaml.safe_dump(self.station(**kwargs), sort_keys=False)
