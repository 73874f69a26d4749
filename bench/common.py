"""Shared types of the benchmark suite.

Convention: every ``bench/<name>.py`` that is a benchmark exposes ``def run(quick: bool) -> list[Result]``
and can also be run on its own (``python bench/<name>.py``). ``quick`` asks for a shorter measurement
(fewer samples, a shorter procedure) where that still gives a meaningful figure; ``bench/run_all.py``
passes ``quick=False`` unless ``--quick`` is given.
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime

_COMPARISONS: dict[str, Callable[[float, float], bool]] = {
    "<": operator.lt,
    "<=": operator.le,
    ">": operator.gt,
    ">=": operator.ge,
}


@dataclass(frozen=True)
class Result:
    """One measured figure; ``target`` like ``"< 60"`` or ``None`` when the figure is informative only."""

    name: str
    value: float
    unit: str
    target: str | None = None
    passed: bool | None = None

    @classmethod
    def against(cls, name: str, value: float, unit: str, target: str) -> Result:
        """A figure checked against ``target`` (``"< 60"``, ``">= 100"``, …), passed computed here."""
        comparison, _, bound = target.partition(" ")
        if comparison not in _COMPARISONS:
            raise ValueError(f"target {target!r}: comparison must be one of {sorted(_COMPARISONS)}")
        return cls(name, value, unit, target, _COMPARISONS[comparison](value, float(bound)))


def format_value(value: float) -> str:
    """Three significant figures, no exponent for the magnitudes a benchmark prints."""
    if value == 0 or abs(value) >= 100:
        return f"{value:,.0f}"
    return f"{value:.3g}"


def format_table(results: Sequence[Result]) -> str:
    """The results as an aligned plain-text table: figure, value, target, pass/fail."""
    rows = [("figure", "value", "target", "result")]
    for result in results:
        verdict = "-" if result.passed is None else ("pass" if result.passed else "FAIL")
        target = "-" if result.target is None else f"{result.target} {result.unit}"
        rows.append((result.name, f"{format_value(result.value)} {result.unit}", target, verdict))
    widths = [max(len(row[column]) for row in rows) for column in range(4)]
    lines = ["  ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)) for row in rows]
    lines.insert(1, "  ".join("-" * width for width in widths))
    return "\n".join(line.rstrip() for line in lines)


def print_results(title: str, results: Sequence[Result]) -> None:
    """Print a titled, dated table (used by each benchmark's ``__main__``)."""
    print(f"{title} — {datetime.now(UTC):%Y-%m-%d %H:%M} UTC")
    print(format_table(results))


def exit_code(results: Sequence[Result]) -> int:
    """1 if any figure missed its target, else 0 (what each benchmark's ``main`` returns)."""
    return 1 if any(r.passed is False for r in results) else 0
