"""The web console in headless Chromium (Debian's chromium and chromedriver, driven by Selenium): a quick
dry-run with ``--operator web`` completes by clicking ``#confirm-pose`` at each ``#prompt[data-pose]``,
the browser's console has no error, a prompt's screenshot is not blank, and the calibration is the
dry-run's own bytes (the console only reads)."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from orchestrator.journal import Journal
from tests.orchestrator.test_dryrun import CALIBRATION_DIGEST, calibration_digest
from tests.orchestrator.web_campaign import console_process

CHROMIUM = shutil.which("chromium")
CHROMEDRIVER = shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None or CHROMEDRIVER is None, reason="Debian chromium and chromium-driver are not installed"
)
# Needed on a closed network: nothing of Chromium's own may reach out.
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1280,1400",
)
CAMPAIGN_TIMEOUT_S = 240.0
POLL_S = 0.05


def _browser(profile: Path):  # type: ignore[no-untyped-def]
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={profile}"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(options=options, service=Service(executable_path=CHROMEDRIVER))


@pytest.mark.slow
def test_quick_dry_run_answered_in_chromium(tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By

    out = tmp_path / "campaign"
    args = ["dry-run", "--procedure", "quick", "--operator", "web", "--web", "127.0.0.1:0", "--out", str(out)]
    with console_process(args, tmp_path) as child:
        browser = _browser(tmp_path / "profile")
        try:
            browser.get(child.url)
            answered: list[str] = []
            screenshots: list[Path] = []
            deadline = time.monotonic() + CAMPAIGN_TIMEOUT_S
            while child.process.poll() is None and time.monotonic() < deadline:
                prompts = browser.find_elements(By.CSS_SELECTOR, "#prompt[data-pose]")
                prompt_id = prompts[0].get_attribute("data-prompt-id") if prompts else None
                if prompt_id is None or prompt_id in answered:
                    time.sleep(POLL_S)
                    continue
                screenshots.append(tmp_path / f"prompt-{len(answered)}.png")
                prompts[0].screenshot(str(screenshots[-1]))
                browser.find_element(By.ID, "confirm-pose").click()
                answered.append(prompt_id)
            assert child.wait(30.0) == 0, "".join(child.stderr_lines[-20:])
            ended = browser.find_element(By.ID, "ended")
            for _ in range(100):
                if ended.is_displayed():
                    break
                time.sleep(POLL_S)
            assert "complete" in ended.text
            assert browser.find_element(By.ID, "connection").text == "ended"
            log = browser.get_log("browser")
        finally:
            browser.quit()
    with Journal.open(out) as journal:
        prompts = [e.detail["prompt_id"] for e in journal.events() if e.kind == "prompt"]
    assert answered == prompts and len(prompts) >= 2
    assert [entry for entry in log if entry["level"] == "SEVERE"] == []
    for screenshot in screenshots:
        pixels = imread(screenshot)[:, :, :3]
        assert pixels.shape[0] > 200 and pixels.shape[1] > 300
        assert float(np.var(pixels)) > 0.01
    assert calibration_digest(out) == CALIBRATION_DIGEST["quick"]
