"""The report's lab time by part and its adaptive soak decisions, from journal rows."""

from __future__ import annotations

import pytest

from orchestrator.journal import Event, StepRow
from orchestrator.report.labtime import OTHER, lab_time_rows, soak_decision_rows

MIN_NS = 60_000_000_000


def step(step_id: str, start_min: float, end_min: float, point: int | None = 0) -> StepRow:
    return StepRow(step_id, point, "done", 1, round(start_min * MIN_NS), round(end_min * MIN_NS), None)


def test_lab_time_splits_the_span_into_its_parts() -> None:
    steps = [
        step("warmup", 0, 30, None),
        step("p0/soak", 30, 120),
        step("p0/+X/pose", 120, 135),  # a flip: it prompted
        step("p0/+X/rate+10/1", 135, 140),
        step("p0/+X/static/000", 140, 142),
        step("p0/+Y/pose", 142, 143),  # no flip: the fixture was already there
        step("p0/+Y/rate+10/1/pose-check-1", 143, 144),
        step("p0/fit", 144, 144),
    ]
    events = [
        Event(round(70 * MIN_NS), "soak", {"point": 0, "phase": "start"}),
        Event(round(121 * MIN_NS), "prompt", {"pose": "+X"}),
    ]
    rows = {r.part: r for r in lab_time_rows(steps, events, (0, round(150 * MIN_NS)))}
    assert rows["ramps"].hours == pytest.approx(40 / 60)
    assert rows["soaks"].hours == pytest.approx((30 + 50) / 60)
    assert rows["flips"].hours == pytest.approx(15 / 60)
    assert rows["measurement"].hours == pytest.approx(7 / 60)
    assert rows[OTHER].hours == pytest.approx((150 - 40 - 80 - 15 - 7) / 60)
    assert sum(r.fraction for r in rows.values()) == pytest.approx(1.0)
    assert lab_time_rows(steps, events, None) == []


def test_each_adaptive_decision_is_a_row_and_a_fallback_is_named() -> None:
    events = [
        Event(0, "soak", {"point": 0, "phase": "start"}),
        Event(
            1,
            "soak",
            {
                "point": 0,
                "what": "soak",
                "phase": "decision",
                "elapsed_s": 600.0,
                "mode": "adaptive",
                "fit": {"taus_s": [1500.0], "rate_c_per_min": -0.01, "remaining_c": -0.25},
                "bias_from_rate_dph": 0.02,
                "bias_from_change_dph": None,
                "bias_allowed_dph": 0.04,
                "reference": "test",
                "fallback": None,
            },
        ),
        Event(
            2,
            "soak",
            {
                "point": 0,
                "what": "restabilise",
                "pose": "+X",
                "phase": "decision",
                "elapsed_s": 900.0,
                "mode": "fixed (fallback)",
                "fit": None,
                "bias_allowed_dph": 0.04,
                "fallback": "poor fit",
            },
        ),
    ]
    rows = soak_decision_rows(events)
    assert [r["where"] for r in rows] == ["point 0 soak", "point 0, after the flip to +X"]
    assert (rows[0]["taus"], rows[0]["rate"], rows[0]["bias_rate"]) == ("25.0", "-0.0100", "0.020")
    assert rows[1]["fallback"] == "poor fit" and rows[1]["rate"] == "—"
