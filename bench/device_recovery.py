"""Truth recovery of a default dry-run on each non-native device (issue 14's acceptance list).

CI runs these devices on the quick procedure (tests/orchestrator/test_dryrun_plain_table.py,
test_dryrun_imu_layouts.py): a default campaign on each takes one to four minutes, more than CI's budget
allows. This benchmark runs ``fogcal dry-run`` with the default procedure on each:

- the plain Modbus table (``--table-profile plain_modbus_table``): no latched device time, so each poll is
  timed by the host at the request midpoint and its ±half round trip enters the fit's rate σ;
- the MostaTech (``--imu-layout mostatech``, 24-bit fields, CRC-8) and Bewis BW-IMU720
  (``--imu-layout bewis_bw_imu720``, six temperatures, XOR, end byte) frame layouts at the truth's 200 Hz.

For each it prints the exit code, the worst |estimate − truth|/σ over every determined coefficient of
every point and the rms z; a campaign passes when it exits 0 and its worst coefficient is within 4σ.
``--quick`` runs the quick procedure instead.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import Result, exit_code, print_results
from tests.orchestrator.truth_scores import SIGMA_LIMIT, campaign_z_scores

DEVICES: dict[str, tuple[str, ...]] = {
    "plain table": ("--table-profile", "plain_modbus_table"),
    "MostaTech layout": ("--imu-layout", "mostatech"),
    "Bewis layout": ("--imu-layout", "bewis_bw_imu720"),
}
DEFAULT_PROCEDURE = "full_temperature_tripartite"


def recovery(device_args: tuple[str, ...], procedure: str) -> tuple[int, dict[str, float]]:
    """A dry-run on the device: its exit code and its coefficients' z-scores against the truth."""
    with tempfile.TemporaryDirectory(prefix="fogcal-bench-") as tmp:
        out = Path(tmp) / "campaign"
        command = [sys.executable, "-m", "orchestrator.cli", "dry-run", "--procedure", procedure]
        done = subprocess.run(
            [*command, *device_args, "--out", str(out)], capture_output=True, text=True, check=False
        )
        if not (out / "calibration.json").exists():
            raise SystemExit(
                f"{' '.join(device_args)}: no calibration.json (exit {done.returncode}): "
                f"{done.stderr[-1000:]}"
            )
        return done.returncode, campaign_z_scores(out)


def run(quick: bool) -> list[Result]:
    procedure = "quick" if quick else DEFAULT_PROCEDURE
    results: list[Result] = []
    for label, device_args in DEVICES.items():
        returncode, scores = recovery(device_args, procedure)
        values = list(scores.values())
        results.append(Result.against(f"{label}: exit code", returncode, "", "<= 0"))
        results.append(Result.against(f"{label}: worst coefficient", max(values), "σ", f"< {SIGMA_LIMIT:g}"))
        rms = math.sqrt(sum(v * v for v in values) / len(values))
        results.append(Result(f"{label}: rms z over {len(values)} coefficients", rms, ""))
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the quick procedure instead of the default")
    args = parser.parse_args(argv)
    results = run(args.quick)
    print_results("Truth recovery on each device", results)
    return exit_code(results)


if __name__ == "__main__":
    sys.exit(main())
