"""Honest σ on IMUs whose noise nobody told fogcal (issue 13's acceptance list).

Each of ``--campaigns`` (default 20) seeded random truths draws, log-uniformly, gyro ARW 0.005–0.08 °/√h
and B 0.02–1 °/h, accelerometer VRW 0.005–0.05 m/s/√h and B 2–60 µg; an output filter of 20–80 Hz on
every other one; per axis a thermal-rate coefficient uniform in ±2 °/h per °C/min and a rate random walk
uniform in 0–0.05 °/h/√h. Every campaign is the default procedure with no noise configured
(``fit_options`` of the built-in ``full_temperature_tripartite``).

Data path: in process, ``simulators.scenario`` drives the simulated world through the procedure's
segment plan (``plan_for``: its points, poses, ABBA rates, settling, holds, and the one-second soak and
settle traces the engine records) and the fitter and the assembler run on the exact world samples, as
``bench/fit.py`` does. What a dry-run adds is not here: the
Modbus table and chamber, the recorder and MCAP files, the engine's soak criteria (the scenario soaks
3 h and re-stabilises 15 min after each flip). The fitted numbers are the same function of the samples.

Printed: the fraction of campaigns that would exit 0 (every point's and the model's checks pass), each
check's trip rate over points, the rms of z = (estimate − truth)/σ per coefficient family, the fractions
of coefficients beyond 4σ and 6σ, and the efficiency: reported σ of the gyro bias and scale factor over
their noise limit, the GLS σ with the truth's noise covariance (docs/fitter.md, §2, "Efficiency").
No figure is asserted; targets are the issue's pass levels.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import defaultdict
from dataclasses import replace
from pathlib import Path
from typing import Any

BENCH_DIR = Path(__file__).resolve().parent
if str(BENCH_DIR.parent) not in sys.path:
    sys.path.insert(0, str(BENCH_DIR.parent))

import numpy as np  # noqa: E402
import yaml  # noqa: E402

from bench.common import Result, print_results  # noqa: E402
from procedures.coefficients import POINT_FAMILIES  # noqa: E402
from procedures.estimate.drift import window_mean_covariance  # noqa: E402
from procedures.estimate.earth import body_to_table, vertical_earth_rate_dps  # noqa: E402
from procedures.estimate.fit import FitOptions, PointResult, fit_point  # noqa: E402
from procedures.estimate.windows import SegmentMean  # noqa: E402
from procedures.measure.schema import Procedure, builtin_procedure_path, load_procedure  # noqa: E402
from procedures.model.calibration import assemble_calibration  # noqa: E402
from procedures.settings import assembler_kwargs, fit_options  # noqa: E402
from simulators.scenario import Scenario, plan_for, station_info  # noqa: E402
from simulators.truth import Truth, default_truth, parse_truth  # noqa: E402
from simulators.world import World  # noqa: E402

EPOCH_NS = 1_767_225_600_000_000_000
FAMILIES = tuple((family.split(".")[0], family.split(".")[1]) for family in POINT_FAMILIES)


def _log_uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


def random_truth(seed: int) -> tuple[Truth, dict[str, float]]:
    """The default truth with seeded random noise, filter and thermal rate; and the noise drawn."""
    rng = np.random.default_rng(1000 + seed)
    noise = {
        "arw": _log_uniform(rng, 0.005, 0.08),
        "gyro_b": _log_uniform(rng, 0.02, 1.0),
        "vrw": _log_uniform(rng, 0.005, 0.05),
        "accel_b": _log_uniform(rng, 2.0, 60.0),
    }
    data = yaml.safe_load(default_truth().to_yaml())
    data["gyro"]["arw_deg_rthr"] = noise["arw"]
    data["gyro"]["bias_instability_dph"] = noise["gyro_b"]
    data["gyro"]["rate_random_walk_dph_rthr"] = {a: float(rng.uniform(0.0, 0.05)) for a in "xyz"}
    data["gyro"]["thermal_rate_dph_per_cpm"] = {a: [float(rng.uniform(-2.0, 2.0))] for a in "xyz"}
    data["accel"]["vrw_mps_rthr"] = noise["vrw"]
    data["accel"]["bias_instability_ug"] = noise["accel_b"]
    if seed % 2:
        noise["filter_hz"] = float(rng.uniform(20.0, 80.0))
        data["imu"]["output_filter_hz"] = noise["filter_hz"]
    return parse_truth(yaml.safe_dump(data), name=f"noise-{seed}"), noise


def _off_diagonal(values: np.ndarray) -> np.ndarray:
    return values[~np.eye(3, dtype=bool)] if values.ndim == 2 else values


def z_scores(point: dict[str, Any], truth: dict[str, Any]) -> dict[str, np.ndarray]:
    scores = {}
    for group, key in FAMILIES:
        estimate = _off_diagonal(np.array(point[group][key], dtype=float))
        sigma = _off_diagonal(np.array(point["sigma"][group][key], dtype=float))
        true = _off_diagonal(np.array(truth[group][key], dtype=float))
        z = (estimate - true) / sigma
        scores[f"{group}.{key}"] = z[np.isfinite(z)]
    lever = (np.array(point["lever_arm_m"], float) - np.array(truth["lever_arm_m"])) / np.array(
        point["sigma"]["lever_arm_m"], float
    )
    scores["lever_arm_m"] = lever[np.isfinite(lever)]
    return scores


def _walk_window_covariance(start_s: np.ndarray, end_s: np.ndarray) -> np.ndarray:
    """Covariance of window means of a unit Wiener process that is 0 at t = 0 (power-on): the mean over
    both windows of min(s, t), from F(x, y) = ∫₀ˣ∫₀ʸ min(s, t) = m²M/2 − m³/6 (m, M the smaller and the
    larger of x, y) by inclusion-exclusion."""

    def f(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        low, high = np.minimum(x, y), np.maximum(x, y)
        return np.asarray(low**2 * high / 2.0 - low**3 / 6.0)

    a1, b1 = start_s[:, None], end_s[:, None]
    a2, b2 = start_s[None, :], end_s[None, :]
    integral = f(b1, b2) - f(a1, b2) - f(b1, a2) + f(a1, a2)
    return np.asarray(integral / ((b1 - a1) * (b2 - a2)))


def noise_limit(
    result: PointResult,
    latitude_deg: float,
    rate_hz: float,
    arw: float,
    gyro_b: float,
    walk_dph_rthr: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """GLS σ of the gyro bias (°/h) and scale factor (ppm) with the truth's noise: white from the ARW,
    drift from the fitter's kernel at the truth's B, each axis's rate random walk since power-on (the
    walk the point's bias carries is as much its error as the windows' noise), the point's own design."""
    means: list[SegmentMean] = [m for m in result.segment_means if m.record.kind == "rate"]
    vertical = vertical_earth_rate_dps(latitude_deg)
    inputs = np.array([body_to_table(m.record.pose).T @ [0.0, 0.0, m.rate_dps + vertical] for m in means])
    reference_ns = min(m.window_start_ns for m in means)
    start = np.array([(m.window_start_ns - reference_ns) / 1e9 for m in means])
    end = np.array([(m.window_end_ns - reference_ns) / 1e9 for m in means])
    drift = window_mean_covariance(start, end, FitOptions().bias_instability_band_s) * (gyro_b / 3600.0) ** 2
    white = np.diag([(arw / 60.0) ** 2 * rate_hz * m.mean_factor[0] for m in means])
    since_power_on_s = (reference_ns - EPOCH_NS) / 1e9
    walk = _walk_window_covariance(start + since_power_on_s, end + since_power_on_s)
    bias, scale = np.empty(3), np.empty(3)
    for axis in range(3):
        # K in °/h/√h: the walk's variance grows by (K/3600)²/3600 (°/s)² per second.
        walk_dps2_per_s = (walk_dph_rthr[axis] / 3600.0) ** 2 / 3600.0
        inverse = np.linalg.inv(white + drift + walk_dps2_per_s * walk)
        on_axis = np.abs(inputs[:, axis]) > 0.5 * np.linalg.norm(inputs, axis=1)
        magnitudes = np.unique(np.round(np.abs(inputs[on_axis, axis])))
        columns = [np.ones(len(means)), inputs[:, 0], inputs[:, 1], inputs[:, 2]]
        if magnitudes.size >= 2:
            u = inputs[:, axis]
            columns += [np.abs(u), u * np.abs(u) / 100.0]
        design = np.column_stack(columns)
        cov = np.linalg.inv(design.T @ inverse @ design)
        bias[axis] = math.sqrt(cov[0, 0]) * 3600.0
        scale[axis] = math.sqrt(cov[1 + axis, 1 + axis]) * 1e6
    return bias, scale


def run_campaign(seed: int, procedure: Procedure) -> dict[str, Any]:
    truth, noise = random_truth(seed)
    world = World(truth, seed, EPOCH_NS)
    # With the engine's one-second soak and settle traces, from which the fitter takes the thermal rate.
    points = Scenario(world, replace(plan_for(procedure), traces=True)).run_campaign()
    station = station_info(world)
    options = fit_options(procedure)
    results = [
        fit_point(p.segments, station, index=p.index, setpoint_c=p.setpoint_c, options=options)
        for p in points
    ]
    calibration = assemble_calibration(
        [r.to_json() for r in results],
        imu={"model": "bench", "serial": f"NOISE-{seed}"},
        station=station,
        procedure={"name": procedure.name, "sha256": "0" * 64},
        campaign={"start_ns": points[0].start_ns, "end_ns": points[-1].end_ns},
        software_version="bench",
        **assembler_kwargs(procedure, None),
    )
    rate_hz = world.truth.imu.rate_hz
    scores: dict[str, list[np.ndarray]] = defaultdict(list)
    trips: dict[str, int] = defaultdict(int)
    checks: dict[str, int] = defaultdict(int)
    efficiency: dict[str, list[float]] = defaultdict(list)
    for result in results:
        point = result.to_json()
        for name, z in z_scores(point, world.truth_at(result.imu_temperature_c)).items():
            scores[name].append(z)
        for name, check in result.checks.items():
            checks[name] += 1
            trips[name] += not check.passed
        walk = world.truth.gyro.rate_random_walk_dph_rthr
        bias_lim, scale_lim = noise_limit(
            result,
            station.latitude_deg,
            rate_hz,
            noise["arw"],
            noise["gyro_b"],
            np.array([walk.x, walk.y, walk.z]),
        )
        efficiency["gyro.bias_dph"] += list(result.gyro_sigma.bias_dph / bias_lim)
        efficiency["gyro.scale_factor_ppm"] += list(result.gyro_sigma.scale_factor_ppm / scale_lim)
    return {
        "noise": noise,
        "exit0": not calibration.quality_failures(),
        "scores": scores,
        "trips": trips,
        "checks": checks,
        "efficiency": efficiency,
        "measured_gyro_b": [r.noise.gyro.drift.used[0] ** 0.5 * 3600.0 for r in results],
    }


def summarise(campaigns: list[dict[str, Any]]) -> list[Result]:
    n = len(campaigns)
    results = [
        Result("campaigns", n, "", ">= 20" if n >= 20 else None),
        Result.against("campaigns that exit 0", sum(c["exit0"] for c in campaigns) / n * 100.0, "%", ">= 95"),
    ]
    trips: dict[str, int] = defaultdict(int)
    checks: dict[str, int] = defaultdict(int)
    for c in campaigns:
        for name, count in c["checks"].items():
            checks[name] += count
            trips[name] += c["trips"][name]
    for name in sorted(checks):
        if trips[name] or name.endswith("chi2") or name == "gyro_earth_rate_1rev":
            rate = trips[name] / checks[name] * 100.0
            results.append(Result.against(f"trip rate {name} ({checks[name]} points)", rate, "%", "<= 1"))
    everything = []
    families: dict[str, list[np.ndarray]] = defaultdict(list)
    for c in campaigns:
        for name, values in c["scores"].items():
            families[name] += values
    for name, values in families.items():
        z = np.concatenate(values)
        everything.append(z)
        rms = float(np.sqrt(np.mean(z**2)))
        results.append(Result.against(f"rms z {name} ({z.size})", rms, "", ">= 0.7"))
        results.append(Result.against(f"rms z {name} ({z.size})", rms, "", "<= 1.4"))
    z = np.concatenate(everything)
    results.append(
        Result.against(f"coefficients beyond 4σ (of {z.size})", np.mean(np.abs(z) > 4) * 100, "%", "<= 1")
    )
    results.append(Result.against("coefficients beyond 6σ", float(np.sum(np.abs(z) > 6)), "", "<= 0"))
    for name in ("gyro.bias_dph", "gyro.scale_factor_ppm"):
        ratios = np.concatenate([c["efficiency"][name] for c in campaigns])
        results.append(Result(f"σ / noise limit {name}, median", float(np.median(ratios)), ""))
        results.append(
            Result.against(
                f"σ / noise limit {name}, 90th percentile", float(np.quantile(ratios, 0.9)), "", "<= 1.3"
            )
        )
    return results


def run(quick: bool, campaigns: int | None = None, verbose: bool = False) -> list[Result]:
    name = "quick" if quick else "full_temperature_tripartite"
    procedure = load_procedure(builtin_procedure_path(name))
    count = campaigns if campaigns is not None else (6 if quick else 20)
    outcomes = []
    for seed in range(count):
        outcome = run_campaign(seed, procedure)
        outcomes.append(outcome)
        if verbose:
            failed = sorted(k for k, v in outcome["trips"].items() if v)
            worst = max(float(np.max(np.abs(z))) for v in outcome["scores"].values() for z in v if z.size)
            noise = ", ".join(f"{k} {v:.3g}" for k, v in outcome["noise"].items())
            used = ", ".join(f"{b:.3g}" for b in outcome["measured_gyro_b"])
            print(
                f"seed {seed}: {noise}; gyro B used [{used}]; exit 0 {outcome['exit0']}; "
                f"trips {failed}; max |z| {worst:.2f}"
            )
    return summarise(outcomes)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the quick procedure, 6 campaigns")
    parser.add_argument("--campaigns", type=int, default=None)
    parser.add_argument("--verbose", action="store_true", help="one line per campaign")
    args = parser.parse_args()
    print_results(
        "fogcal noise honesty" + (" (quick)" if args.quick else ""),
        run(args.quick, args.campaigns, args.verbose),
    )
