"""Fault plans: windows, reproducible random drops, precedence."""

from __future__ import annotations

import pytest

from simulators.faults import FaultDecision, FaultPlan, FaultWindow


def outcomes(plan: FaultPlan, times: range) -> list[str]:
    return [plan.decide(t).outcome for t in times]


def test_same_seed_same_drops_and_the_fraction_is_honoured() -> None:
    first = outcomes(FaultPlan(seed=3).drop_replies(0.3), range(2000))
    assert first == outcomes(FaultPlan(seed=3).drop_replies(0.3), range(2000))
    assert first != outcomes(FaultPlan(seed=4).drop_replies(0.3), range(2000))
    assert 0.25 < first.count("drop") / 2000 < 0.35


def test_windows_and_precedence() -> None:
    plan = FaultPlan().delay_replies(0.5, start_ns=10, end_ns=20).exception_replies(6, start_ns=15, end_ns=30)
    plan.disconnect(40, 50).mute(100)
    assert plan.decide(5).outcome == "answer"
    assert plan.decide(12) == FaultDecision("answer", 0.5, None)
    assert (plan.decide(16).outcome, plan.decide(16).delay_s, plan.decide(16).exception_code) == (
        "exception",
        0.5,
        6,
    )
    assert plan.decide(45).outcome == "disconnect"
    assert plan.silent_at(45) and not plan.silent_at(50) and plan.silent_at(10**18)
    assert plan.decide(60).outcome == "answer"
    assert plan.decide(100).outcome == "mute"
    plan.clear()
    assert plan.decide(100).outcome == "answer"
    assert plan.counters.disconnects == 1 and plan.counters.muted == 1


def test_function_specific_faults() -> None:
    plan = FaultPlan().drop_replies(1.0, functions={6, 16})
    assert plan.decide(0, 16).outcome == "drop"
    assert plan.decide(0, 3).outcome == "answer"


def test_window_is_half_open() -> None:
    window = FaultWindow(10, 20)
    assert [window.contains(t) for t in (9, 10, 19, 20)] == [False, True, True, False]
    assert FaultWindow().contains(-(10**18))


def test_bad_plans_are_rejected() -> None:
    with pytest.raises(ValueError, match=r"0\.\.1"):
        FaultPlan().drop_replies(1.5)
    with pytest.raises(ValueError, match="end_ns > start_ns"):
        FaultPlan().disconnect(5, 5)
    with pytest.raises(ValueError, match=r"1\.\.255"):
        FaultPlan().exception_replies(0)
