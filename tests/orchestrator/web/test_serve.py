"""``fogcal serve DIR`` beside the process that runs the campaign: the same step count as ``fogcal
status``; the running campaign's own console stops it; bad ``--web`` values and a port in use are one
line and exit 2, before anything is written."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from orchestrator.campaign_dir import CampaignDir
from orchestrator.cli import main
from tests.orchestrator.web_campaign import console_process

STATE_TIMEOUT_S = 60.0


def get_state(url: str) -> dict:  # type: ignore[type-arg]
    with urllib.request.urlopen(url + "api/state", timeout=10) as reply:
        state: dict = json.load(reply)  # type: ignore[type-arg]
    return state


def post(url: str, path: str) -> int:
    request = urllib.request.Request(url + path, method="POST", headers={"X-Fogcal-Control": "1"})
    with urllib.request.urlopen(request, timeout=10) as reply:
        status: int = reply.status
    return status


def status_steps(directory: Path) -> tuple[int, int]:
    done = subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", "status", str(directory)],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    match = re.search(r"steps done: (\d+) of (\d+)", done.stdout)
    assert match, done.stdout
    return int(match.group(1)), int(match.group(2))


def test_serve_shows_the_step_count_of_status_on_a_running_campaign(tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    run = ["dry-run", "--procedure", "quick", "--operator", "web", "--web", "127.0.0.1:0", "--out", str(out)]
    with console_process(run, tmp_path) as campaign:
        # The campaign waits at its first flip, with the virtual clock stopped: a fixed point to compare.
        url = campaign.url
        for _ in range(int(STATE_TIMEOUT_S / 0.1)):
            live = get_state(url)
            if live["prompt"] is not None and live["prompt"]["awaiting"]:
                break
            assert campaign.process.poll() is None, "".join(campaign.stderr_lines)
            time.sleep(0.1)
        else:
            pytest.fail("no prompt awaited")
        with console_process(["serve", str(out), "--web", "127.0.0.1:0"], tmp_path) as served:
            state = get_state(served.url)
            steps = status_steps(out)
            assert (state["progress"]["done"], state["progress"]["total"]) == steps
            assert state["progress"]["done"] == live["progress"]["done"] > 0
            assert state["prompt"]["id"] == live["prompt"]["id"]
            assert state["control"] == {"live": False, "can_control": False}
            with pytest.raises(urllib.error.HTTPError) as refused:
                post(served.url, "api/stop")
            assert refused.value.code == 403
            served.process.terminate()
            assert served.wait(30) == 0
        assert not CampaignDir(out).web_token.exists()
        assert post(url, "api/stop") == 200
        assert campaign.wait(60) == 3
    assert "Resume with: fogcal resume" in "".join(campaign.stderr_lines)


@pytest.mark.parametrize("value", ["nonsense", "host:80", "127.0.0.1:70000", "127.0.0.1:", ":80x"])
def test_a_bad_web_value_is_one_line_and_exit_2(
    value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "campaign"
    assert main(["dry-run", "--procedure", "quick", "--web", value, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"fogcal: --web {value!r}: expected [HOST:]PORT"), err
    assert not out.exists()


def test_a_port_in_use_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "campaign"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["dry-run", "--procedure", "quick", "--web", str(port), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--web 127.0.0.1:{port}: cannot listen there" in err[0], err
    assert not out.exists()
