"""The campaign directory object: it alone names the files of a campaign directory, and writes them
durably."""

from __future__ import annotations

import ast
import json
import math
from pathlib import Path

import numpy as np
import pytest

from orchestrator.campaign_dir import (
    CampaignDir,
    is_segment_file,
    move_aside,
    segment_path,
    to_strict_json,
    write_atomic,
)

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("orchestrator", "drivers", "procedures", "simulators")
OWNER = ROOT / "orchestrator" / "campaign_dir.py"


def campaign_names() -> tuple[set[str], set[str]]:
    """The file names and the folder names of a campaign directory, read off the object itself."""
    files = CampaignDir(Path("/campaign"))
    paths = [
        getattr(files, name) for name in dir(CampaignDir) if isinstance(getattr(CampaignDir, name), property)
    ]
    file_names = {p.name for p in paths if p.suffix}
    folder_names = {p.name for p in paths if not p.suffix}
    return file_names, folder_names


def test_the_object_names_every_documented_file() -> None:
    file_names, folder_names = campaign_names()
    assert file_names == {
        "journal.sqlite",
        "procedure.yaml",
        "station.yaml",
        "fogcal.log",
        "calibration.json",
        "report.html",
        "truth.yaml",
        "truth_at_points.json",
        "summary.json",
        "web.token",
    }
    assert folder_names == {"data", "incomplete", "superseded", "units"}
    documented = (ROOT / "docs" / "campaign-directory.md").read_text(encoding="utf-8")
    for name in file_names | folder_names:
        assert name in documented, name


def _spellings(source: str, file_names: set[str], folder_names: set[str]) -> list[tuple[int, str]]:
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Constant) and node.value in file_names:
            found.append((node.lineno, node.value))
        # A folder name is only a path when it is joined onto one.
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
            operand = node.right
            if isinstance(operand, ast.Constant) and operand.value in folder_names:
                found.append((node.lineno, operand.value))
    return found


def test_no_other_module_spells_a_file_name_of_the_campaign_directory() -> None:
    file_names, folder_names = campaign_names()
    found = [
        f"{path.relative_to(ROOT)}:{line}: {name!r}"
        for package in PACKAGES
        for path in sorted((ROOT / package).rglob("*.py"))
        if path != OWNER
        for line, name in _spellings(path.read_text(encoding="utf-8"), file_names, folder_names)
    ]
    assert not found, "\n".join(found)


def test_the_scan_finds_a_spelled_name() -> None:
    file_names, folder_names = campaign_names()
    source = 'path = root / "data"\nother = root / "calibration.json"\nkey = {"data": 1}\n'
    assert _spellings(source, file_names, folder_names) == [(1, "data"), (2, "calibration.json")]


def test_segment_files_are_named_from_their_ids() -> None:
    files = CampaignDir(Path("/c"))
    assert files.segment("p0/+X/rate+10/1") == Path("/c/data/p0_+X_rate+10_1.mcap")
    assert segment_path(files.data, "p0/soak") == files.segment("p0/soak")
    assert is_segment_file(files.segment("p0/soak"))
    assert is_segment_file(Path("/c/data/p0_soak.mcap.part"))
    assert not is_segment_file(Path("/c/data/notes.txt"))


def test_write_atomic_replaces_the_whole_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "calibration.json"
    target.write_text("old", encoding="utf-8")
    write_atomic(target, "new text")
    assert target.read_text(encoding="utf-8") == "new text"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibration.json"]


def test_move_aside_never_overwrites(tmp_path: Path) -> None:
    for _ in range(3):
        (tmp_path / "s.mcap.part").write_bytes(b"x")
        move_aside(tmp_path / "s.mcap.part", "incomplete")
    assert sorted(p.name for p in (tmp_path / "incomplete").iterdir()) == [
        "s.1.mcap.part",
        "s.2.mcap.part",
        "s.mcap.part",
    ]


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, np.float32(math.nan)])
def test_strict_json_writes_non_finite_numbers_as_null(value: float) -> None:
    assert json.loads(to_strict_json({"x": value, "a": np.array([1.5, value])})) == {
        "x": None,
        "a": [1.5, None],
    }


def test_strict_json_floats_read_back_exactly() -> None:
    value = np.float32(0.1)
    assert json.loads(to_strict_json([value]))[0] == float(value)
