"""Default dry-run: wall time, lab time, virtual-to-wall speed-up and peak memory.

Runs ``fogcal dry-run --procedure P --out DIR`` as a child process (so that its peak RSS is the
child's alone, from ``getrusage(RUSAGE_CHILDREN)``) and reads the lab time it represents from the
journal (first to last campaign-clock time). Targets (issue 6): < 60 s wall, > 1000× speed-up,
< 1 GB peak memory for the default procedure; ``--procedure quick`` is a shorter check.

The speed of this 2-core VM swings by a fifth or more within minutes, so the default procedure runs
``--runs`` times (3) one after the other: the wall time held to the target is the median run's, and
every run's wall time is printed with it, and so is a speed probe timed right before each run (a fixed
pure-Python loop; 0.55–0.6 s when the VM runs at its usual speed), to tell a slow machine from slow code.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import Result, exit_code, print_results
from orchestrator.journal import Journal

NS_PER_S = 1_000_000_000
DEFAULT_PROCEDURE = "full_temperature_tripartite"
DEFAULT_RUNS = 3


PROBE_TERMS = 10_000_000


def speed_probe_s() -> float:
    """Seconds for a fixed pure-Python loop: how fast the machine runs this minute."""
    start = time.perf_counter()
    sum(i * i for i in range(PROBE_TERMS))
    return time.perf_counter() - start


@dataclass(frozen=True)
class DryRun:
    """One dry-run's figures: wall and CPU seconds, the lab seconds it represents, peak RSS in MB."""

    wall_s: float
    cpu_s: float
    lab_s: float
    peak_mb: float


def dry_run(procedure: str | None, seed: int = 1) -> DryRun:
    """One dry-run of ``procedure`` (``None``: the default procedure) in a fresh temporary directory."""
    with tempfile.TemporaryDirectory(prefix="fogcal-bench-") as tmp:
        out = Path(tmp) / "campaign"
        command = [
            sys.executable,
            "-m",
            "orchestrator.cli",
            "dry-run",
            "--out",
            str(out),
            "--seed",
            str(seed),
        ]
        if procedure is not None:
            command += ["--procedure", procedure]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        completed = subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        wall_s = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if completed.returncode != 0:
            raise RuntimeError(
                f"{' '.join(command)} exited {completed.returncode}: {completed.stderr[-2000:]}"
            )
        with Journal.open(out) as journal:
            first_ns, last_ns = journal.campaign_span()
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    # ru_maxrss is in kB on Linux and is the largest child so far: run each dry-run in its own process.
    return DryRun(wall_s, cpu_s, (last_ns - first_ns) / NS_PER_S, after.ru_maxrss / 1024.0)


def measure(procedure: str | None, seed: int = 1, runs: int = 1) -> list[Result]:
    """``runs`` dry-runs of ``procedure`` one after the other; the median run's figures."""
    if runs < 1:
        raise ValueError(f"runs must be >= 1 (got {runs})")
    probes: list[float] = []
    done: list[DryRun] = []
    for _ in range(runs):
        probes.append(speed_probe_s())
        done.append(dry_run(procedure, seed))
    median = sorted(done, key=lambda r: r.wall_s)[(runs - 1) // 2]
    label = procedure or "default"
    which = f"median of {runs}" if runs > 1 else "one run"
    # The wall-time target is the default campaign's; a shorter procedure is held to the speed-up only.
    wall_name = f"dry-run {label}: wall time ({which})"
    wall = (
        Result.against(wall_name, median.wall_s, "s", "< 60")
        if procedure is None
        else Result(wall_name, median.wall_s, "s")
    )
    each_run = [
        Result(f"dry-run {label}: wall time, run {i} (speed probe {probe:.2f} s)", r.wall_s, "s")
        for i, (r, probe) in enumerate(zip(done, probes, strict=True), 1)
    ]
    return [
        wall,
        *each_run,
        Result(f"dry-run {label}: CPU time (user+sys)", median.cpu_s, "s"),
        Result(f"dry-run {label}: lab time", median.lab_s / 3600.0, "h"),
        Result.against(f"dry-run {label}: speed-up (lab/wall)", median.lab_s / median.wall_s, "x", "> 1000"),
        Result.against(f"dry-run {label}: peak RSS", max(r.peak_mb for r in done), "MB", "< 1024"),
    ]


def run(quick: bool) -> list[Result]:
    """The default dry-run, median of three (``quick``: one run of the quick procedure instead)."""
    return measure("quick", runs=1) if quick else measure(None, runs=DEFAULT_RUNS)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--procedure", help="procedure name or file (default: the default procedure)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--runs", type=int, help=f"dry-runs, median taken (default {DEFAULT_RUNS}, 1 with --procedure)"
    )
    args = parser.parse_args(argv)
    runs = args.runs if args.runs is not None else (1 if args.procedure else DEFAULT_RUNS)
    results = measure(args.procedure, args.seed, runs)
    print_results("dry-run benchmark", results)
    return exit_code(results)


if __name__ == "__main__":
    sys.exit(main())
