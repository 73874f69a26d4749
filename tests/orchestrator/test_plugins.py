"""Drivers resolved through entry points: fogcal's own by default, a plug-in's by its name."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.chamber import ModbusChamber
from drivers.clock import NS_PER_S, VirtualClock
from drivers.imu import SerialImu
from drivers.plugins import installed
from drivers.station import load_station
from drivers.table import Capabilities, ModbusRateTable, TableCommandRejected
from orchestrator.campaign_dir import CampaignDir
from orchestrator.cli import main
from orchestrator.commands import build_devices, build_table
from orchestrator.terminal_operator import TerminalOperator

ROOT = Path(__file__).resolve().parents[2]
# The first station file fogcal shipped (docs/examples/station.yaml of commit 0bc190f), byte for byte:
# written for fogcal_table_v1, before any driver: key existed.
OLD_STATION = Path(__file__).with_name("stations") / "fogcal_table_v1.yaml"
EXAMPLE_STATION = ROOT / "docs" / "examples" / "station.yaml"
PLUGIN = "ideal_aerosmith"
T0_NS = 1_767_225_600 * NS_PER_S

PLUGIN_TABLE = """table:
  driver: ideal_aerosmith
  model: Ideal Aerosmith 1291BR
  serial_number: "1291-0042"
  transport: {host: 127.0.0.1, port: PORT}
  max_rate_dps: 1000
  max_accel_dps2: 500
  limits: {max_rate_dps: 300, max_accel_dps2: 50, max_total_angle_deg: 3600}
"""
needs_plugin = pytest.mark.skipif(
    PLUGIN not in installed("table"),
    reason="the example plug-in is not installed: pip install -e docs/examples/fogcal-ideal-aerosmith",
)


def with_table(tmp_path: Path, table_section: str) -> Path:
    """The old station with its table section replaced."""
    text = OLD_STATION.read_text()
    start = text.index("table:\n")
    end = text.index("\nfixture:")
    path = tmp_path / "station.yaml"
    path.write_text(text[:start] + table_section + text[end:])
    return path


@pytest.mark.parametrize("station_path", [OLD_STATION, EXAMPLE_STATION], ids=["fogcal_table_v1", "example"])
def test_a_station_without_driver_keys_gets_fogcal_s_own_drivers(
    station_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    devices = build_devices(load_station(station_path), VirtualClock(T0_NS))
    table = devices.devices.table
    assert isinstance(table, ModbusRateTable) and table.map.regmap.name == "fogcal_table_v1"
    assert table.map.capabilities == Capabilities(), "fogcal_table_v1's: sequenced, latched, watchdog"
    assert isinstance(devices.devices.chamber, ModbusChamber)
    assert isinstance(devices.devices.imu, SerialImu)
    assert isinstance(devices.devices.operator, TerminalOperator)
    assert len(devices.links) == 2, "the chamber's and the table's link are counted"
    assert main(["check", "--procedure", "quick", "--station", str(station_path)]) == 0
    assert "station thermal-lab-bay-2: ok" in capsys.readouterr().out


def test_an_unknown_driver_is_refused_with_the_names_installed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    section = PLUGIN_TABLE.replace("driver: ideal_aerosmith", "driver: aerotech")
    station = with_table(tmp_path, section)
    assert main(["check", "--procedure", "quick", "--station", str(station)]) == 2
    err = capsys.readouterr().err.strip()
    line = station.read_text().splitlines().index("  driver: aerotech") + 1
    names = ", ".join(installed("table"))
    assert err == f"fogcal: {station}:{line}: table.driver: allowed: {names} (got 'aerotech')"


def test_an_unknown_operator_kind_is_refused_with_the_kinds_installed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    station = tmp_path / "station.yaml"
    station.write_text(OLD_STATION.read_text().replace("kind: terminal", "kind: robot"))
    assert main(["check", "--procedure", "quick", "--station", str(station)]) == 2
    assert "operator.kind: allowed: command, fixture, terminal, web (got 'robot')" in capsys.readouterr().err


@needs_plugin
def test_a_plugin_s_own_keys_are_refused_at_their_line_before_a_run_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    misspelt = PLUGIN_TABLE.replace("PORT", "10001").replace("  max_accel", "  timeout: 2\n  max_accel")
    station = with_table(tmp_path, misspelt)
    assert main(["check", "--procedure", "quick", "--station", str(station)]) == 2
    line = station.read_text().splitlines().index("  timeout: 2") + 1
    assert f"{station}:{line}: table.timeout: unknown key" in capsys.readouterr().err
    out = tmp_path / "campaign"
    assert main(["run", "--station", str(station), "--procedure", "quick", "--out", str(out)]) == 2
    assert f"{station}:{line}: table.timeout: unknown key" in capsys.readouterr().err
    assert not CampaignDir(out).is_campaign(), "refused before the campaign was written"


@needs_plugin
async def test_a_plugin_table_from_the_station_drives_its_simulator(tmp_path: Path) -> None:
    from fogcal_ideal_aerosmith.driver import AerosmithTable
    from fogcal_ideal_aerosmith.simulator import AerosmithSimulator

    clock = VirtualClock(T0_NS)
    simulator = AerosmithSimulator(clock)
    station = with_table(tmp_path, PLUGIN_TABLE.replace("PORT", str(await simulator.start())))
    table, links = build_table(load_station(station), clock)
    assert isinstance(table, AerosmithTable) and links == [table.counters]
    try:
        await table.connect()
        with pytest.raises(TableCommandRejected, match=r"JOG 10\.000000 refused: ERR JOG: servo off"):
            await table.set_rate(10.0, 20.0)
        await table.enable()
        await table.set_rate(10.0, 20.0)
        await clock.sleep(2.0)
        assert (await table.read_state()).at_rate
    finally:
        await table.close()
        await simulator.stop()
    # The refused JOG is not obeyed; close() stops the turning table.
    assert simulator.command_log == ["ACL", "SRV", "ACL", "JOG", "STO"]
    assert simulator.state(clock.now_ns() + 5 * NS_PER_S).rate_dps == 0.0


@needs_plugin
async def test_a_plugin_command_whose_reply_is_lost_is_sent_again_on_a_new_connection(tmp_path: Path) -> None:
    from fogcal_ideal_aerosmith.simulator import AerosmithSimulator

    clock = VirtualClock(T0_NS)
    simulator = AerosmithSimulator(clock)
    station = with_table(tmp_path, PLUGIN_TABLE.replace("PORT", str(await simulator.start())))
    table, links = build_table(load_station(station), clock)
    try:
        await table.connect()
        await table.enable()
        simulator.lost_replies = 1
        await table.set_rate(10.0, 20.0)
        # A rate set twice is set once: the table turns at it.
        assert simulator.command_log[-3:] == ["ACL", "ACL", "JOG"]
        assert (links[0].retries, links[0].reconnects) == (1, 1)
        await clock.sleep(1.0)
        assert (await table.read_state()).at_rate
    finally:
        await table.close()
        await simulator.stop()
