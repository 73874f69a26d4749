"""The web console's cost to a campaign: a default ``fogcal dry-run`` with ``--web`` and no browser
attached against the same dry-run without, as the median ratio of alternating runs (issue 16).

``python bench/web_overhead.py [--pairs 3] [--procedure P]`` runs A (no console) and B (``--web
127.0.0.1:0``) in turn, A B A B …, each in a fresh directory, and prints every run's wall time and the
median over pairs of B/A. This VM's speed drifts by tens of percent within minutes, so only runs side
by side compare (BENCHMARKS.md). Both runs' ``calibration.json`` must be the same bytes: the console
only reads.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import Result, exit_code, print_results

DEFAULT_PAIRS = 3
# Issue 16: a console nobody watches may cost the default dry-run at most 5 %.
MAX_RATIO = 1.05


def dry_run(procedure: str | None, web: bool) -> tuple[float, float, bytes]:
    """Wall and CPU seconds (user + system, the recorder process included) of one ``fogcal dry-run``, and
    its calibration.json."""
    with tempfile.TemporaryDirectory(prefix="fogcal-web-bench-") as tmp:
        out = Path(tmp) / "c"
        command = [sys.executable, "-m", "orchestrator.cli", "dry-run", "--out", str(out)]
        if procedure is not None:
            command += ["--procedure", procedure]
        if web:
            command += ["--web", "127.0.0.1:0"]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        subprocess.run(command, cwd=tmp, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        elapsed_s = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu_s = after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
        return elapsed_s, cpu_s, (out / "calibration.json").read_bytes()


def compare(pairs: int, procedure: str | None) -> list[Result]:
    ratios = []
    cpu_ratios = []
    for pair in range(pairs):
        a_s, a_cpu_s, a_bytes = dry_run(procedure, web=False)
        b_s, b_cpu_s, b_bytes = dry_run(procedure, web=True)
        if a_bytes != b_bytes:
            raise SystemExit("the dry-run with --web wrote another calibration.json (the console only reads)")
        ratios.append(b_s / a_s)
        cpu_ratios.append(b_cpu_s / a_cpu_s)
        print(
            f"pair {pair + 1}: without {a_s:.1f} s (CPU {a_cpu_s:.1f} s), with --web {b_s:.1f} s"
            f" (CPU {b_cpu_s:.1f} s), ratio {b_s / a_s:.3f}",
            flush=True,
        )
    name = f"dry-run wall time, --web (no browser) / without (median of {pairs} alternating pairs)"
    cpu_name = f"dry-run CPU time, --web (no browser) / without (median of {pairs} pairs)"
    return [
        Result.against(name, statistics.median(ratios), "ratio", f"<= {MAX_RATIO}"),
        Result(cpu_name, statistics.median(cpu_ratios), "ratio"),
    ]


def run(quick: bool) -> list[Result]:
    return compare(1 if quick else DEFAULT_PAIRS, "quick" if quick else None)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=DEFAULT_PAIRS)
    parser.add_argument("--procedure", default=None, help="default: the default procedure")
    args = parser.parse_args()
    results = compare(args.pairs, args.procedure)
    print_results("web console overhead", results)
    return exit_code(results)


if __name__ == "__main__":
    sys.exit(main())
