"""``fogcal dry-run --imus 2``: several units on one fixture (issue 15 item 1). One quick campaign whose
second unit loses its serial link in the last point: the first unit completes, its calibration the
one-unit campaign's byte for byte, the run exits 4 naming the second, and ``fogcal resume DIR --unit``
measures what the second missed; each unit is within 4σ of its own truth, in its own directory."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from drivers.errors import ExitCode
from drivers.station import load_station
from orchestrator.campaign_dir import SUMMARY_FORMAT, CampaignDir
from orchestrator.simlab import LabFaults, ScheduledFault, run_dry_campaign
from tests.orchestrator.campaigns import calibration, check_data_dir, run_fogcal
from tests.orchestrator.test_dryrun import CALIBRATION_DIGEST, calibration_digest
from tests.orchestrator.truth_scores import assert_within, campaign_z_scores

pytestmark = pytest.mark.slow

SERIALS = ("SIM-0001", "SIM-0002")
# The second unit's cable is pulled 5 s into the first rate segment of the last point.
CUT = ScheduledFault("p2/+X/rate+30/1", 5.0, "imu_link_cut", 1)


@pytest.mark.timeout(900)
def test_two_units_one_fails_and_is_resumed_on_its_own(tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    outcome = run_dry_campaign(out, procedure="quick", imus=2, faults=LabFaults(scheduled=(CUT,)))
    assert outcome.exit_code == ExitCode.QUALITY_FAILED
    assert [f.split(" failed: ")[0] for f in outcome.failures] == ["unit SIM-0002"]
    assert "no frames from its link in p2/+X/rate+30/1" in outcome.failures[0]
    assert f"fogcal resume {out} --unit SIM-0002" in outcome.failures[0]
    files = CampaignDir(out)
    assert not files.calibration.exists() and not files.data.exists()
    assert [u.serial_number for u in load_station(files.station).units] == list(SERIALS)
    truth = yaml.safe_load(files.truth.read_text())
    assert [u["imu"]["serial"] for u in truth["units"]] == list(SERIALS)
    summary = json.loads(files.summary.read_text())
    assert [(u["serial"], u["status"]) for u in summary["units"]] == [
        (SERIALS[0], "completed"),
        (SERIALS[1], "failed"),
    ]
    first = out / "units" / SERIALS[0]
    # The first unit is the one-unit campaign's: same seed, same truth, same bytes.
    assert calibration_digest(first) == CALIBRATION_DIGEST["quick"]
    assert not (out / "units" / SERIALS[1] / "calibration.json").exists()

    resumed = run_fogcal("resume", out, "--unit", SERIALS[1], timeout_s=600)
    assert resumed.returncode == ExitCode.OK, resumed.stderr
    cals = []
    for serial in SERIALS:
        unit = out / "units" / serial
        for name in ("journal.sqlite", "procedure.yaml", "station.yaml", "truth.yaml", "report.html"):
            assert (unit / name).is_file(), f"{serial}: {name}"
        assert load_station(unit / "station.yaml").imu.serial_number == serial
        assert yaml.safe_load((unit / "truth.yaml").read_text())["imu"]["serial"] == serial
        records = check_data_dir(unit)
        assert {r["pose"] for r in records if r["kind"] in {"rate", "static"}} == {"+X", "+Y", "+Z", "-Z"}
        assert_within(campaign_z_scores(unit), min_count=50)
        cals.append(calibration(unit))
    # Own truth: the lever arms (their places on the fixture) differ, and each is found.
    lever = [c["points"][0]["lever_arm_m"] for c in cals]
    assert abs(lever[0][0] - lever[1][0]) > 0.05
    assert cals[0]["campaign"]["start_ns"] == cals[1]["campaign"]["start_ns"]
    assert cals[1]["campaign"]["end_ns"] > cals[0]["campaign"]["end_ns"]

    summary = json.loads(files.summary.read_text())
    assert summary["format"] == SUMMARY_FORMAT
    assert [(u["serial"], u["status"], u["directory"]) for u in summary["units"]] == [
        (s, "completed", f"units/{s}") for s in SERIALS
    ]
    span_h = (cals[1]["campaign"]["end_ns"] - cals[0]["campaign"]["start_ns"]) / 3.6e12
    assert summary["lab_hours"] == pytest.approx(span_h)
    assert summary["lab_hours_per_unit"] == pytest.approx(span_h / 2)
    page = files.report.read_text()
    for serial in SERIALS:
        assert f'href="units/{serial}/report.html"' in page
