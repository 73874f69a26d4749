"""The console's state from a journal: progress as ``fogcal status`` counts it, the last prompt and its
answer (a wrong pose shown as such), the points' key figures, and a live console's trend of the last
hour (numpy scalars from the engine become JSON numbers)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import orjson

from drivers.chamber import ChamberState
from drivers.clock import NS_PER_S
from orchestrator.journal import Journal
from orchestrator.web.operator import WebOperator
from orchestrator.web.state import CampaignInfo, LiveState, journal_state
from procedures.measure.plan import build_plan
from procedures.measure.schema import builtin_procedure_path, load_procedure

PROCEDURE = load_procedure(builtin_procedure_path("quick"))
PLAN = build_plan(PROCEDURE)
META = {
    "procedure_sha256": "0" * 64,
    "station_sha256": "0" * 64,
    "procedure_name": PROCEDURE.name,
    "dry_run": True,
    "software_version": "test",
    "created_ns": 0,
}


def info(directory: Path) -> CampaignInfo:
    return CampaignInfo(directory, PROCEDURE.name, "test station", True)


def test_progress_prompts_and_points_come_from_the_journal(tmp_path: Path) -> None:
    with Journal.create(tmp_path, META) as journal:
        for step in PLAN[:3]:
            journal.mark_running(step.id, 1)
            journal.mark_done(step.id, 2, None)
        journal.log_event(3, "prompt", {"prompt_id": "p0/+X/pose#1", "pose": "+X", "reason": ""})
        journal.log_event(
            4,
            "response",
            {"prompt_id": "p0/+X/pose#1", "response": "done", "pose_detected": "-Y", "accepted": False},
        )
        point = {
            "setpoint_c": 10.0,
            "imu_temperature_c": 12.5,
            "gyro": {"bias_dph": [1.0, 2.0, 3.0], "scale_factor_ppm": [4.0, 5.0, 6.0]},
            "accel": {"bias_ug": [7.0, 8.0, 9.0]},
            "quality": {
                "pass": False,
                "checks": {"gyro_residual_chi2": {"pass": False}, "x": {"pass": True}},
            },
        }
        journal.record_point(0, point, 5)
        state = journal_state(info(tmp_path), PLAN, journal)
    assert state["progress"]["text"] == f"3 of {len(PLAN)} steps"
    assert state["progress"]["next_step"] == PLAN[3].id
    assert state["prompt"]["answer"] == {"response": "done", "pose_detected": "-Y", "accepted": False}
    assert state["points"] == [
        {
            "index": 0,
            "setpoint_c": 10.0,
            "imu_temperature_c": 12.5,
            "pass": False,
            "failed": ["gyro_residual_chi2"],
            "gyro_bias_dph": [1.0, 2.0, 3.0],
            "gyro_scale_factor_ppm": [4.0, 5.0, 6.0],
            "accel_bias_ug": [7.0, 8.0, 9.0],
        }
    ]
    assert state["final"] is False and state["report"] is None


def test_a_live_state_keeps_the_last_hour_and_counts_changes(tmp_path: Path) -> None:
    with Journal.create(tmp_path, META) as journal:
        live = LiveState(info(tmp_path), PLAN, journal, operator=WebOperator())
        before = live.version
        for second in range(0, 7200 + 1, 10):
            live.on_chamber(
                ChamberState(20.0 + second / 7200, 20.0, "auto", 0, second * NS_PER_S), np.float64(21.5)
            )
        assert live.version == before + 721
        state = orjson.loads(orjson.dumps(live.snapshot()))
    trend = state["trend"]
    assert trend["t_s"][0] == -3600.0 and trend["t_s"][-1] == 0.0 and len(trend["t_s"]) == 361
    assert trend["imu_c"][-1] == 21.5 and trend["rate_dps"][-1] is None
    assert state["imu"] == {"temperature_c": 21.5}
    assert state["chamber"]["air_c"] == 21.0
