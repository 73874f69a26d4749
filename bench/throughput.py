"""Lab hours per calibrated IMU: one unit against four on the fixture (issue 15, acceptance).

``python bench/throughput.py [--quick] [--pairs N] [--units 4] [--procedure NAME]`` runs ``fogcal
dry-run`` with one unit and with N units in turn (A B A B …), the same truth family and seed and the
default procedure (``--quick``: the quick procedure, one pair; ``--procedure production``: the
production procedure, whose four-unit run must take at most 4 h of lab time per unit). It prints each
run's wall time, lab hours and lab hours per unit, then the median wall ratio (the work per unit grows;
the second core takes the units' fits and recorders), the lab-hours ratio (the campaign's span,
``campaign.end_ns − start_ns``) and every unit's largest z-score against its own truth
(tests/orchestrator/truth_scores.py).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import Result, exit_code, print_results
from orchestrator.campaign_dir import CampaignDir
from tests.orchestrator.truth_scores import SIGMA_LIMIT, campaign_z_scores

SEED = 1
DEFAULT_UNITS = 4
DEFAULT_PAIRS = 2
# Issue 15: four units may take at most twice the wall time and 1.2 times the lab hours of one.
MAX_WALL_RATIO = 2.0
MAX_LAB_RATIO = 1.2


@dataclass(frozen=True)
class Run:
    units: int
    wall_s: float
    lab_hours: float
    max_z: float

    @property
    def lab_hours_per_unit(self) -> float:
        return self.lab_hours / self.units


def dry_run(units: int, procedure: str) -> Run:
    """One ``fogcal dry-run --imus units`` in a fresh directory: its wall time, lab hours, worst z."""
    with tempfile.TemporaryDirectory(prefix="fogcal-throughput-") as tmp:
        out = Path(tmp) / "c"
        command = [sys.executable, "-m", "orchestrator.cli", "dry-run", "--out", str(out)]
        command += ["--procedure", procedure, "--seed", str(SEED), "--imus", str(units)]
        start = time.perf_counter()
        subprocess.run(command, cwd=tmp, check=True, stdout=subprocess.DEVNULL)
        wall_s = time.perf_counter() - start
        files = CampaignDir(out)
        if units == 1:
            span = json.loads(files.calibration.read_text())["campaign"]
            lab_hours = (span["end_ns"] - span["start_ns"]) / 3.6e12
            unit_dirs = [out]
        else:
            summary = json.loads(files.summary.read_text())
            lab_hours = summary["lab_hours"]
            unit_dirs = [out / unit["directory"] for unit in summary["units"]]
        max_z = max(max(campaign_z_scores(d).values()) for d in unit_dirs)
        return Run(units, wall_s, lab_hours, max_z)


def _say(run: Run) -> None:
    print(
        f"{run.units} unit(s): wall {run.wall_s:.1f} s, lab {run.lab_hours:.2f} h, "
        f"{run.lab_hours_per_unit:.2f} h per unit, largest z {run.max_z:.2f}",
        flush=True,
    )


def compare(units: int, pairs: int, procedure: str) -> list[Result]:
    runs: list[tuple[Run, Run]] = []
    for _ in range(pairs):
        one = dry_run(1, procedure)
        _say(one)
        many = dry_run(units, procedure)
        _say(many)
        runs.append((one, many))
    wall_ratio = statistics.median(b.wall_s / a.wall_s for a, b in runs)
    lab_ratio = statistics.median(b.lab_hours / a.lab_hours for a, b in runs)
    one, many = runs[-1]
    return [
        Result("1 unit: wall time", one.wall_s, "s"),
        Result(f"{units} units: wall time", many.wall_s, "s"),
        Result("1 unit: lab hours per unit", one.lab_hours_per_unit, "h"),
        Result(f"{units} units: lab hours", many.lab_hours, "h"),
        Result(f"{units} units: lab hours per unit", many.lab_hours_per_unit, "h"),
        Result.against(f"wall ratio {units}:1 (median of {pairs})", wall_ratio, "x", f"<= {MAX_WALL_RATIO}"),
        Result.against(f"lab-hours ratio {units}:1", lab_ratio, "x", f"<= {MAX_LAB_RATIO}"),
        Result.against(
            "largest z of any unit against its truth",
            max(r.max_z for pair in runs for r in pair),
            "σ",
            f"<= {SIGMA_LIMIT}",
        ),
    ]


def run(quick: bool) -> list[Result]:
    if quick:
        return compare(DEFAULT_UNITS, 1, "quick")
    return compare(DEFAULT_UNITS, DEFAULT_PAIRS, "full_temperature_tripartite")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the quick procedure, one pair")
    parser.add_argument("--pairs", type=int, default=None, help=f"A B pairs (default {DEFAULT_PAIRS})")
    parser.add_argument("--units", type=int, default=DEFAULT_UNITS, help="units of the B runs")
    parser.add_argument(
        "--procedure",
        default="full_temperature_tripartite",
        help="a built-in procedure (default: full_temperature_tripartite)",
    )
    args = parser.parse_args()
    procedure = "quick" if args.quick else args.procedure
    pairs = args.pairs if args.pairs is not None else (1 if args.quick else DEFAULT_PAIRS)
    results = compare(args.units, pairs, procedure)
    print_results(f"throughput: 1 unit vs {args.units} ({procedure})", results)
    return exit_code(results)


if __name__ == "__main__":
    raise SystemExit(main())
