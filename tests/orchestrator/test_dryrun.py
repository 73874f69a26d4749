"""``fogcal dry-run`` end to end (issue 4 acceptance): the campaign completes, its coefficients agree
with the simulator's truth within 4σ, every file is complete, and the same seed gives the same bytes.

The default procedure runs once here (the only default dry-run of the test suite); the rest is
``quick.yaml``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from drivers.errors import ExitCode
from orchestrator.campaign_dir import CampaignDir
from orchestrator.simlab import run_dry_campaign
from tests.orchestrator.campaigns import calibration, check_data_dir, run_fogcal
from tests.orchestrator.test_calibration_schema import SCHEMA_PATH
from tests.orchestrator.truth_scores import assert_within, campaign_z_scores

pytestmark = pytest.mark.slow

# sha256 of the calibration.json of `fogcal dry-run [--procedure quick]` (seed 1) since the fitter
# measures its own noise and corrects the thermal rate (issue 13), with the software version and the
# procedure file's sha256 blanked: a renovation must leave every other byte as it was.
CALIBRATION_DIGEST = {
    "quick": "c6961d6922a254d50102187a5b2f11d9cea0ae101c69a8ac1afa06c8c4cbf95c",
    "full_temperature_tripartite": "ad061adf33a54571b04316b342fb59bedc01fbba18b8a85901b96a8d3f681154",
}


def calibration_digest(directory: Path) -> str:
    """The digest of a dry-run's calibration.json, blind to the software version and to the procedure
    file's own bytes (a comment edited in it changes its sha256), which must be the campaign's copy's."""
    files = CampaignDir(directory)
    text = files.calibration.read_text(encoding="utf-8")
    data = json.loads(text)
    assert data["procedure"]["sha256"] == hashlib.sha256(files.procedure.read_bytes()).hexdigest()
    for value in (data["software_version"], data["procedure"]["sha256"]):
        text = text.replace(f'"{value}"', '""')
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def assert_complete(directory: Path, points: int, poses: set[str]) -> dict[str, Any]:
    cal = calibration(directory)
    assert [p["index"] for p in cal["points"]] == list(range(points))
    records = check_data_dir(directory)
    assert {r["pose"] for r in records if r["kind"] in {"rate", "static"}} == poses
    for name in ("journal.sqlite", "procedure.yaml", "station.yaml", "truth.yaml", "truth_at_points.json"):
        assert (directory / name).is_file(), name
    return cal


@pytest.mark.timeout(1800)
def test_quick_dry_run_is_accurate_and_reproducible(
    quick_dry_run: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    # The session's shared `fogcal dry-run --procedure quick` (seed 1), through the CLI.
    reference = quick_dry_run
    assert_complete(reference, 3, {"+X", "+Y", "+Z", "-Z"})
    assert_within(campaign_z_scores(reference), min_count=50)
    assert calibration_digest(reference) == CALIBRATION_DIGEST["quick"]
    status = run_fogcal("status", reference, timeout_s=60)
    assert status.returncode == 0 and "complete" in status.stdout

    # Again, in process this time: the same seed gives the same calibration.json, byte for byte.
    again = tmp_path_factory.mktemp("quick-again") / "campaign"
    assert run_dry_campaign(again, procedure="quick", seed=1).exit_code == ExitCode.OK
    assert (again / "calibration.json").read_bytes() == (reference / "calibration.json").read_bytes()
    assert (again / "truth_at_points.json").read_bytes() == (reference / "truth_at_points.json").read_bytes()


@pytest.mark.timeout(3600)
def test_default_dry_run(tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    done = run_fogcal("dry-run", "--out", out)
    assert done.returncode == ExitCode.OK, done.stderr
    cal = assert_complete(out, 5, {"+X", "+Y", "+Z", "-Z"})
    assert [p["setpoint_c"] for p in cal["points"]] == [-10.0, 5.0, 20.0, 30.0, 40.0]
    assert cal["procedure"]["name"] == "full_temperature_tripartite"
    assert calibration_digest(out) == CALIBRATION_DIGEST["full_temperature_tripartite"]
    assert_within(campaign_z_scores(out), min_count=50)
    # What a user's firmware pipeline checks: the file against the published schema.
    jsonschema.validate(cal, json.loads(SCHEMA_PATH.read_text(encoding="utf-8")))
