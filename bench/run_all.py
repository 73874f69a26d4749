"""Run every benchmark in ``bench/`` and print one table.

A benchmark module is any ``bench/*.py`` defining ``run(quick: bool) -> list[Result]``
(see ``bench/common.py``). Exit code 1 when a figure misses its target.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
if str(BENCH_DIR.parent) not in sys.path:
    sys.path.insert(0, str(BENCH_DIR.parent))

from bench.common import Result, print_results  # noqa: E402

NOT_BENCHMARKS = {"__init__", "common", "run_all"}


def benchmark_names() -> list[str]:
    """Module names under bench/ that define ``run``, in file-name order."""
    names = []
    for path in sorted(BENCH_DIR.glob("*.py")):
        if path.stem in NOT_BENCHMARKS:
            continue
        module = importlib.import_module(f"bench.{path.stem}")
        if callable(getattr(module, "run", None)):
            names.append(path.stem)
    return names


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="shorter measurements (quick procedure, …)")
    parser.add_argument("--only", nargs="*", metavar="NAME", help="run only these benchmark modules")
    args = parser.parse_args(argv)
    names = benchmark_names()
    if args.only:
        unknown = sorted(set(args.only) - set(names))
        if unknown:
            parser.error(f"unknown benchmark(s) {', '.join(unknown)}; available: {', '.join(names)}")
        names = [name for name in names if name in args.only]
    results: list[Result] = []
    crashed: list[str] = []
    for name in names:
        print(f"running bench/{name}.py …", file=sys.stderr, flush=True)
        try:
            results.extend(importlib.import_module(f"bench.{name}").run(args.quick))
        except Exception:
            traceback.print_exc()
            crashed.append(name)
    print_results("fogcal benchmarks" + (" (quick)" if args.quick else ""), results)
    for name in crashed:
        print(f"bench/{name}.py crashed (traceback above)")
    failed = crashed or any(result.passed is False for result in results)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
