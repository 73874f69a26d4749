"""Default dry-run: wall time, lab time, virtual-to-wall speed-up and peak memory.

Runs ``fogcal dry-run --procedure P --out DIR`` as a child process (so that its peak RSS is the
child's alone, from ``getrusage(RUSAGE_CHILDREN)``) and reads the lab time it represents from the
journal (first to last campaign-clock time). Targets (issue 6): < 60 s wall, > 1000× speed-up,
< 1 GB peak memory for the default procedure; ``--procedure quick`` is a shorter check.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import Result, exit_code, print_results
from orchestrator.journal import Journal

NS_PER_S = 1_000_000_000
DEFAULT_PROCEDURE = "full_temperature_tripartite"


def measure(procedure: str | None, seed: int = 1) -> list[Result]:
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
    lab_s = (last_ns - first_ns) / NS_PER_S
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    # ru_maxrss is in kB on Linux and is the largest child so far: run each dry-run in its own process.
    peak_mb = after.ru_maxrss / 1024.0
    label = procedure or "default"
    # The wall-time target is the default campaign's; a shorter procedure is held to the speed-up only.
    wall = (
        Result.against(f"dry-run {label}: wall time", wall_s, "s", "< 60")
        if procedure is None
        else Result(f"dry-run {label}: wall time", wall_s, "s")
    )
    return [
        wall,
        Result(f"dry-run {label}: CPU time (user+sys)", cpu_s, "s"),
        Result(f"dry-run {label}: lab time", lab_s / 3600.0, "h"),
        Result.against(f"dry-run {label}: speed-up (lab/wall)", lab_s / wall_s, "x", "> 1000"),
        Result.against(f"dry-run {label}: peak RSS", peak_mb, "MB", "< 1024"),
    ]


def run(quick: bool) -> list[Result]:
    """The default dry-run (``quick``: the quick procedure instead)."""
    return measure("quick" if quick else None)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--procedure", help="procedure name or file (default: the default procedure)")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    results = measure(args.procedure, args.seed)
    print_results("dry-run benchmark", results)
    return exit_code(results)


if __name__ == "__main__":
    sys.exit(main())
