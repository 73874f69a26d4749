"""Single-axis rate table kinematics: piecewise constant acceleration, exact at every instant.

A motion is a list of segments, each starting at an integer ns time with an angle, a rate and a
constant acceleration. Phase durations are rounded to whole ns and the acceleration (and the cruise
rate of a trapezoid) adjusted so that each phase ends exactly on its target rate or angle. The table
really turns at commanded × (1 + rate_error_ppm·1e-6); the encoder angle is the true angle.

Conventions: kinematics at a command's own instant are those before it (the command acts strictly
after); status flags and the commanded rate reflect every command at or before the instant (the
controller has accepted it).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from simulators.truth import TableSection

NS = 1e-9


@dataclass(frozen=True)
class MotionSegment:
    start_ns: int
    angle_deg: float
    rate_dps: float
    accel_dps2: float
    mode: str  # "idle", "rate", "position", "stop", "fault"
    commanded_rate_dps: float
    settled: bool  # at rate (rate mode), in position (position mode), at rest (stop, idle, fault)

    def at(self, t_ns: int) -> tuple[float, float]:
        dt = (t_ns - self.start_ns) * NS
        return (
            self.angle_deg + self.rate_dps * dt + 0.5 * self.accel_dps2 * dt * dt,
            self.rate_dps + self.accel_dps2 * dt,
        )


@dataclass(frozen=True)
class TableTruth:
    """The table as its controller and encoder report it at one instant."""

    angle_deg: float
    rate_dps: float
    commanded_rate_dps: float
    enabled: bool
    moving: bool
    at_rate: bool
    in_position: bool
    fault: int


def _phase_ns(duration_s: float) -> int:
    return max(1, round(duration_s * 1e9))


class TableMotion:
    """The table's motion history and its servo logic."""

    def __init__(self, table: TableSection, start_ns: int) -> None:
        self._cfg = table
        self._scale = 1.0 + table.rate_error_ppm * 1e-6
        self._segments: list[MotionSegment] = [MotionSegment(start_ns - 1, 0.0, 0.0, 0.0, "idle", 0.0, True)]
        self._starts: list[int] = [start_ns - 1]
        self._arrays: (
            tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None
        ) = None
        self._enabled: list[tuple[int, bool]] = [(start_ns - 1, False)]
        self._faults: list[tuple[int, int]] = [(start_ns - 1, 0)]

    # queries ------------------------------------------------------------------------------------
    def _segment_at(self, t_ns: int, *, after: bool) -> MotionSegment:
        i = (bisect.bisect_right if after else bisect.bisect_left)(self._starts, t_ns) - 1
        return self._segments[max(i, 0)]

    def enabled(self, t_ns: int) -> bool:
        i = bisect.bisect_right([t for t, _ in self._enabled], t_ns) - 1
        return self._enabled[i][1]

    def fault(self, t_ns: int) -> int:
        i = bisect.bisect_right([t for t, _ in self._faults], t_ns) - 1
        return self._faults[i][1]

    def at_rest(self, t_ns: int) -> bool:
        """At rest now and with no motion planned."""
        last = self._segments[-1]
        return last.start_ns <= t_ns and last.rate_dps == 0.0 and last.accel_dps2 == 0.0

    def status(self, t_ns: int) -> TableTruth:
        angle, rate = self._segment_at(t_ns, after=False).at(t_ns)
        seg = self._segment_at(t_ns, after=True)
        _, rate_after = seg.at(t_ns)
        moving = rate_after != 0.0 or seg.accel_dps2 != 0.0
        return TableTruth(
            angle_deg=angle,
            rate_dps=rate,
            commanded_rate_dps=seg.commanded_rate_dps,
            enabled=self.enabled(t_ns),
            moving=moving,
            at_rate=seg.mode == "rate" and seg.settled,
            in_position=seg.mode == "position" and seg.settled,
            fault=self.fault(t_ns),
        )

    def kinematics(
        self, t_ns: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Angle (deg), rate (deg/s) and angular acceleration (deg/s²) at the times ``t_ns``."""
        if self._arrays is None:
            self._arrays = (
                np.array(self._starts, dtype=np.int64),
                np.array([s.angle_deg for s in self._segments]),
                np.array([s.rate_dps for s in self._segments]),
                np.array([s.accel_dps2 for s in self._segments]),
            )
        starts, angles, rates, accels = self._arrays
        idx = np.maximum(np.searchsorted(starts, t_ns, side="left") - 1, 0)
        start = starts[idx]
        angle0 = angles[idx]
        rate0 = rates[idx]
        accel = accels[idx]
        dt = (t_ns - start).astype(np.float64) * NS
        angle = angle0 + rate0 * dt + 0.5 * accel * dt * dt
        rate = rate0 + accel * dt
        return angle, rate, accel

    # commands -----------------------------------------------------------------------------------
    def _replace_from(self, t_ns: int, segments: list[MotionSegment]) -> None:
        keep = bisect.bisect_left(self._starts, t_ns)
        del self._segments[keep:]
        del self._starts[keep:]
        self._segments.extend(segments)
        self._starts.extend(s.start_ns for s in segments)
        self._arrays = None

    def _check_accel(self, accel_dps2: float) -> None:
        limit = self._cfg.max_accel_dps2
        if not (math.isfinite(accel_dps2) and 0.0 < accel_dps2 <= limit):
            raise ValueError(f"acceleration must be > 0 and <= {limit} °/s² (got {accel_dps2})")

    def _check_rate(self, rate_dps: float, *, positive: bool = False) -> None:
        limit = self._cfg.max_rate_dps
        low = 0.0 if positive else -limit
        if not (math.isfinite(rate_dps) and low <= rate_dps <= limit) or (positive and rate_dps == 0.0):
            allowed = f"> 0 and <= {limit}" if positive else f"within ±{limit}"
            raise ValueError(f"rate must be {allowed} °/s (got {rate_dps})")

    def _check_ready(self, t_ns: int) -> None:
        if self.fault(t_ns):
            raise ValueError(f"table is faulted (code {self.fault(t_ns)}); reset the fault first")
        if not self.enabled(t_ns):
            raise ValueError("table is not enabled")

    def _ramp(
        self, t_ns: int, angle: float, rate: float, target: float, accel: float, mode: str, commanded: float
    ) -> tuple[list[MotionSegment], int, float]:
        """Segments ramping ``rate`` → ``target``; returns them, the end time and the end angle."""
        if rate == target:
            return [], t_ns, angle
        d_ns = _phase_ns(abs(target - rate) / accel)
        seg = MotionSegment(t_ns, angle, rate, (target - rate) / (d_ns * NS), mode, commanded, False)
        end_angle, _ = seg.at(t_ns + d_ns)
        return [seg], t_ns + d_ns, end_angle

    def command_rate(self, t_ns: int, rate_dps: float, accel_dps2: float) -> None:
        self._check_ready(t_ns)
        self._check_rate(rate_dps)
        self._check_accel(accel_dps2)
        angle, rate = self._segment_at(t_ns, after=False).at(t_ns)
        target = rate_dps * self._scale
        segs, end_ns, end_angle = self._ramp(t_ns, angle, rate, target, accel_dps2, "rate", rate_dps)
        segs.append(MotionSegment(end_ns, end_angle, target, 0.0, "rate", rate_dps, True))
        self._replace_from(t_ns, segs)

    def command_stop(self, t_ns: int, accel_dps2: float, *, mode: str = "stop") -> None:
        self._check_accel(accel_dps2)
        angle, rate = self._segment_at(t_ns, after=False).at(t_ns)
        segs, end_ns, end_angle = self._ramp(t_ns, angle, rate, 0.0, accel_dps2, mode, 0.0)
        segs.append(MotionSegment(end_ns, end_angle, 0.0, 0.0, mode, 0.0, True))
        self._replace_from(t_ns, segs)

    def command_position(self, t_ns: int, angle_deg: float, max_rate_dps: float, accel_dps2: float) -> None:
        self._check_ready(t_ns)
        self._check_rate(max_rate_dps, positive=True)
        self._check_accel(accel_dps2)
        if not math.isfinite(angle_deg):
            raise ValueError(f"target angle must be a finite number (got {angle_deg})")
        angle, rate = self._segment_at(t_ns, after=False).at(t_ns)
        segs, t0, angle0 = self._ramp(t_ns, angle, rate, 0.0, accel_dps2, "position", 0.0)
        distance = angle_deg - angle0
        if distance != 0.0:
            sign = 1.0 if distance > 0 else -1.0
            span = abs(distance)
            cruise = max_rate_dps * self._scale
            if span >= cruise * cruise / accel_dps2:
                accel_s, cruise_s = cruise / accel_dps2, (span - cruise * cruise / accel_dps2) / cruise
            else:
                accel_s, cruise_s = math.sqrt(span / accel_dps2), 0.0
            a_ns = _phase_ns(accel_s)
            c_ns = round(cruise_s * 1e9)
            peak = span / ((a_ns + c_ns) * NS)
            accel = peak / (a_ns * NS)
            commanded = sign * max_rate_dps
            first = MotionSegment(t0, angle0, 0.0, sign * accel, "position", commanded, False)
            segs.append(first)
            t1 = t0 + a_ns
            angle1, _ = first.at(t1)
            if c_ns > 0:
                segs.append(MotionSegment(t1, angle1, sign * peak, 0.0, "position", commanded, False))
                t1 += c_ns
                angle1 += sign * peak * c_ns * NS
            segs.append(MotionSegment(t1, angle1, sign * peak, -sign * accel, "position", commanded, False))
            t0 = t1 + a_ns
        segs.append(MotionSegment(t0, float(angle_deg), 0.0, 0.0, "position", 0.0, True))
        self._replace_from(t_ns, segs)

    def set_enabled(self, t_ns: int, enabled: bool) -> None:
        if enabled and self.fault(t_ns):
            raise ValueError(f"table is faulted (code {self.fault(t_ns)}); reset the fault first")
        if not enabled and not self.at_rest(t_ns):
            raise ValueError("table is moving; stop it before disabling")
        self._enabled.append((t_ns, bool(enabled)))
        if not enabled:
            angle, _ = self._segment_at(t_ns, after=False).at(t_ns)
            self._replace_from(t_ns, [MotionSegment(t_ns, angle, 0.0, 0.0, "idle", 0.0, True)])

    def set_fault(self, t_ns: int, code: int) -> None:
        if code < 0:
            raise ValueError(f"fault code must be >= 0 (got {code})")
        self._faults.append((t_ns, int(code)))
        if code:
            self._enabled.append((t_ns, False))
            self.command_stop(t_ns, self._cfg.fault_decel_dps2, mode="fault")
