"""Chamber air and IMU internal temperature on the controller's 1 s scan grid.

The controller scans at t_k = start + k·1 s. At each scan it reads the commands given strictly before
t_k and holds its output over the next second (zero-order hold, as a digital controller does):

- mode ``auto``: its internal target ramps toward the set point at most ``max_ramp_c_per_min``
  (restarting from the air temperature when control resumes) and the air follows the target as a
  first-order closed loop with ``air_time_constant_s``;
- mode ``off``: the air drifts toward ``ambient_c`` with ``off_time_constant_s``.

The IMU's internal temperature lags the air plus ``self_heating_c`` with ``time_constant_s``. Both are
integrated with the exact solution of the two cascaded first-order systems over each second, so the
temperatures at any time between scans are exact. At each scan the air gets a Gauss–Markov
disturbance (stationary std ``air_noise_c``) and, for every flip (chamber opened) in the past second,
is mixed toward ambient by ``door_open_mix``. The IMU starts at ambient (just powered).
"""

from __future__ import annotations

import bisect
import math

import numpy as np
from numpy.typing import NDArray

from simulators.noise import WhiteNoise
from simulators.truth import ThermalSection

SCAN_NS = 1_000_000_000
SCAN_S = 1.0
CHAMBER_MODES = ("auto", "off")
_AIR_NOISE_STREAM = 11


class ThermalPlant:
    """The chamber air and the IMU temperature: lazily integrated, truncated when commands arrive."""

    def __init__(self, thermal: ThermalSection, seed: int, start_ns: int) -> None:
        self._cfg = thermal
        self._start_ns = start_ns
        self._noise = WhiteNoise(seed, _AIR_NOISE_STREAM, 1)
        self._setpoint_events: list[tuple[int, float]] = [(start_ns - 1, thermal.ambient_c)]
        self._mode_events: list[tuple[int, str]] = [(start_ns - 1, "auto")]
        self._door_events: list[int] = []
        cap = 4096
        # Per scan k: the state at t_k and the coefficients of the closed-form solution over
        # [t_k, t_k + 1 s): air(s) = r + (a − r)·e^(−s/τa),
        # imu(s) = p + q·e^(−s/τa) + u·e^(−s/τi) + v·s·e^(−s/τi).
        self._air = np.empty(cap)
        self._target = np.empty(cap)
        self._inv_tau_air = np.empty(cap)
        self._p = np.empty(cap)
        self._q = np.empty(cap)
        self._u = np.empty(cap)
        self._v = np.empty(cap)
        self._auto = np.empty(cap, dtype=bool)
        self._count = 0

    # commands -----------------------------------------------------------------------------------
    def set_setpoint(self, t_ns: int, setpoint_c: float) -> None:
        lo, hi = self._cfg.min_setpoint_c, self._cfg.max_setpoint_c
        if not (math.isfinite(setpoint_c) and lo <= setpoint_c <= hi):
            raise ValueError(f"chamber set point must be within {lo}..{hi} °C (got {setpoint_c})")
        self._setpoint_events.append((t_ns, float(setpoint_c)))
        self._truncate_after(t_ns)

    def set_mode(self, t_ns: int, mode: str) -> None:
        if mode not in CHAMBER_MODES:
            raise ValueError(f"chamber mode must be one of {', '.join(CHAMBER_MODES)} (got {mode!r})")
        self._mode_events.append((t_ns, mode))
        self._truncate_after(t_ns)

    def open_door(self, t_ns: int) -> None:
        self._door_events.append(t_ns)
        self._truncate_after(t_ns)

    def setpoint_c(self, t_ns: int) -> float:
        """The set point register: the latest command at or before ``t_ns``."""
        i = bisect.bisect_right([t for t, _ in self._setpoint_events], t_ns) - 1
        return self._setpoint_events[i][1]

    def mode(self, t_ns: int) -> str:
        i = bisect.bisect_right([t for t, _ in self._mode_events], t_ns) - 1
        return self._mode_events[i][1]

    def _truncate_after(self, t_ns: int) -> None:
        # Scan k reads commands strictly before t_k: scans with t_k > t_ns must be redone.
        keep = max(0, (t_ns - self._start_ns) // SCAN_NS + 1)
        self._count = min(self._count, keep)

    # integration --------------------------------------------------------------------------------
    def _grow(self, need: int) -> None:
        cap = self._air.size
        if need <= cap:
            return
        new_cap = max(need, 2 * cap)
        for name in ("_air", "_target", "_inv_tau_air", "_p", "_q", "_u", "_v", "_auto"):
            old = getattr(self, name)
            new = np.empty(new_cap, dtype=old.dtype)
            new[: old.size] = old
            setattr(self, name, new)

    def ensure(self, k_last: int) -> None:
        """Integrate scans up to and including ``k_last``."""
        if k_last < self._count:
            return
        self._grow(k_last + 1)
        cfg = self._cfg
        inv_tau_imu = 1.0 / cfg.time_constant_s
        ramp_per_scan = cfg.max_ramp_c_per_min / 60.0 * SCAN_S
        sp_times = [t for t, _ in self._setpoint_events]
        mode_times = [t for t, _ in self._mode_events]
        doors = sorted(self._door_events)
        k0 = self._count
        noise = self._noise.normals(k0, k_last + 1)[0] if cfg.air_noise_c > 0 else None
        for k in range(k0, k_last + 1):
            t_k = self._start_ns + k * SCAN_NS
            if k == 0:
                air = imu = cfg.ambient_c
                was_auto = False
            else:
                j = k - 1
                inv_ta = float(self._inv_tau_air[j])
                ea = math.exp(-SCAN_S * inv_ta)
                ei = math.exp(-SCAN_S * inv_tau_imu)
                target = float(self._target[j])
                air = target + (float(self._air[j]) - target) * ea
                imu = (
                    float(self._p[j])
                    + float(self._q[j]) * ea
                    + (float(self._u[j]) + float(self._v[j]) * SCAN_S) * ei
                )
                if noise is not None:
                    air += cfg.air_noise_c * math.sqrt(1.0 - ea * ea) * float(noise[k - k0])
                opened = bisect.bisect_left(doors, t_k) - bisect.bisect_left(doors, t_k - SCAN_NS)
                for _ in range(opened):
                    air += cfg.door_open_mix * (cfg.ambient_c - air)
                was_auto = bool(self._auto[j])
            mode = self._mode_events[bisect.bisect_left(mode_times, t_k) - 1][1]
            if mode == "auto":
                setpoint = self._setpoint_events[bisect.bisect_left(sp_times, t_k) - 1][1]
                ramp_from = float(self._target[k - 1]) if was_auto else air
                step = min(max(setpoint - ramp_from, -ramp_per_scan), ramp_per_scan)
                target = ramp_from + step
                tau_air = cfg.air_time_constant_s
            else:
                target = cfg.ambient_c
                tau_air = cfg.off_time_constant_s
            self._store(k, air, imu, target, tau_air, mode == "auto")
        self._count = k_last + 1

    def _store(self, k: int, air: float, imu: float, target: float, tau_air: float, auto: bool) -> None:
        tau_imu = self._cfg.time_constant_s
        steady = target + self._cfg.self_heating_c
        if abs(tau_air - tau_imu) > 1e-9 * tau_imu:
            q = (air - target) * tau_air / (tau_air - tau_imu)
            u = imu - steady - q
            v = 0.0
        else:
            q = 0.0
            u = imu - steady
            v = (air - target) / tau_imu
        self._air[k] = air
        self._target[k] = target
        self._inv_tau_air[k] = 1.0 / tau_air
        self._p[k] = steady
        self._q[k] = q
        self._u[k] = u
        self._v[k] = v
        self._auto[k] = auto

    # evaluation ---------------------------------------------------------------------------------
    def _scan_index(self, t_ns: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        rel = t_ns - self._start_ns
        k = rel // SCAN_NS
        s = (rel - k * SCAN_NS).astype(np.float64) * 1e-9
        self.ensure(int(k[-1]) if k.size else 0)
        return k, s

    def imu_c(self, t_ns: NDArray[np.int64]) -> NDArray[np.float64]:
        """IMU internal temperature at the (sorted) times ``t_ns``."""
        k, s = self._scan_index(t_ns)
        ei = np.exp(s * (-1.0 / self._cfg.time_constant_s))
        ea = np.exp(-s * self._inv_tau_air[k])
        result: NDArray[np.float64] = self._p[k] + self._q[k] * ea + (self._u[k] + self._v[k] * s) * ei
        return result

    def air_c(self, t_ns: NDArray[np.int64]) -> NDArray[np.float64]:
        k, s = self._scan_index(t_ns)
        target = self._target[k]
        result: NDArray[np.float64] = target + (self._air[k] - target) * np.exp(-s * self._inv_tau_air[k])
        return result
