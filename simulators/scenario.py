"""Test data straight from the simulated world: a point's or a campaign's segments, no Modbus in between.

The scenario drives :class:`simulators.world.World` the way the engine would (soak, pose changes at rest,
ABBA rate segments with settling, static holds at four azimuths) and cuts the exact float64 world samples
into :class:`procedures.estimate.segment.Segment` objects, the table polled at ``poll_hz``. Used by the
fitter's tests, the calibration tests and the benchmarks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from procedures.estimate.segment import (
    ImuArrays,
    Segment,
    SegmentRecord,
    StationInfo,
    TableArrays,
    TraceArrays,
)
from procedures.measure.schema import Procedure
from simulators.world import World

_NS = 1_000_000_000
_ABBA = (1.0, -1.0, -1.0, 1.0)


@dataclass(frozen=True)
class ScenarioPlan:
    """What each point measures and how long each step lasts (defaults: docs/procedure.md)."""

    setpoints_c: tuple[float, ...] = (-10.0, 5.0, 20.0, 30.0, 40.0)
    rate_poses: tuple[str, ...] = ("+X", "+Y", "+Z")
    static_poses: tuple[str, ...] = ("+X", "+Y", "+Z", "-Z")
    rates_dps: tuple[float, ...] = (10.0, 50.0, 100.0)
    revolutions: int = 2
    settle_revolutions: float = 1.0
    settle_min_s: float = 5.0
    static_hold_s: float = 60.0
    azimuths_deg: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
    accel_dps2: float = 20.0
    position_rate_dps: float = 20.0
    soak_s: float = 3.0 * 3600.0
    restabilise_s: float = 900.0
    poll_hz: float = 10.0
    # Recorded past the last needed revolution, as a recorder stops a little after the table's report.
    record_margin_s: float = 0.5
    # The one-second traces the engine records: each re-stabilisation after a flip (a ``settle`` segment)
    # and the last ``soak_trace_s`` of the soak (a ``soak`` segment). Off by default: they cost samples.
    traces: bool = False
    soak_trace_s: float = 1800.0

    def poses(self, point_index: int) -> list[str]:
        """The point's poses; every other point in reverse, so the fixture carries over between points."""
        ordered = list(dict.fromkeys([*self.rate_poses, *self.static_poses]))
        return ordered[::-1] if point_index % 2 else ordered


def plan_for(procedure: Procedure) -> ScenarioPlan:
    """The scenario of a procedure's segment plan: its points, poses, rates, settling and holds (always
    ABBA; soak and re-stabilisation take the plan's default lab time)."""
    statics = [*procedure.rate_poses, *procedure.position_poses] if procedure.static_in_rate_poses else []
    return ScenarioPlan(
        setpoints_c=tuple(procedure.temperatures_c),
        rate_poses=tuple(procedure.rate_poses),
        static_poses=tuple(statics or procedure.position_poses),
        rates_dps=tuple(procedure.rates_dps),
        revolutions=procedure.revolutions,
        settle_revolutions=procedure.settle.revolutions,
        settle_min_s=procedure.settle.min_s,
        static_hold_s=procedure.static_hold.duration_s,
        azimuths_deg=tuple(procedure.static_hold.azimuths_deg),
        accel_dps2=procedure.accel_dps2,
    )


@dataclass
class PointData:
    """One point's segments as the engine would hand them to the fitter."""

    index: int
    setpoint_c: float
    segments: list[Segment] = field(default_factory=list)
    start_ns: int = 0
    end_ns: int = 0


def station_info(world: World) -> StationInfo:
    """The station the world simulates, as the fitter needs it."""
    return StationInfo(world.latitude_deg, world.truth.station.height_m, world.gravity_mps2)


class Scenario:
    """Drives one world forward in time; each call continues where the previous one stopped."""

    def __init__(self, world: World, plan: ScenarioPlan = ScenarioPlan()) -> None:
        self.world = world
        self.plan = plan
        self.now_ns = world.start_ns
        self._poll_ns = round(_NS / plan.poll_hz)
        self._pose = world.pose_at(world.start_ns)
        world.table_enable(self.now_ns, True)
        world.set_chamber_mode(self.now_ns, "auto")

    def run_campaign(self) -> list[PointData]:
        return [self.run_point(i, sp) for i, sp in enumerate(self.plan.setpoints_c)]

    def run_point(self, index: int, setpoint_c: float) -> PointData:
        """Soak at ``setpoint_c``, then measure every pose of the plan."""
        world, plan = self.world, self.plan
        world.set_chamber_setpoint(self.now_ns, setpoint_c)
        soak_start_ns = self.now_ns
        self.now_ns += round(plan.soak_s * _NS)
        point = PointData(index, setpoint_c, start_ns=self.now_ns)
        if plan.traces:
            tail_ns = max(soak_start_ns, self.now_ns - round(plan.soak_trace_s * _NS))
            point.segments.append(self._trace_segment(index, setpoint_c, "soak", self._pose, tail_ns))
        for pose in plan.poses(index):
            if pose != self._pose:
                flip_ns = self.now_ns
                world.set_pose(self.now_ns, pose)
                self._pose = pose
                self.now_ns += round(plan.restabilise_s * _NS)
                if plan.traces:
                    point.segments.append(self._trace_segment(index, setpoint_c, "settle", pose, flip_ns))
            if pose in plan.rate_poses:
                for rate in plan.rates_dps:
                    for k, sign in enumerate(_ABBA):
                        point.segments.append(self._rate_segment(index, setpoint_c, pose, sign * rate, k))
                self._stop()
            if pose in plan.static_poses:
                for azimuth in plan.azimuths_deg:
                    point.segments.append(self._static_segment(index, setpoint_c, pose, azimuth))
        point.end_ns = self.now_ns
        return point

    def _poll_until(self, start_ns: int, done: str) -> tuple[list[int], list[float], list[float], int]:
        """Poll from ``start_ns`` until the table reports ``done`` (at_rate, in_position or at rest)."""
        times, angles, rates = [], [], []
        t = start_ns
        while True:
            state = self.world.table_state(t)
            times.append(t)
            angles.append(state.angle_deg)
            rates.append(state.rate_dps)
            reached = {"at_rate": state.at_rate, "in_position": state.in_position, "rest": not state.moving}
            if reached[done]:
                return times, angles, rates, t
            t += self._poll_ns
            if t - start_ns > 3600 * _NS:
                raise RuntimeError(f"table never reported {done} within an hour")

    def _poll_span(self, start_ns: int, end_ns: int) -> tuple[list[int], list[float], list[float]]:
        times, angles, rates = [], [], []
        for t in range(start_ns, end_ns + 1, self._poll_ns):
            state = self.world.table_state(t)
            times.append(t)
            angles.append(state.angle_deg)
            rates.append(state.rate_dps)
        return times, angles, rates

    def _segment(
        self,
        record: SegmentRecord,
        table: tuple[list[int], list[float], list[float]],
    ) -> Segment:
        world = self.world
        n0 = world.sample_count_until(record.start_ns - 1)
        n1 = world.sample_count_until(record.end_ns)
        samples = world.imu_samples(n0, n1)
        record = replace(record, frames=n1 - n0)
        imu = ImuArrays(
            samples.t_ns,
            np.arange(n0, n1, dtype=np.int64),
            samples.gyro_dps,
            samples.accel_g,
            samples.temperature_c,
        )
        times, angles, rates = table
        table_arrays = TableArrays(
            np.array(times, dtype=np.int64), np.array(angles, dtype=np.float64), np.array(rates)
        )
        self.now_ns = record.end_ns
        return Segment(record, imu, table_arrays)

    def _trace_segment(self, index: int, setpoint_c: float, kind: str, pose: str, start_ns: int) -> Segment:
        """One-second means of the world's samples from ``start_ns`` to now, as the engine bins them."""
        world = self.world
        n0 = world.sample_count_until(start_ns - 1)
        n1 = world.sample_count_until(self.now_ns)
        samples = world.imu_samples(n0, n1)
        seconds = samples.t_ns // _NS
        firsts = np.flatnonzero(np.r_[True, np.diff(seconds) > 0])
        counts = np.diff(np.r_[firsts, seconds.size])
        trace = TraceArrays(
            seconds[firsts] * _NS,
            np.add.reduceat(samples.gyro_dps, firsts, axis=0) / counts[:, None],
            np.add.reduceat(samples.accel_g, firsts, axis=0) / counts[:, None],
            np.add.reduceat(samples.temperature_c, firsts) / counts,
            counts.astype(np.int64),
        ).window(start_ns, self.now_ns)
        record = SegmentRecord(
            segment_id=f"p{index}/{pose}/{kind}" if kind == "settle" else f"p{index}/soak",
            point=index,
            setpoint_c=setpoint_c,
            pose=pose,
            kind=kind,
            commanded_rate_dps=0.0,
            azimuth_deg=None,
            start_ns=start_ns,
            end_ns=self.now_ns,
        )
        return Segment(record, ImuArrays(), TableArrays(), trace)

    def _rate_segment(self, index: int, setpoint_c: float, pose: str, rate_dps: float, k: int) -> Segment:
        plan = self.plan
        start = self.now_ns
        self.world.table_rate(start, rate_dps, plan.accel_dps2)
        times, angles, rates, at_rate_ns = self._poll_until(start, "at_rate")
        settle_s = max(plan.settle_revolutions * 360.0 / abs(rate_dps), plan.settle_min_s)
        record_s = settle_s + plan.revolutions * 360.0 / abs(rate_dps) + plan.record_margin_s
        end = at_rate_ns + round(record_s * _NS)
        more = self._poll_span(at_rate_ns + self._poll_ns, end)
        record = SegmentRecord(
            segment_id=f"p{index}/{pose}/rate{rate_dps:+g}/{k}",
            point=index,
            setpoint_c=setpoint_c,
            pose=pose,
            kind="rate",
            commanded_rate_dps=rate_dps,
            azimuth_deg=None,
            start_ns=start,
            end_ns=end,
        )
        return self._segment(record, (times + more[0], angles + more[1], rates + more[2]))

    def _stop(self) -> None:
        self.world.table_stop(self.now_ns, self.plan.accel_dps2)
        _, _, _, rest_ns = self._poll_until(self.now_ns, "rest")
        self.now_ns = rest_ns

    def _static_segment(self, index: int, setpoint_c: float, pose: str, azimuth_deg: float) -> Segment:
        plan = self.plan
        start = self.now_ns
        current = self.world.table_state(start).angle_deg
        target = azimuth_deg + 360.0 * math.floor((current - azimuth_deg) / 360.0 + 0.5)
        self.world.table_position(start, target, plan.position_rate_dps, plan.accel_dps2)
        times, angles, rates, in_position_ns = self._poll_until(start, "in_position")
        end = in_position_ns + round(plan.static_hold_s * _NS)
        more = self._poll_span(in_position_ns + self._poll_ns, end)
        record = SegmentRecord(
            segment_id=f"p{index}/{pose}/static{azimuth_deg:g}",
            point=index,
            setpoint_c=setpoint_c,
            pose=pose,
            kind="static",
            commanded_rate_dps=0.0,
            azimuth_deg=azimuth_deg,
            start_ns=start,
            end_ns=end,
        )
        return self._segment(record, (times + more[0], angles + more[1], rates + more[2]))
