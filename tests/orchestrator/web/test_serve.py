"""``fogcal serve DIR`` beside the process that runs the campaign: the same step count as ``fogcal
status``; the running campaign's own console pauses, resumes and stops it; bad ``--web`` values and a
port in use are one line and exit 2, before anything is written."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from pathlib import Path

import pytest

from orchestrator.campaign_dir import CampaignDir
from orchestrator.cli import main
from orchestrator.journal import Journal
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


def test_serve_agrees_with_status_and_the_live_console_pauses_resumes_stops(tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    run = ["dry-run", "--procedure", "quick", "--operator", "web", "--web", "127.0.0.1:0", "--out", str(out)]
    with console_process(run, tmp_path) as campaign:
        # The campaign waits at its first flip, with the virtual clock stopped: a fixed point to compare.
        url = campaign.url
        live = wait_for(url, lambda s: s["prompt"] is not None and s["prompt"]["awaiting"])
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
        # Pause: asked for at the prompt, it takes effect at the engine's next wait, after the flip.
        prompt_id = live["prompt"]["id"]
        assert post(url, "api/pause") == 200
        assert post(url, f"api/prompts/{urllib.parse.quote(prompt_id, safe='')}/confirm") == 200
        paused = wait_for(url, lambda s: s["control"]["paused"] is not None)
        assert paused["control"]["paused"] == "paused at the web console"
        # Resume goes on in this process: the interrupted flip is asked for again.
        assert post(url, "api/resume") == 200
        again = wait_for(url, lambda s: s["prompt"] is not None and s["prompt"]["awaiting"])
        assert again["prompt"]["pose"] == live["prompt"]["pose"]
        assert post(url, "api/stop") == 200
        assert campaign.wait(60) == 3
    assert "Resume with: fogcal resume" in "".join(campaign.stderr_lines)
    with Journal.open(out) as journal:
        messages = [e.detail.get("message", "") for e in journal.events() if e.kind == "info"]
    assert "continued in the web console after a pause: paused at the web console" in messages


def wait_for(url: str, condition: Callable[[dict], bool]) -> dict:  # type: ignore[type-arg]
    deadline = time.monotonic() + STATE_TIMEOUT_S
    while time.monotonic() < deadline:
        state = get_state(url)
        if condition(state):
            return state
        time.sleep(0.1)
    pytest.fail("the console's state never met the condition")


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
