from pathlib import Path

import pytest

from orchestrator.cli import main

EXAMPLE_STATION = Path(__file__).resolve().parents[2] / "docs" / "examples" / "station.yaml"


def test_check_shows_the_plan_of_a_builtin_procedure(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", "--procedure", "quick"]) == 0
    out = capsys.readouterr().out
    assert "3 points (10 °C, 20 °C, 30 °C)" in out
    assert "expected lab time" in out
    assert "ramps 0.5 h, soaks 0.5 h, flips 0.7 h, measurement 0.7 h" in out
    assert "lab hours per unit: 2.4 h (1 unit)" in out


def test_check_refuses_a_rate_above_the_station_limit(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    procedure = tmp_path / "fast.yaml"
    procedure.write_text("name: fast\nrates_dps: [10, 5000]\n")
    assert main(["check", "--procedure", str(procedure), "--station", str(EXAMPLE_STATION)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert f"{procedure}:2: rates_dps[1]:" in err
    assert "max_rate_dps" in err


def test_check_names_an_unknown_procedure(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", "--procedure", "no_such_procedure"]) == 2
    assert "unknown built-in procedure; built in: full_temperature_tripartite" in capsys.readouterr().err


def test_check_refuses_a_bad_table_profile_with_its_file_and_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plain = Path(__file__).resolve().parents[2] / "drivers" / "profiles" / "table" / "plain_modbus_table.yaml"
    profile = tmp_path / "vendor.yaml"
    profile.write_text(plain.read_text().replace("ESTOP: 4}", "ESTOP: 16}"))
    station = tmp_path / "station.yaml"
    station.write_text(
        EXAMPLE_STATION.read_text().replace("  profile: fogcal_table_v1\n", f"  profile: {profile}\n", 1)
    )
    assert f"profile: {profile}" in station.read_text()
    assert main(["check", "--procedure", "quick", "--station", str(station)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert f"{profile}:29: device.status_bits.ESTOP: bit number must be 0..15 (got 16)" in err
