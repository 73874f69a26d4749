"""``fogcal fit DIR``: a campaign refitted from ``DIR/data/*.mcap`` alone, against the engine's own result."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.errors import ExitCode
from orchestrator.campaign_dir import segment_path
from orchestrator.cli import main
from orchestrator.mcapio import read_campaign_segments
from orchestrator.refit import refit_directory
from procedures.model.calibration_json import Calibration

COEFFICIENTS = {
    "gyro": ("bias_dph", "scale_factor_ppm", "misalignment_urad", "asymmetry_ppm", "nonlinearity_ppm"),
    "accel": ("bias_ug", "scale_factor_ppm", "misalignment_urad"),
}


def as_array(value: Any) -> np.ndarray:
    return np.array(value, dtype=np.float64)


def load(path: Path) -> dict[str, Any]:
    result: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    return result


@pytest.fixture(scope="module")
def refitted(quick_dry_run: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    """The engine's calibration.json and a copy of the campaign refitted by ``fogcal fit``."""
    copy = tmp_path_factory.mktemp("refit") / "campaign"
    shutil.copytree(quick_dry_run, copy)
    (copy / "calibration.json").unlink()
    assert main(["fit", str(copy)]) == ExitCode.OK
    return load(quick_dry_run / "calibration.json"), copy


def test_fit_writes_what_it_returns(refitted: tuple[dict[str, Any], Path]) -> None:
    _, copy = refitted
    text = (copy / "calibration.json").read_text(encoding="utf-8")
    assert refit_directory(copy).dumps() == text
    assert Calibration.load(copy / "calibration.json").dumps() == text


def test_refit_keeps_the_engines_identity_span_and_settings(refitted: tuple[dict[str, Any], Path]) -> None:
    engine, copy = refitted
    refit = load(copy / "calibration.json")
    for key in ("format", "software_version", "imu", "station", "procedure", "campaign", "noise"):
        assert refit[key] == engine[key], key
    assert [p["index"] for p in refit["points"]] == [p["index"] for p in engine["points"]]
    for ours, theirs in zip(refit["points"], engine["points"], strict=True):
        assert ours["setpoint_c"] == theirs["setpoint_c"]
        assert ours["validation"] == theirs["validation"]
        assert ours["unobservable"] == theirs["unobservable"]
        assert set(ours["quality"]["checks"]) == set(theirs["quality"]["checks"])
        assert ours["accel"] == theirs["accel"]
    for name, family in engine["temperature_model"]["families"].items():
        assert refit["temperature_model"]["families"][name]["method"] == family["method"]


@pytest.mark.slow
def test_refit_points_are_identical_to_the_engines(refitted: tuple[dict[str, Any], Path]) -> None:
    """The fitter's input is the same whether it comes from the files or from the engine in memory."""
    engine, copy = refitted
    assert load(copy / "calibration.json")["points"] == engine["points"]
    # The soak and settle traces (/imu/trace) are part of that input: the thermal-rate fit saw them.
    assert all(point["thermal_rate"]["blocks"] > 0 for point in engine["points"])


def test_a_segment_read_alone_equals_the_directory_view(quick_dry_run: Path, tmp_path: Path) -> None:
    """Consecutive segments share their boundary instant; it belongs to the segment ending there, so
    the directory view adds nothing from the neighbouring files."""
    _, _, from_directory = read_campaign_segments(quick_dry_run / "data")
    rate = [s for s in from_directory if s.record.kind == "rate"][:6]
    for segment in rate:
        single = tmp_path / segment.record.segment_id.replace("/", "_")
        single.mkdir()
        source = segment_path(quick_dry_run / "data", segment.record.segment_id)
        shutil.copy(source, single / source.name)
        _, _, (alone,) = read_campaign_segments(single)
        assert np.array_equal(segment.table.t_ns, alone.table.t_ns)
        assert np.array_equal(segment.imu.t_ns, alone.imu.t_ns)


def test_a_directory_with_only_data_fits_with_the_defaults(
    quick_dry_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shutil.copytree(quick_dry_run / "data", tmp_path / "data")
    assert main(["fit", str(tmp_path)]) == ExitCode.OK
    assert "calibration.json" in capsys.readouterr().out
    calibration = load(tmp_path / "calibration.json")
    engine = load(quick_dry_run / "calibration.json")
    assert calibration["procedure"] == engine["procedure"]
    assert calibration["station"] == engine["station"]
    assert calibration["imu"] == engine["imu"]
    assert len(calibration["points"]) == len(engine["points"])
    model = calibration["temperature_model"]
    assert model["extrapolation"] == "clamp"
    assert {family["method"] for family in model["families"].values()} == {"pli"}
    for point in calibration["points"]:
        assert point["validation"] is False
        assert not any(name.startswith("acceptance.") for name in point["quality"]["checks"])
        # No systematic budget: the expanded uncertainty is 2σ.
        for sensor, keys in COEFFICIENTS.items():
            for key in keys:
                sigma = point["sigma"][sensor][key]
                if sigma is not None:
                    expanded = as_array(point["expanded_uncertainty_k2"][sensor][key])
                    assert np.allclose(expanded, 2 * as_array(sigma), rtol=1e-12, atol=0)


def one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_no_data_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fit", str(tmp_path)]) == ExitCode.BAD_INPUT
    assert "no segment files" in one_line_error(capsys)
    assert not (tmp_path / "calibration.json").exists()


def test_a_torn_file_is_a_one_line_error(
    quick_dry_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shutil.copytree(quick_dry_run / "data", tmp_path / "data")
    torn = tmp_path / "data" / "p1_+Z_rate+30_1.mcap"
    torn.write_bytes(torn.read_bytes()[: torn.stat().st_size // 2])
    assert main(["fit", str(tmp_path)]) == ExitCode.BAD_INPUT
    line = one_line_error(capsys)
    assert str(torn) in line and "not a complete MCAP file" in line
    assert not (tmp_path / "calibration.json").exists()


def test_files_without_any_point_segment_are_refused(
    quick_dry_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "data").mkdir()
    shutil.copy(quick_dry_run / "data" / "warmup.mcap", tmp_path / "data")
    assert main(["fit", str(tmp_path)]) == ExitCode.BAD_INPUT
    assert "no rate or static segment" in one_line_error(capsys)


def test_a_bad_procedure_file_is_a_one_line_error(
    quick_dry_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shutil.copytree(quick_dry_run / "data", tmp_path / "data")
    (tmp_path / "procedure.yaml").write_text("name: quick\nrates_dps: [fast]\n", encoding="utf-8")
    assert main(["fit", str(tmp_path)]) == ExitCode.BAD_INPUT
    assert "procedure.yaml" in one_line_error(capsys)
