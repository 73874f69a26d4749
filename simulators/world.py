"""The simulated physics world: chamber, IMU temperature, rate table, fixture pose, Earth and the IMU.

``World`` is a pure function of its truth, its seed and the commands given at their times. Commands may
not go back before anything already evaluated; a command at t acts strictly after t (status values a
controller would report, such as the set point or the table's flags, show it at t already). IMU samples
are counter-based: the same seed and commands give byte-identical arrays however the requested ranges
are chunked. See docs/truth.md for the models.

Frames (docs/conventions.md): body axes → platter (table) frame by the pose matrix; the platter turns by the
table angle θ about its axis; the axis is tilted from local up by ``table.tilt_arcsec`` (east, north);
table angle 0 points to compass azimuth ``table.azimuth_deg`` and a positive angle is counter-clockwise
seen from above, so the platter x axis lies at ψ = θ + 90° − azimuth from east, counter-clockwise.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.signal import lfilter

from procedures.estimate.earth import EARTH_RATE_DPS, G0_MPS2, POSES, body_to_table, normal_gravity_mps2
from simulators.kinematics import TableMotion, TableTruth
from simulators.noise import FlickerNoise, RandomWalk, WhiteNoise
from simulators.thermal import CHAMBER_MODES, ThermalPlant
from simulators.truth import (
    AxisCoefficients,
    Coefficient,
    Misalignment,
    Truth,
    evaluate,
    polynomial,
)

__all__ = ["CHAMBER_MODES", "ChamberTruth", "ImuTruthSamples", "TableTruth", "World"]

AXES = ("x", "y", "z")
REFERENCE_TEMP_C = 20.0
INITIAL_POSE = "+Z"
LOOKAHEAD_S = 10.0
ARCSEC_RAD = math.pi / (180.0 * 3600.0)
_WHITE_STREAM = 1
_INSTABILITY_STREAM = 2
_RATE_WALK_STREAM = 3
# The slow noise grid: its Nyquist period is 1 s, the short end of the flicker band.
SLOW_STEP_NS = 500_000_000
# The output filter's state is restarted this many time constants before each block of samples, where
# what it remembers (e^−40) is below float64 resolution: a block's values do not depend on the chunking.
FILTER_WARMUP_TIME_CONSTANTS = 40.0
_FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ChamberTruth:
    """The chamber as its controller reports it at one instant."""

    air_c: float
    setpoint_c: float
    mode: str
    alarm: int


@dataclass(frozen=True)
class ImuTruthSamples:
    """IMU samples n0..n1−1: outputs with the true errors and noise, and the exact table kinematics."""

    t_ns: NDArray[np.int64]
    gyro_dps: _FloatArray
    accel_g: _FloatArray
    temperature_c: _FloatArray
    table_angle_deg: _FloatArray
    table_rate_dps: _FloatArray


def _rotation(vector_rad: tuple[float, float, float]) -> _FloatArray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    v = np.array(vector_rad, dtype=np.float64)
    angle = float(np.linalg.norm(v))
    if angle == 0.0:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    rotation: _FloatArray = np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)
    return rotation


@dataclass(frozen=True)
class _PoseGeometry:
    body_from_platter: tuple[tuple[int, float], ...]  # per body axis: (platter axis index, sign)
    lever_platter_m: _FloatArray


class World:
    """The simulated lab's physics (see the module docstring and /work/brief/world_api.md)."""

    def __init__(self, truth: Truth, seed: int, start_ns: int) -> None:
        if seed < 0:
            raise ValueError(f"seed must be >= 0 (got {seed})")
        self.truth = truth
        self.seed = seed
        self.start_ns = int(start_ns)
        self.rate_hz = truth.imu.rate_hz
        self.period_ns = round(1e9 / truth.imu.rate_hz)
        station = truth.station
        self.latitude_deg = station.latitude_deg
        self.gravity_mps2 = (
            station.gravity_mps2
            if station.gravity_mps2 is not None
            else normal_gravity_mps2(station.latitude_deg, station.height_m)
        )
        self._thermal = ThermalPlant(truth.thermal, seed, self.start_ns)
        self._table = TableMotion(truth.table, self.start_ns)
        self._poses: list[tuple[int, str]] = [(self.start_ns - 1, INITIAL_POSE)]
        self._alarms: list[tuple[int, int]] = [(self.start_ns - 1, 0)]
        self._horizon_ns = self.start_ns
        # Counts commands: a state read at one (t_ns, revision) is the same however often it is asked.
        self.revision = 0

        tilt_e, tilt_n = truth.table.tilt_arcsec
        tilt = _rotation((-tilt_n * ARCSEC_RAD, tilt_e * ARCSEC_RAD, 0.0))
        lat = math.radians(self.latitude_deg)
        earth_enu = EARTH_RATE_DPS * np.array([0.0, math.cos(lat), math.sin(lat)])
        self._earth_platter0_dps = tilt.T @ earth_enu
        self._gravity_platter0_g = tilt.T @ np.array([0.0, 0.0, self.gravity_mps2 / G0_MPS2])
        self._psi0_deg = 90.0 - truth.table.azimuth_deg
        lever = np.array(truth.imu.lever_arm_m, dtype=np.float64)
        self._geometry: dict[str, _PoseGeometry] = {}
        for pose in POSES:
            m = body_to_table(pose)
            mapping = tuple(
                (int(np.flatnonzero(m[:, j])[0]), float(m[np.flatnonzero(m[:, j])[0], j])) for j in range(3)
            )
            self._geometry[pose] = _PoseGeometry(mapping, m @ lever)

        gyro, accel = truth.gyro, truth.accel
        white = [
            a / 60.0 * math.sqrt(self.rate_hz)
            for a in (gyro.arw_deg_rthr.x, gyro.arw_deg_rthr.y, gyro.arw_deg_rthr.z)
        ]
        white += [
            v / 60.0 * math.sqrt(self.rate_hz) / G0_MPS2
            for v in (accel.vrw_mps_rthr.x, accel.vrw_mps_rthr.y, accel.vrw_mps_rthr.z)
        ]
        self._white_sigma = np.array(white)
        self._white = WhiteNoise(seed, _WHITE_STREAM, 6) if np.any(self._white_sigma > 0) else None
        instability = [
            b / 3600.0
            for b in (gyro.bias_instability_dph.x, gyro.bias_instability_dph.y, gyro.bias_instability_dph.z)
        ]
        instability += [
            b * 1e-6
            for b in (accel.bias_instability_ug.x, accel.bias_instability_ug.y, accel.bias_instability_ug.z)
        ]
        flicker = FlickerNoise(seed, _INSTABILITY_STREAM, np.array(instability))
        self._instability = flicker if flicker.enabled else None
        walk_dph = [getattr(gyro.rate_random_walk_dph_rthr, axis) / 3600.0 for axis in AXES]
        walk = RandomWalk(seed, _RATE_WALK_STREAM, np.array(walk_dph), SLOW_STEP_NS * 1e-9)
        self._rate_walk = walk if walk.enabled else None
        self._thermal_rate = _Family(_per_axis(gyro.thermal_rate_dph_per_cpm), 1.0 / 3600.0)
        self._thermal_rate_on = any(
            any(c != 0.0 for c in polynomial(getattr(gyro.thermal_rate_dph_per_cpm, axis))) for axis in AXES
        )

        self._gyro_model = _gyro_model(truth)
        self._accel_model = _accel_model(truth)
        self._lookahead = max(1, round(LOOKAHEAD_S * self.rate_hz))
        self._filter: tuple[float, int, int] | None = None
        if truth.imu.output_filter_hz is not None:
            # y_n = y_(n−1) + α·(x_n − y_(n−1)): the exact step response of a first-order lag at the rate.
            decay = math.exp(-2.0 * math.pi * truth.imu.output_filter_hz / self.rate_hz)
            warmup = math.ceil(FILTER_WARMUP_TIME_CONSTANTS / -math.log(decay)) if decay > 0 else 1
            # Whole look-ahead steps, as requests are, so that most start on a block (one warm-up each).
            block = self._lookahead * -(-4 * warmup // self._lookahead)
            self._filter = (decay, warmup, block)
        self._cache_n0 = 0
        self._cache: ImuTruthSamples | None = None
        self._followers: list[World] = []

    def add_follower(self, world: World) -> None:
        """Another unit on the same fixture: every chamber, table and fixture command given to this world
        is given to ``world`` too (its own air noise and IMU; the servers talk to this world only)."""
        self._followers.append(world)

    # bookkeeping --------------------------------------------------------------------------------
    def _command_time(self, t_ns: int, what: str) -> int:
        t_ns = int(t_ns)
        if t_ns < self._horizon_ns:
            raise ValueError(
                f"{what} at t_ns={t_ns} is before the world's evaluated time {self._horizon_ns}; "
                "commands must not go back in time"
            )
        self.revision += 1
        return t_ns

    def _query_time(self, t_ns: int) -> int:
        t_ns = int(t_ns)
        if t_ns < self.start_ns:
            raise ValueError(f"t_ns={t_ns} is before the world's start {self.start_ns}")
        self._horizon_ns = max(self._horizon_ns, t_ns)
        return t_ns

    def _invalidate_after(self, t_ns: int) -> None:
        if self._cache is None:
            return
        keep = self.sample_count_until(t_ns) - self._cache_n0
        if keep <= 0:
            self._cache = None
        elif keep < self._cache.t_ns.size:
            c = self._cache
            self._cache = ImuTruthSamples(
                c.t_ns[:keep],
                c.gyro_dps[:keep],
                c.accel_g[:keep],
                c.temperature_c[:keep],
                c.table_angle_deg[:keep],
                c.table_rate_dps[:keep],
            )

    # chamber ------------------------------------------------------------------------------------
    def set_chamber_setpoint(self, t_ns: int, setpoint_c: float) -> None:
        t_ns = self._command_time(t_ns, "chamber set point")
        self._thermal.set_setpoint(t_ns, float(setpoint_c))
        self._invalidate_after(t_ns)
        for world in self._followers:
            world.set_chamber_setpoint(t_ns, setpoint_c)

    def set_chamber_mode(self, t_ns: int, mode: str) -> None:
        t_ns = self._command_time(t_ns, "chamber mode")
        self._thermal.set_mode(t_ns, mode)
        self._invalidate_after(t_ns)
        for world in self._followers:
            world.set_chamber_mode(t_ns, mode)

    def set_chamber_alarm(self, t_ns: int, alarm: int) -> None:
        t_ns = self._command_time(t_ns, "chamber alarm")
        if alarm < 0:
            raise ValueError(f"alarm must be >= 0 (got {alarm})")
        self._alarms.append((t_ns, int(alarm)))
        for world in self._followers:
            world.set_chamber_alarm(t_ns, alarm)

    def chamber_state(self, t_ns: int) -> ChamberTruth:
        t_ns = self._query_time(t_ns)
        air = float(self._thermal.air_c(np.array([t_ns], dtype=np.int64))[0])
        alarm = self._alarms[bisect.bisect_right([t for t, _ in self._alarms], t_ns) - 1][1]
        return ChamberTruth(air, self._thermal.setpoint_c(t_ns), self._thermal.mode(t_ns), alarm)

    def imu_temperature_c(self, t_ns: int) -> float:
        t_ns = self._query_time(t_ns)
        return float(self._thermal.imu_c(np.array([t_ns], dtype=np.int64))[0])

    # table --------------------------------------------------------------------------------------
    def table_enable(self, t_ns: int, enabled: bool) -> None:
        t_ns = self._command_time(t_ns, "table enable")
        self._table.set_enabled(t_ns, enabled)
        for world in self._followers:
            world.table_enable(t_ns, enabled)

    def table_rate(self, t_ns: int, rate_dps: float, accel_dps2: float) -> None:
        t_ns = self._command_time(t_ns, "table rate")
        self._table.command_rate(t_ns, float(rate_dps), float(accel_dps2))
        self._invalidate_after(t_ns)
        for world in self._followers:
            world.table_rate(t_ns, rate_dps, accel_dps2)

    def table_position(self, t_ns: int, angle_deg: float, max_rate_dps: float, accel_dps2: float) -> None:
        t_ns = self._command_time(t_ns, "table position")
        self._table.command_position(t_ns, float(angle_deg), float(max_rate_dps), float(accel_dps2))
        self._invalidate_after(t_ns)
        for world in self._followers:
            world.table_position(t_ns, angle_deg, max_rate_dps, accel_dps2)

    def table_stop(self, t_ns: int, accel_dps2: float) -> None:
        t_ns = self._command_time(t_ns, "table stop")
        self._table.command_stop(t_ns, float(accel_dps2))
        self._invalidate_after(t_ns)
        for world in self._followers:
            world.table_stop(t_ns, accel_dps2)

    def table_fault(self, t_ns: int, code: int) -> None:
        t_ns = self._command_time(t_ns, "table fault")
        self._table.set_fault(t_ns, int(code))
        self._invalidate_after(t_ns)
        for world in self._followers:
            world.table_fault(t_ns, code)

    def table_state(self, t_ns: int) -> TableTruth:
        return self._table.status(self._query_time(t_ns))

    # fixture ------------------------------------------------------------------------------------
    def set_pose(self, t_ns: int, pose: str) -> None:
        t_ns = self._command_time(t_ns, "pose change")
        if pose not in POSES:
            raise ValueError(f"unknown pose {pose!r}; allowed: {', '.join(POSES)}")
        if not self._table.at_rest(t_ns):
            raise ValueError("the fixture can only be flipped while the table is at rest")
        if pose != self._poses[-1][1]:
            self._thermal.open_door(t_ns)
        self._poses.append((t_ns, pose))
        self._invalidate_after(t_ns)
        for world in self._followers:
            world.set_pose(t_ns, pose)

    def pose_at(self, t_ns: int) -> str:
        t_ns = self._query_time(t_ns)
        return self._poses[bisect.bisect_right([t for t, _ in self._poses], t_ns) - 1][1]

    # IMU ----------------------------------------------------------------------------------------
    def sample_count_until(self, t_ns: int) -> int:
        """Number of samples with time <= ``t_ns``."""
        if t_ns < self.start_ns:
            return 0
        return (int(t_ns) - self.start_ns) // self.period_ns + 1

    def imu_samples(self, n0: int, n1: int) -> ImuTruthSamples:
        """Samples n0..n1−1 (sample n at start_ns + n·period_ns)."""
        if not 0 <= n0 <= n1:
            raise ValueError(f"sample range must satisfy 0 <= n0 <= n1 (got {n0}, {n1})")
        if n1 > n0:
            self._horizon_ns = max(self._horizon_ns, self.start_ns + (n1 - 1) * self.period_ns)
        cache = self._cache
        if cache is None or not (self._cache_n0 <= n0 <= self._cache_n0 + cache.t_ns.size):
            self._cache_n0 = n0
            self._cache = cache = self._compute(n0, self._aligned_end(n1))
        elif n1 > self._cache_n0 + cache.t_ns.size:
            end = self._cache_n0 + cache.t_ns.size
            more = self._compute(end, self._aligned_end(n1))
            drop = n0 - self._cache_n0
            self._cache_n0 = n0
            self._cache = cache = ImuTruthSamples(
                *(np.concatenate([getattr(cache, f)[drop:], getattr(more, f)]) for f in _SAMPLE_FIELDS)
            )
        a, b = n0 - self._cache_n0, n1 - self._cache_n0
        return ImuTruthSamples(*(getattr(cache, f)[a:b].copy() for f in _SAMPLE_FIELDS))

    def _aligned_end(self, n1: int) -> int:
        return -(-n1 // self._lookahead) * self._lookahead

    def _compute(self, n0: int, n1: int) -> ImuTruthSamples:
        if self._filter is None:
            return self._compute_unfiltered(n0, n1)
        decay, warmup, block = self._filter
        first = max(0, (n0 // block) * block - warmup)
        raw = self._compute_unfiltered(first, n1)
        gyro, accel = raw.gyro_dps.T, raw.accel_g.T
        out = np.empty((6, n1 - n0))
        for b in range(n0 // block, (n1 - 1) // block + 1):
            # Each block is filtered from its own fixed start, settled on its first input there.
            s = max(0, b * block - warmup) - first
            e = min((b + 1) * block, n1) - first
            x = np.concatenate([gyro[:, s:e], accel[:, s:e]])
            y = lfilter([1.0 - decay], [1.0, -decay], x, axis=1, zi=decay * x[:, :1])[0]
            lo = max(n0, b * block) - first
            out[:, lo - (n0 - first) : e - (n0 - first)] = y[:, lo - s :]
        keep = slice(n0 - first, None)
        return ImuTruthSamples(
            raw.t_ns[keep],
            np.ascontiguousarray(out[:3].T),
            np.ascontiguousarray(out[3:].T),
            raw.temperature_c[keep],
            raw.table_angle_deg[keep],
            raw.table_rate_dps[keep],
        )

    def _compute_unfiltered(self, n0: int, n1: int) -> ImuTruthSamples:
        t_ns = self.start_ns + np.arange(n0, n1, dtype=np.int64) * self.period_ns
        temp_c = self._thermal.imu_c(t_ns)
        angle_deg, rate_dps, accel_dps2 = self._table.kinematics(t_ns)
        psi = np.radians(angle_deg + self._psi0_deg)
        c, s = np.cos(psi), np.sin(psi)
        wx, wy, wz = self._earth_platter0_dps
        hx, hy, hz = self._gravity_platter0_g
        omega_platter = (c * wx + s * wy, c * wy - s * wx, rate_dps + wz)
        gravity_platter = (c * hx + s * hy, c * hy - s * hx, np.full_like(c, hz))
        rate_rad = np.radians(rate_dps)
        centripetal = rate_rad * rate_rad / G0_MPS2
        tangential = np.radians(accel_dps2) / G0_MPS2

        # Axis-major (3, N) arrays keep numpy's inner loops long and contiguous.
        gyro_in = np.empty((3, t_ns.size))
        accel_in = np.empty((3, t_ns.size))
        for pose, i0, i1 in self._pose_bounds(t_ns):
            geo = self._geometry[pose]
            rx, ry, _ = geo.lever_platter_m
            tan, cen = tangential[i0:i1], centripetal[i0:i1]
            force_platter = (
                gravity_platter[0][i0:i1] - tan * ry - cen * rx,
                gravity_platter[1][i0:i1] + tan * rx - cen * ry,
                gravity_platter[2][i0:i1],
            )
            for j, (i, sign) in enumerate(geo.body_from_platter):
                np.multiply(omega_platter[i][i0:i1], sign, out=gyro_in[j, i0:i1])
                np.multiply(force_platter[i], sign, out=accel_in[j, i0:i1])

        gyro_out, accel_out = self._sensor_model(gyro_in, accel_in, (temp_c - REFERENCE_TEMP_C)[None, :])
        if self._white is not None:
            w = self._white.normals(n0, n1)
            gyro_out += w[:3] * self._white_sigma[:3, None]
            accel_out += w[3:] * self._white_sigma[3:, None]
        if self._instability is not None:
            drift = self._on_slow_grid(self._instability, t_ns)
            gyro_out += drift[:3]
            accel_out += drift[3:]
        if self._rate_walk is not None:
            gyro_out += self._on_slow_grid(self._rate_walk, t_ns)
        if self._thermal_rate_on:
            # The IMU temperature obeys dT/dt = (air + self-heating − T)/τ, so its rate is exact here.
            thermal = self.truth.thermal
            rate_c_per_min = (
                60.0 * (self._thermal.air_c(t_ns) + thermal.self_heating_c - temp_c) / thermal.time_constant_s
            )
            gyro_out += self._thermal_rate.at((temp_c - REFERENCE_TEMP_C)[None, :]) * rate_c_per_min
        return ImuTruthSamples(
            t_ns,
            np.ascontiguousarray(gyro_out.T),
            np.ascontiguousarray(accel_out.T),
            temp_c,
            angle_deg,
            rate_dps,
        )

    def _on_slow_grid(self, process: FlickerNoise | RandomWalk, t_ns: NDArray[np.int64]) -> _FloatArray:
        """The process's grid values linearly interpolated to the sample times."""
        rel = t_ns - self.start_ns
        k = rel // SLOW_STEP_NS
        frac = (rel - k * SLOW_STEP_NS).astype(np.float64) / SLOW_STEP_NS
        k_first = int(k[0])
        grid = process.grid(k_first, int(k[-1]) + 2)
        idx = k - k_first
        lo = grid[:, idx]
        values: _FloatArray = lo + (grid[:, idx + 1] - lo) * frac
        return values

    def _pose_bounds(self, t_ns: NDArray[np.int64]) -> list[tuple[str, int, int]]:
        times = [t for t, _ in self._poses]
        first = bisect.bisect_left(times, int(t_ns[0])) - 1
        last = bisect.bisect_left(times, int(t_ns[-1])) - 1
        out: list[tuple[str, int, int]] = []
        i0 = 0
        for p in range(first, last + 1):
            i1 = t_ns.size if p == last else int(np.searchsorted(t_ns, self._poses[p + 1][0], side="right"))
            if i1 > i0:
                out.append((self._poses[p][1], i0, i1))
            i0 = i1
        return out

    def _sensor_model(
        self, gyro_in: _FloatArray, accel_in: _FloatArray, dt_c: _FloatArray
    ) -> tuple[_FloatArray, _FloatArray]:
        dt = dt_c
        g, a = self._gyro_model, self._accel_model
        # (I + E)·ω written with the off-diagonal terms of each row: columns (xy, yx, zx) and (xz, yz, zy).
        u = gyro_in + g.cross_first.at(dt) * gyro_in[_FIRST] + g.cross_second.at(dt) * gyro_in[_SECOND]
        gain = g.scale.at(dt) * (
            1.0 + g.half_asymmetry.at(dt) * np.sign(u) + g.nonlinearity.at(dt) * np.abs(u)
        )
        gyro_out: _FloatArray = g.bias.at(dt) + gain * u
        f = accel_in + a.cross_first.at(dt) * accel_in[_FIRST] + a.cross_second.at(dt) * accel_in[_SECOND]
        accel_out: _FloatArray = a.bias.at(dt) + a.scale.at(dt) * f
        return gyro_out, accel_out

    # truth --------------------------------------------------------------------------------------
    def truth_at(self, temp_c: float) -> dict[str, Any]:
        """The true coefficients at IMU temperature ``temp_c`` in the shape of a calibration.json point."""
        gyro, accel = self.truth.gyro, self.truth.accel
        return {
            "gyro": {
                "bias_dph": _axes_at(gyro.bias_dph, temp_c),
                "scale_factor_ppm": _axes_at(gyro.scale_factor_ppm, temp_c),
                "misalignment_urad": _matrix_at(gyro.misalignment_urad, temp_c),
                "asymmetry_ppm": _axes_at(gyro.asymmetry_ppm, temp_c),
                "nonlinearity_ppm": _axes_at(gyro.nonlinearity_ppm, temp_c),
            },
            "accel": {
                "bias_ug": _axes_at(accel.bias_ug, temp_c),
                "scale_factor_ppm": _axes_at(accel.scale_factor_ppm, temp_c),
                "misalignment_urad": _matrix_at(accel.misalignment_urad, temp_c),
            },
            "lever_arm_m": list(self.truth.imu.lever_arm_m),
        }


_FIRST = np.array([1, 0, 0])
_SECOND = np.array([2, 2, 1])
_FIRST_KEYS = ("xy", "yx", "zx")
_SECOND_KEYS = ("xz", "yz", "zy")


class _Family:
    """Three coefficients (one per axis) as one polynomial in (T − 20 °C) with (3,) coefficients."""

    def __init__(self, coefficients: list[Coefficient], scale: float, offset: float = 0.0) -> None:
        polys = [polynomial(c) for c in coefficients]
        degree = max(len(p) for p in polys)
        matrix = np.zeros((degree, 3))
        for axis, p in enumerate(polys):
            matrix[: len(p), axis] = p
        self._rows = [(row * scale)[:, None] for row in matrix]
        self._rows[0] = self._rows[0] + offset

    def at(self, dt: _FloatArray) -> _FloatArray:
        """Values at (1, N) temperature offsets: shape (3, 1) if constant, else (3, N)."""
        value = self._rows[-1]
        for row in reversed(self._rows[:-1]):
            value = value * dt + row
        return value


@dataclass(frozen=True)
class _GyroModel:
    bias: _Family
    scale: _Family
    half_asymmetry: _Family
    nonlinearity: _Family
    cross_first: _Family
    cross_second: _Family


@dataclass(frozen=True)
class _AccelModel:
    bias: _Family
    scale: _Family
    cross_first: _Family
    cross_second: _Family


def _per_axis(values: AxisCoefficients) -> list[Coefficient]:
    return [getattr(values, axis) for axis in AXES]


def _gyro_model(truth: Truth) -> _GyroModel:
    gyro = truth.gyro
    return _GyroModel(
        bias=_Family(_per_axis(gyro.bias_dph), 1.0 / 3600.0),
        scale=_Family(_per_axis(gyro.scale_factor_ppm), 1e-6, 1.0),
        half_asymmetry=_Family(_per_axis(gyro.asymmetry_ppm), 0.5e-6),
        # nonlinearity is the relative scale-factor increase at |u| = 100 °/s
        nonlinearity=_Family(_per_axis(gyro.nonlinearity_ppm), 1e-8),
        cross_first=_Family([getattr(gyro.misalignment_urad, k) for k in _FIRST_KEYS], 1e-6),
        cross_second=_Family([getattr(gyro.misalignment_urad, k) for k in _SECOND_KEYS], 1e-6),
    )


def _accel_model(truth: Truth) -> _AccelModel:
    accel = truth.accel
    return _AccelModel(
        bias=_Family(_per_axis(accel.bias_ug), 1e-6),
        scale=_Family(_per_axis(accel.scale_factor_ppm), 1e-6, 1.0),
        cross_first=_Family([getattr(accel.misalignment_urad, k) for k in _FIRST_KEYS], 1e-6),
        cross_second=_Family([getattr(accel.misalignment_urad, k) for k in _SECOND_KEYS], 1e-6),
    )


_SAMPLE_FIELDS = ("t_ns", "gyro_dps", "accel_g", "temperature_c", "table_angle_deg", "table_rate_dps")


def _axes_at(values: AxisCoefficients, temp_c: float) -> list[float]:
    return [evaluate(getattr(values, axis), temp_c) for axis in AXES]


def _matrix_at(values: Misalignment, temp_c: float) -> list[list[float]]:
    return [
        [0.0 if i == j else evaluate(getattr(values, AXES[i] + AXES[j]), temp_c) for j in range(3)]
        for i in range(3)
    ]
