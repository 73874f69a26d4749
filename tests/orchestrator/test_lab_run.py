"""A lab run with no person (issue 4): ``fogcal run --station`` against a separate ``fogcal simulate``
process, with the station file it printed (its fixture as the operator, its clock speed), completes
``quick.yaml`` end to end.

Real time is scaled by SPEED, the highest speed at which the real-time pipeline keeps up on a loaded
2-core machine: the IMU's 8 kB/s becomes 400 kB/s and a pty holds ~20 kB, 50 ms at this speed. A frame
lost to a longer stall is counted and its segment measured again, so the run does not depend on timing
luck. To keep the wall time down the simulated IMU settles thermally within minutes (time constant 120 s
instead of 1500 s): every soak then ends on the procedure's floors, and quick's three points take 2.3 h
of lab time (some 3 min of wall time) instead of 5.3 h.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
from pathlib import Path

import pytest

from orchestrator.mcapio import read_channel
from procedures.measure.plan import build_plan
from procedures.measure.schema import builtin_procedure_path, load_procedure
from simulators.truth import parse_truth
from simulators.world import World
from tests.orchestrator.simulate_process import fogcal, running_simulate
from tests.orchestrator.truth_scores import assert_within, z_scores

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

SPEED = 50.0
FAST_SETTLING_IMU = "thermal: {time_constant_s: 120.0}\n"
RUN_TIMEOUT_S = 900.0
EXIT_OK, EXIT_QUALITY = 0, 4


def test_quick_campaign_runs_against_a_separate_simulate_process(tmp_path: Path) -> None:
    truth_path = tmp_path / "truth.yaml"
    truth_path.write_text(FAST_SETTLING_IMU)
    campaign = tmp_path / "campaign"
    with running_simulate(tmp_path / "simulate", speed=SPEED, seed=11, truth=truth_path) as sim:
        assert sim.station["operator"]["kind"] == "fixture" and sim.station["clock_speed"] == SPEED
        run = subprocess.run(
            fogcal("run", "--station", str(sim.station_path), "--procedure", "quick", "--out", str(campaign)),
            capture_output=True,
            text=True,
            timeout=RUN_TIMEOUT_S,
            check=False,
        )
    assert sim.process.returncode == 0, sim.stderr()
    assert run.returncode in (EXIT_OK, EXIT_QUALITY), run.stderr[-3000:]

    procedure = load_procedure(builtin_procedure_path("quick"))
    plan = build_plan(procedure)
    with sqlite3.connect(campaign / "journal.sqlite") as journal:
        done = {row[0] for row in journal.execute("SELECT step_id FROM steps WHERE state = 'done'")}
    assert done >= {step.id for step in plan}

    # Every segment kept met the loss limit; a lossy one was set aside and measured again.
    measured = {s.id for s in plan if s.kind in {"rate", "static"}}
    kept = {}
    for path in (campaign / "data").glob("*.mcap"):
        for _, record in read_channel(path, "/campaign/segment"):
            kept[record["segment_id"]] = record
    assert measured <= set(kept)
    for segment_id in measured:
        record = kept[segment_id]
        expected = record["frames"] + record["lost"] + record["rejected"]
        assert record["frames"] > 0
        assert (record["lost"] + record["rejected"]) / expected <= procedure.max_loss_fraction, record

    # The numbers come from the real-time pipeline (sample times fitted from arrival times, the table's
    # device time mapped onto the host clock): they must still be the simulated IMU's own.
    calibration = json.loads((campaign / "calibration.json").read_text())
    assert [p["setpoint_c"] for p in calibration["points"]] == [10.0, 20.0, 30.0]
    world = World(parse_truth(FAST_SETTLING_IMU, name=str(truth_path)), 11, 0)
    scores = z_scores(calibration["points"], lambda point: world.truth_at(point["imu_temperature_c"]))
    assert_within(scores, limit=5.0, min_count=60)  # some thirty coefficients per point
