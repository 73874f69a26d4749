"""Adaptive against fixed soaks (issue 15's acceptance list): lab hours, truth recovery, compensation.

Each of ``--seeds`` (default 10) seeded truths is the default truth with a thermal-rate coefficient per
axis drawn uniformly in ±2 °/h per °C/min; the bench writes it to ``OUT/truth-N.yaml``. Each truth is
dry-run twice with the same seed: the default procedure (``full_temperature_tripartite``, fixed soaks)
and the same procedure with ``mode: adaptive`` in ``soak`` and ``restabilise`` and nothing else (the
built-in ``production`` also drops the separate warm-up). ``--quick`` uses the ``quick`` procedure and
its adaptive copy, on 3 seeds.

Printed, seed by seed: both campaigns' lab hours (``campaign.end_ns − start_ns`` of calibration.json) and
their ratio; over all seeds, per coefficient family and mode, the rms and the largest |z| of
(estimate − truth)/σ (``tests/orchestrator/truth_scores.py``); and the compensation residual at a
validation temperature between the nodes (``--validation-c``, IMU temperature; the model against the
truth there): the rms over seeds and axes of the gyro bias (°/h) and scale factor (ppm), adaptive over
fixed. Targets are the issue's: every lab-hours ratio ≤ 0.75, rms z in 0.7–1.4, none beyond 6σ, each
compensation residual ≤ 1.2 × fixed's.
"""

from __future__ import annotations

import argparse
import math
import re
import subprocess
import sys
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
if str(BENCH_DIR.parent) not in sys.path:
    sys.path.insert(0, str(BENCH_DIR.parent))

import numpy as np  # noqa: E402
import yaml  # noqa: E402

from bench.common import Result, print_results  # noqa: E402
from orchestrator.campaign_dir import CampaignDir  # noqa: E402
from procedures.measure.schema import builtin_procedure_path  # noqa: E402
from procedures.model.calibration_json import Calibration  # noqa: E402
from procedures.model.compensate import Compensator  # noqa: E402
from simulators.truth import default_truth, parse_truth  # noqa: E402
from simulators.world import World  # noqa: E402
from tests.orchestrator.truth_scores import campaign_z_scores  # noqa: E402

EPOCH_NS = 1_767_225_600_000_000_000
MODES = ("fixed", "adaptive")
RESIDUAL_FAMILIES = ("gyro.bias_dph", "gyro.scale_factor_ppm")
_FAMILY = re.compile(r"^point \d+ ([a-z_.]+)\[")


def truth_text(seed: int) -> str:
    rng = np.random.default_rng(5000 + seed)
    data = yaml.safe_load(default_truth().to_yaml())
    data["gyro"]["thermal_rate_dph_per_cpm"] = {a: [float(rng.uniform(-2.0, 2.0))] for a in "xyz"}
    return yaml.safe_dump(data)


def adaptive_copy(procedure: str, out: Path) -> Path:
    """``procedure`` with ``mode: adaptive`` added to its soak and re-stabilisation, and nothing else."""
    data = yaml.safe_load(builtin_procedure_path(procedure).read_text(encoding="utf-8"))
    data["name"] = f"{procedure}_adaptive"
    data.setdefault("soak", {})["mode"] = "adaptive"
    data.setdefault("restabilise", {})["mode"] = "adaptive"
    path = out / f"{procedure}_adaptive.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def dry_run(procedure: str | Path, truth: Path, seed: int, out: Path) -> Path:
    if not (out / "calibration.json").is_file():
        command = [sys.executable, "-m", "orchestrator.cli", "dry-run", "--procedure", str(procedure)]
        command += ["--truth", str(truth), "--seed", str(seed), "--out", str(out)]
        done = subprocess.run(command, capture_output=True, text=True, check=False)
        # Exit 4 is a campaign that completed with a failed quality check: counted, not fatal.
        if done.returncode not in (0, 4) or not (out / "calibration.json").is_file():
            raise RuntimeError(f"{out}: dry-run exit {done.returncode}: {done.stderr[-500:]}")
    return out


def passed(directory: Path) -> bool:
    return not Calibration.load(CampaignDir(directory).calibration).quality_failures()


def lab_hours(directory: Path) -> float:
    campaign = Calibration.load(CampaignDir(directory).calibration).campaign
    return (campaign.end_ns - campaign.start_ns) / 3.6e12


def residuals(directory: Path, truth: str, validation_c: float) -> dict[str, np.ndarray]:
    """Model − truth at ``validation_c`` for each of ``RESIDUAL_FAMILIES`` (3 axes each)."""
    model = Compensator.from_calibration(Calibration.load(CampaignDir(directory).calibration)).model
    true = World(parse_truth(truth, name="bench"), 1, EPOCH_NS).truth_at(validation_c)
    out = {}
    for family in RESIDUAL_FAMILIES:
        group, key = family.split(".")
        out[family] = model.evaluate(family, [validation_c])[0] - np.asarray(true[group][key], dtype=float)
    return out


def run(
    quick: bool, seeds: int | None = None, out: Path | None = None, jobs: int = 1, validation_c: float = 31.0
) -> list[Result]:
    procedure = "quick" if quick else "full_temperature_tripartite"
    count = seeds if seeds is not None else (3 if quick else 10)
    base = out if out is not None else Path("runs") / f"bench-adaptive-{procedure}"
    base.mkdir(parents=True, exist_ok=True)
    procedures = {"fixed": procedure, "adaptive": adaptive_copy(procedure, base)}
    jobs_list = []
    for seed in range(1, count + 1):
        truth = base / f"truth-{seed}.yaml"
        truth.write_text(truth_text(seed), encoding="utf-8")
        for mode in MODES:
            jobs_list.append((procedures[mode], truth, seed, base / f"{mode}-{seed}"))
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        list(pool.map(lambda job: dry_run(*job), jobs_list))
    results: list[Result] = []
    z_by: dict[tuple[str, str], list[float]] = defaultdict(list)
    residual_by: dict[tuple[str, str], list[np.ndarray]] = defaultdict(list)
    for seed in range(1, count + 1):
        hours = {mode: lab_hours(base / f"{mode}-{seed}") for mode in MODES}
        results.append(Result(f"seed {seed}: fixed lab hours", hours["fixed"], "h"))
        results.append(Result(f"seed {seed}: adaptive lab hours", hours["adaptive"], "h"))
        results.append(
            Result.against(
                f"seed {seed}: adaptive / fixed lab hours", hours["adaptive"] / hours["fixed"], "", "<= 0.75"
            )
        )
        truth = (base / f"truth-{seed}.yaml").read_text(encoding="utf-8")
        for mode in MODES:
            directory = base / f"{mode}-{seed}"
            for label, z in campaign_z_scores(directory).items():
                match = _FAMILY.match(label)
                assert match is not None, label
                z_by[(mode, match.group(1))].append(z)
            for family, values in residuals(directory, truth, validation_c).items():
                residual_by[(mode, family)].append(values)
    for mode in MODES:
        passing = sum(passed(base / f"{mode}-{seed}") for seed in range(1, count + 1))
        results.append(
            Result.against(
                f"{mode}: campaigns with every quality check passed", passing, f"of {count}", f">= {count}"
            )
        )
    for mode, family in sorted(z_by):
        zs = np.asarray(z_by[(mode, family)])
        rms = float(math.sqrt(np.mean(zs**2)))
        results.append(Result(f"{mode} {family}: rms z", rms, "", "0.7–1.4", 0.7 <= rms <= 1.4))
        results.append(Result.against(f"{mode} {family}: largest |z|", float(zs.max()), "σ", "<= 6"))
    for family in RESIDUAL_FAMILIES:
        rms = {
            mode: float(math.sqrt(np.mean(np.concatenate(residual_by[(mode, family)]) ** 2)))
            for mode in MODES
        }
        unit = family.rsplit("_", 1)[-1].replace("dph", "°/h")
        for mode in MODES:
            results.append(Result(f"{mode} {family} residual at {validation_c:g} °C (rms)", rms[mode], unit))
        results.append(
            Result.against(
                f"{family} residual at {validation_c:g} °C, adaptive / fixed",
                rms["adaptive"] / rms["fixed"],
                "",
                "<= 1.2",
            )
        )
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the quick procedure, 3 seeds")
    parser.add_argument("--seeds", type=int, default=None)
    parser.add_argument(
        "--out", type=Path, default=None, help="campaign directories (kept; reused if complete)"
    )
    parser.add_argument("--jobs", type=int, default=1, help="dry-runs at once")
    parser.add_argument("--validation-c", type=float, default=31.0, help="IMU temperature between nodes")
    args = parser.parse_args()
    print_results(
        "fogcal adaptive soak" + (" (quick)" if args.quick else ""),
        run(args.quick, args.seeds, args.out, args.jobs, args.validation_c),
    )
