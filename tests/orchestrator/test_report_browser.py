"""The report in headless Chromium (Debian's ``chromium``): every section and plot in the DOM, no script
error, no failed load (the page must not need the network), and a screenshot that is not blank."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from orchestrator.report import write_report
from tests.orchestrator.report_campaign import build_campaign
from tests.orchestrator.test_report import PLOTS, SECTIONS, parse

CHROMIUM = shutil.which("chromium")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium is not installed")
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--enable-logging=stderr",
    "--disable-quic",
    "--no-first-run",
    "--disable-component-update",
    "--disable-sync",
)
CHROMIUM_TIMEOUT_S = 120
LOG_ERRORS = ("Uncaught", "Failed to load resource", "net::ERR")


def chromium(report: Path, profile: Path, *args: str) -> subprocess.CompletedProcess[str]:
    assert CHROMIUM is not None
    return subprocess.run(
        [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args, report.as_uri()],
        capture_output=True,
        text=True,
        timeout=CHROMIUM_TIMEOUT_S,
        check=True,
    )


def check_in_browser(report: Path, tmp_path: Path, plots: tuple[str, ...]) -> None:
    dumped = chromium(report, tmp_path / "profile-dom", "--dump-dom")
    page = parse(dumped.stdout)
    assert set(SECTIONS) <= page.ids, set(SECTIONS) - page.ids
    assert set(plots) <= set(page.images), set(plots) - set(page.images)
    screenshot = tmp_path / "report.png"
    shot = chromium(
        report, tmp_path / "profile-shot", f"--screenshot={screenshot}", "--window-size=1280,2400"
    )
    for log in (dumped.stderr, shot.stderr):
        errors = [line for line in log.splitlines() if any(e in line for e in LOG_ERRORS)]
        assert errors == []
    pixels = imread(screenshot)[:, :, :3]
    assert pixels.shape[:2] == (2400, 1280)
    assert float(np.var(pixels)) > 0.01


def test_synthetic_campaign_report_in_chromium(tmp_path: Path) -> None:
    directory = tmp_path / "campaign"
    build_campaign(directory)
    check_in_browser(write_report(directory), tmp_path, PLOTS)


@pytest.mark.slow
def test_quick_dry_run_report_in_chromium(quick_dry_run: Path, tmp_path: Path) -> None:
    directory = tmp_path / "dry-run"
    shutil.copytree(quick_dry_run, directory)
    assert (directory / "calibration.json").is_file()
    report = write_report(directory)
    html = report.read_text(encoding="utf-8")
    assert "SIMULATION" in html and 'data-field="truth" data-value=' in html
    # quick.yaml records no long static hold: every plot but the Allan deviation, and the page says so.
    assert "no long static record" in html
    check_in_browser(report, tmp_path, tuple(p for p in PLOTS if p != "plot-allan"))
