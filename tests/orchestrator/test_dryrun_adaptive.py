"""An adaptive-soak dry-run (issue 15): each wait's decision is journaled with its predictions, the
soaks end sooner than the fixed criterion's on the same seed, and the truth is still recovered."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from drivers.errors import ExitCode
from orchestrator.journal import Journal
from orchestrator.simlab import run_dry_campaign
from procedures.measure.schema import builtin_procedure_path
from tests.orchestrator.truth_scores import assert_within, campaign_z_scores

pytestmark = pytest.mark.slow


def soak_minutes(directory: Path) -> float:
    with Journal.open(directory) as journal:
        rows = [s for s in journal.steps() if s.step_id.endswith("/soak") and s.state == "done"]
    assert rows
    return sum((s.ended_ns or 0) - (s.started_ns or 0) for s in rows) / 60e9


@pytest.mark.timeout(900)
def test_adaptive_quick_dry_run_logs_decisions_and_soaks_shorter(quick_dry_run: Path, tmp_path: Path) -> None:
    data = yaml.safe_load(builtin_procedure_path("quick").read_text(encoding="utf-8"))
    data["soak"]["mode"] = data["restabilise"]["mode"] = "adaptive"
    procedure = tmp_path / "quick_adaptive.yaml"
    procedure.write_text(yaml.safe_dump(data), encoding="utf-8")
    out = tmp_path / "campaign"
    assert run_dry_campaign(out, procedure=procedure, seed=1).exit_code == ExitCode.OK

    with Journal.open(out) as journal:
        events = journal.events()
        flips = sum(1 for e in events if e.kind == "prompt")
    decisions = [e.detail for e in events if e.kind == "soak" and e.detail.get("phase") == "decision"]
    assert [d["point"] for d in decisions if d["what"] == "soak"] == [0, 1, 2]
    assert sum(1 for d in decisions if d["what"] == "restabilise") == flips
    for decision in decisions:
        if decision["fallback"] is None:
            fit = decision["fit"]
            assert fit["good"] and 1 <= len(fit["taus_s"]) <= 2
            assert decision["bias_from_rate_dph"] <= decision["bias_allowed_dph"]
    assert any(d["fallback"] is None for d in decisions)

    assert soak_minutes(out) < soak_minutes(quick_dry_run)
    assert_within(campaign_z_scores(out), min_count=50)
