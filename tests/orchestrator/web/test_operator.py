"""The ``web`` operator: found as the other operators are (the station's ``operator.kind``, entry point
``fogcal.operators``), its section checked to the line, and a prompt that waits for its confirm."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from drivers.clock import VirtualClock
from drivers.operator import PoseRequest
from drivers.station import load_station
from orchestrator.cli import main
from orchestrator.commands import build_devices
from orchestrator.web.operator import WebOperator

STATION = Path(__file__).parents[1] / "stations" / "fogcal_table_v1.yaml"
WEB_OPERATOR = "operator:\n  kind: web\n  name: A. Operator\n"


def web_station(tmp_path: Path, section: str) -> Path:
    text = STATION.read_text(encoding="utf-8")
    head = text[: text.index("operator:\n")]
    tail = text[text.index("\n\n", text.index("operator:\n")) :]
    path = tmp_path / "station.yaml"
    path.write_text(head + section + tail, encoding="utf-8")
    return path


def test_a_station_s_web_operator_is_built_from_its_entry_point(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    station = load_station(web_station(tmp_path, WEB_OPERATOR))
    devices = build_devices(station, VirtualClock(0))
    assert isinstance(devices.devices.operator, WebOperator)
    assert devices.devices.operator.operator_name == "A. Operator"


def test_a_web_operator_section_with_a_stray_key_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = web_station(tmp_path, WEB_OPERATOR + "  port: 8470\n")
    assert main(["check", "--procedure", "quick", "--station", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    line = path.read_text().splitlines().index("  port: 8470") + 1
    assert len(err) == 1 and err[0].startswith(f"fogcal: {path}:{line}: operator.port:"), err


async def test_a_prompt_waits_for_its_own_confirm() -> None:
    operator = WebOperator()
    changes: list[str | None] = []
    operator.on_change(lambda: changes.append(operator.pending and operator.pending.prompt_id))
    request = PoseRequest("p0/+X/pose#1", "+X", 0, 10.0, None)
    answer = asyncio.ensure_future(operator.request_pose(request))
    await asyncio.sleep(0)
    assert operator.pending == request and not answer.done()
    assert not operator.confirm("p0/+Y/pose#1")
    assert operator.confirm("p0/+X/pose#1")
    assert (await answer).response == "done"
    assert operator.pending is None and not operator.confirm("p0/+X/pose#1")
    assert changes == ["p0/+X/pose#1", None]
