"""``fogcal dry-run --imu-layout NAME`` and ``fogcal simulate --imu-layout NAME``: the simulated IMU
sends the vendor layouts (issue 14 item 3) at the truth's ``rate_hz`` through a pty, and the quick
campaign on each recovers its truth within 4σ.

The quick procedure, not the default one: a default dry-run is ~4 min of wall time on a loaded CI
machine per layout (about 1.5 min of CPU), the quick one about a third of that, and it runs every
step kind (soak, flips, rates, statics, the fit and the model) through the layout's decoder."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.station import load_station
from orchestrator.campaign_dir import CampaignDir
from orchestrator.simlab import run_dry_campaign
from simulators.truth import default_truth
from tests.orchestrator.campaigns import run_fogcal
from tests.orchestrator.simulate_process import start_simulate
from tests.orchestrator.truth_scores import assert_within_truth

VENDOR_LAYOUTS = ["mostatech", "bewis_bw_imu720"]


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("layout", VENDOR_LAYOUTS)
def test_quick_dry_run_on_a_vendor_layout_recovers_its_truth(tmp_path: Path, layout: str) -> None:
    out = tmp_path / "campaign"
    run_dry_campaign(out, procedure="quick", imu_layout=layout)
    station = load_station(CampaignDir(out).station)
    assert station.imu.frame_layout == layout
    # The truth's rate, not the vendor's (MostaTech sends 4000 Hz).
    assert station.imu.rate_hz == default_truth().imu.rate_hz == 200.0
    assert_within_truth(out)


def test_simulate_sends_the_chosen_layout(tmp_path: Path) -> None:
    sim = start_simulate(tmp_path, speed=4.0, imu_layout="bewis_bw_imu720")
    try:
        assert sim.station["imu"]["frame_layout"] == "bewis_bw_imu720"
        done = run_fogcal("imu", "--station", str(sim.station_path), "stream", "--seconds", "4")
    finally:
        assert sim.stop() == 0, sim.stderr()
    assert done.returncode == 0, done.stdout + done.stderr
    last = done.stdout.strip().splitlines()[-1]
    assert "rejected 0, lost 0" in last and last.endswith("invalid 0"), last
    frames_per_s = float(last.split("(")[1].split(" frames/s")[0])
    assert frames_per_s == pytest.approx(200.0, rel=0.1), last
