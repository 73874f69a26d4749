"""The station file: the documented example loads, every bad-file class is one precise line."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.config import ConfigError
from drivers.station import (
    MAX_UNITS,
    CanTransport,
    CommandOperator,
    EspecSerialTransport,
    FixtureOperator,
    RtuTransport,
    SerialTransport,
    Station,
    TcpTransport,
    TerminalOperator,
    load_station,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "examples" / "station.yaml"
EXAMPLE_TEXT = EXAMPLE.read_text()

MINIMAL = """\
name: sim
latitude_deg: 30.5
height_m: 50
imu:
  model: sim
  serial_number: "1"
  rate_hz: 200
  transport: {kind: serial, port: /dev/pts/9}
  frame_layout: fogcal_sim
  cabled: false
chamber:
  model: sim
  serial_number: "1"
  transport: {kind: tcp, host: 127.0.0.1, port: 15020}
  limits: {min_c: -40, max_c: 85, max_ramp_c_per_min: 2}
table:
  model: sim
  serial_number: "1"
  transport: {kind: tcp, host: 127.0.0.1, port: 15021}
  limits: {max_rate_dps: 300, max_accel_dps2: 50}
operator: {kind: terminal, name: tester}
"""


def _load(tmp_path: Path, text: str) -> Station:
    path = tmp_path / "station.yaml"
    path.write_text(text)
    return load_station(path)


def _fails(tmp_path: Path, text: str, line: int | None, field: str, message: str) -> ConfigError:
    with pytest.raises(ConfigError) as caught:
        _load(tmp_path, text)
    error = caught.value
    assert error.file == str(tmp_path / "station.yaml")
    assert (error.line, error.field) == (line, field), str(error)
    assert message in error.message, str(error)
    return error


def test_documented_example_loads() -> None:
    station = load_station(EXAMPLE)
    assert station.latitude_deg == 30.5
    assert station.gravity_mps2 is None
    assert station.imu.transport == SerialTransport(kind="serial", port="/dev/ttyUSB0", baudrate=921600)
    assert station.imu.frame_layout == "kvh1750"
    assert station.imu.cabled
    assert station.chamber.transport == TcpTransport(kind="tcp", host="192.168.10.21", port=502, unit_id=1)
    assert station.chamber.profile == "watlow_f4t"
    assert station.table.limits.max_total_angle_deg == 3600
    assert isinstance(station.operator, TerminalOperator)
    assert station.operator.notify == ["notify-send", "fogcal", "{message}"]
    assert station.uncertainty.misalignment_urad == 48


def test_minimal_station_takes_the_documented_defaults(tmp_path: Path) -> None:
    station = _load(tmp_path, MINIMAL)
    assert station.imu.transport == SerialTransport(kind="serial", port="/dev/pts/9", baudrate=921600)
    assert station.chamber.profile == "watlow_f4t"
    assert (station.chamber.timeout_s, station.chamber.retries, station.chamber.poll_period_s) == (
        1.0,
        3,
        1.0,
    )
    assert station.chamber.safe_state.setpoint_c == 20.0
    assert station.chamber.safe_state.mode == "auto"
    assert station.table.profile == "fogcal_table_v1"
    assert station.table.poll_period_s == 0.1
    assert (station.table.watchdog_timeout_s, station.table.heartbeat_period_s) == (1.0, 0.2)
    assert station.table.limits.max_total_angle_deg is None
    assert station.fixture is None
    assert station.uncertainty.model_dump() == dict.fromkeys(station.uncertainty.model_dump(), 0.0)


def test_transports_and_operators(tmp_path: Path) -> None:
    text = (
        MINIMAL.replace(
            "transport: {kind: serial, port: /dev/pts/9}",
            "transport: {kind: can, interface: virtual, channel: t1, arbitration_ids: [0x101, 0x102, 3, 4]}",
        )
        .replace("frame_layout: fogcal_sim", "frame_layout: fogcal_sim_can")
        .replace(
            "transport: {kind: tcp, host: 127.0.0.1, port: 15020}", "transport: {kind: rtu, port: /dev/pts/3}"
        )
        .replace(
            "operator: {kind: terminal, name: tester}",
            "operator: {kind: command, name: robot, argv: [flip, '{pose}']}",
        )
    )
    station = _load(tmp_path, text)
    assert station.imu.transport == CanTransport(
        kind="can", interface="virtual", channel="t1", bitrate=1_000_000, arbitration_ids=[0x101, 0x102, 3, 4]
    )
    assert station.chamber.transport == RtuTransport(kind="rtu", port="/dev/pts/3")
    assert (station.chamber.transport.parity, station.chamber.transport.stopbits) == ("N", 1)
    assert isinstance(station.operator, CommandOperator)
    assert station.operator.argv == ["flip", "{pose}"]
    fixture = _load(
        tmp_path,
        MINIMAL.replace(
            "{kind: terminal, name: tester}", "{kind: fixture, name: sim, host: 127.0.0.1, port: 7001}"
        ),
    )
    assert isinstance(fixture.operator, FixtureOperator)
    assert fixture.operator.port == 7001


def test_relative_layout_path_is_resolved_against_the_station_file(tmp_path: Path) -> None:
    (tmp_path / "layouts").mkdir()
    (tmp_path / "layouts" / "mine.yaml").write_text("name: mine\n")
    station = _load(tmp_path, MINIMAL.replace("frame_layout: fogcal_sim", "frame_layout: layouts/mine.yaml"))
    assert station.imu.frame_layout == str(tmp_path / "layouts" / "mine.yaml")


E = EXAMPLE_TEXT


@pytest.mark.parametrize(
    ("old", "new", "line", "field", "message"),
    [
        # syntax error
        ("  model: KVH 1750", "  model: [KVH 1750", 10, "", "YAML syntax error"),
        # unknown key
        ("  rate_hz: 1000", "  rate_hz: 1000\n  rate: 3", 12, "imu.rate", "unknown key"),
        ("uncertainty:", "uncertainty:\n  gyro_bias_ppm: 1", 68, "uncertainty.gyro_bias_ppm", "unknown key"),
        # wrong type
        ("  rate_hz: 1000", "  rate_hz: fast", 11, "imu.rate_hz", "must be a number"),
        ("  cabled: true ", "  cabled: maybe ", 17, "imu.cabled", "must be true or false"),
        (
            "    port: 502\n    unit_id: 1\n  profile: watlow_f4t",
            "    port: http\n    unit_id: 1\n  profile: watlow_f4t",
            25,
            "chamber.transport.port",
            "must be an integer",
        ),
        # out of range
        ("latitude_deg: 30.5 ", "latitude_deg: 95 ", 4, "latitude_deg", "must be <= 90 (got 95)"),
        ("# gravity_mps2: 9.79345", "gravity_mps2: 98.1", 6, "gravity_mps2", "must be <= 9.9"),
        ("poll_period_s: 0.05", "poll_period_s: 0.5", 50, "table.poll_period_s", "must be <= 0.1"),
        ("max_rate_dps: 300", "max_rate_dps: -300", 54, "table.limits.max_rate_dps", "must be > 0"),
        (
            "misalignment_urad: 48",
            "misalignment_urad: -1",
            68,
            "uncertainty.misalignment_urad",
            "must be >= 0",
        ),
        ("    kind: serial", "    kind: usb", 13, "imu.transport.kind", "must be one of 'serial', 'can'"),
        (
            "  kind: terminal",
            "  kind: robot",
            63,
            "operator.kind",
            "allowed: command, fixture, terminal, web (got 'robot')",
        ),
        (
            "  profile: watlow_f4t",
            "  profile: watlow_f9",
            27,
            "chamber.profile",
            "no built-in chamber profile",
        ),
        ("frame_layout: kvh1750", "frame_layout: kvh9999", 16, "imu.frame_layout", "built in: "),
        (
            "frame_layout: kvh1750",
            "frame_layout: layouts/absent.yaml",
            16,
            "imu.frame_layout",
            "file not found",
        ),
        # missing required field
        ("    port: /dev/ttyUSB0\n", "", 12, "imu.transport.port", "required key is missing"),
        ('  serial_number: "175012345"\n', "", 8, "imu.serial_number", "required key is missing"),
        ("    max_accel_dps2: 50\n", "", 53, "table.limits.max_accel_dps2", "required key is missing"),
        ("  name: A. Operator\n", "", 62, "operator.name", "required key is missing"),
        # bad cross-field combination
        (
            "    kind: tcp\n    host: 192.168.10.21\n    port: 502\n",
            "    kind: rtu\n",
            22,
            "chamber.transport.port",
            "required key is missing",
        ),
        (
            "heartbeat_period_s: 0.2",
            "heartbeat_period_s: 0.6",
            52,
            "table.heartbeat_period_s",
            "must be < watchdog_timeout_s / 2 (0.5)",
        ),
        (
            "max_total_angle_deg: 3600",
            "max_total_angle_deg: null",
            56,
            "table.limits.max_total_angle_deg",
            "a cabled IMU",
        ),
        ("min_c: -40", "min_c: 90", 33, "chamber.limits.max_c", "must be > min_c (90)"),
        (
            "setpoint_c: 20.0 ",
            "setpoint_c: 120.0 ",
            36,
            "chamber.safe_state.setpoint_c",
            "must be within limits",
        ),
        (
            "    setpoint_c: 20.0        # on any abort the chamber goes back to room temperature\n",
            "    setpoint_c: null\n",
            36,
            "chamber.safe_state.setpoint_c",
            "mode auto needs a set point",
        ),
        ("  kind: terminal\n", "  kind: command\n  argv: [rotate, --now]\n", 64, "operator.argv", "{pose}"),
    ],
)
def test_bad_station_files(tmp_path: Path, old: str, new: str, line: int, field: str, message: str) -> None:
    assert old in E
    _fails(tmp_path, E.replace(old, new, 1), line, field, message)


def test_can_ids_must_fit_the_id_format(tmp_path: Path) -> None:
    text = MINIMAL.replace(
        "transport: {kind: serial, port: /dev/pts/9}",
        "transport: {kind: can, channel: c, arbitration_ids: [0x100, 0x900, 0x101, 0x102]}",
    ).replace("frame_layout: fogcal_sim", "frame_layout: fogcal_sim_can")
    _fails(tmp_path, text, 8, "imu.transport.arbitration_ids[1]", "extended_id")
    extended = text.replace("0x102]}", "0x102], extended_id: true}")
    transport = _load(tmp_path, extended).imu.transport
    assert isinstance(transport, CanTransport) and transport.arbitration_ids == [0x100, 0x900, 0x101, 0x102]
    assert transport.id_format is True


def test_can_ids_are_one_per_frame_of_the_layout(tmp_path: Path) -> None:
    text = MINIMAL.replace(
        "transport: {kind: serial, port: /dev/pts/9}",
        "transport: {kind: can, channel: c, arbitration_ids: [0x100, 0x101]}",
    ).replace("frame_layout: fogcal_sim", "frame_layout: fogcal_sim_can")
    _fails(tmp_path, text, 8, "imu.transport.arbitration_ids", "sends 4 frames per sample: give 4 ids")


def test_safe_state_off_needs_no_set_point(tmp_path: Path) -> None:
    limits = "  limits: {min_c: -40, max_c: 85, max_ramp_c_per_min: 2}"
    text = MINIMAL.replace(limits, limits + "\n  safe_state: {setpoint_c: null, mode: 'off'}")
    assert _load(tmp_path, text).chamber.safe_state.setpoint_c is None


def test_unreadable_station_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="file not found"):
        load_station(tmp_path / "nothing.yaml")


P300_TCP = "  protocol: espec_p300\n  transport: {kind: tcp, host: 192.168.10.30}\n"
P300_SERIAL = "  protocol: espec_p300\n  transport: {kind: serial, port: /dev/ttyUSB1, address: 1}\n"
MODBUS_CHAMBER_TRANSPORT = "  transport: {kind: tcp, host: 127.0.0.1, port: 15020}\n"


def test_espec_p300_chamber_over_tcp_or_its_serial_port(tmp_path: Path) -> None:
    tcp = _load(tmp_path, MINIMAL.replace(MODBUS_CHAMBER_TRANSPORT, P300_TCP)).chamber
    assert tcp.protocol == "espec_p300"
    # The serial-to-TCP adaptor's port unless the file says otherwise.
    assert tcp.transport == TcpTransport(kind="tcp", host="192.168.10.30", port=10001)
    other_port = P300_TCP.replace("192.168.10.30}", "192.168.10.30, port: 4001}")
    assert (
        _load(tmp_path, MINIMAL.replace(MODBUS_CHAMBER_TRANSPORT, other_port)).chamber.transport.port == 4001
    )
    serial = _load(tmp_path, MINIMAL.replace(MODBUS_CHAMBER_TRANSPORT, P300_SERIAL)).chamber
    assert serial.transport == EspecSerialTransport(
        kind="serial", port="/dev/ttyUSB1", baudrate=9600, address=1
    )
    assert _load(tmp_path, MINIMAL).chamber.protocol == "modbus"


def test_chamber_driver_is_protocol_s_newer_name(tmp_path: Path) -> None:
    by_driver = P300_TCP.replace("protocol:", "driver:")
    chamber = _load(tmp_path, MINIMAL.replace(MODBUS_CHAMBER_TRANSPORT, by_driver)).chamber
    assert chamber == _load(tmp_path, MINIMAL.replace(MODBUS_CHAMBER_TRANSPORT, P300_TCP)).chamber
    assert (chamber.driver, chamber.protocol) == ("espec_p300", "espec_p300")
    both = "  driver: modbus\n" + P300_TCP
    _fails(
        tmp_path,
        MINIMAL.replace(MODBUS_CHAMBER_TRANSPORT, both),
        15,
        "chamber.protocol",
        "older name of driver",
    )


def test_a_chamber_transport_must_fit_its_protocol(tmp_path: Path) -> None:
    rtu = P300_TCP.replace("{kind: tcp, host: 192.168.10.30}", "{kind: rtu, port: /dev/ttyUSB1}")
    _fails(
        tmp_path,
        MINIMAL.replace(MODBUS_CHAMBER_TRANSPORT, rtu),
        15,
        "chamber.transport.kind",
        "protocol espec_p300 runs over tcp or serial (got rtu)",
    )
    serial = "  transport: {kind: serial, port: /dev/ttyUSB1}\n"
    _fails(
        tmp_path,
        MINIMAL.replace(MODBUS_CHAMBER_TRANSPORT, serial),
        14,
        "chamber.transport.kind",
        "protocol modbus runs over tcp or rtu (got serial)",
    )
    profile = P300_TCP + "  profile: watlow_f4t\n"
    _fails(
        tmp_path,
        MINIMAL.replace(MODBUS_CHAMBER_TRANSPORT, profile),
        16,
        "chamber.profile",
        "protocol espec_p300 has no register profile",
    )


def test_a_table_over_rtu_with_the_plain_profile(tmp_path: Path) -> None:
    text = MINIMAL.replace(
        "  transport: {kind: tcp, host: 127.0.0.1, port: 15021}\n",
        "  transport: {kind: rtu, port: /dev/ttyUSB2, baudrate: 115200}\n  profile: plain_modbus_table\n",
    )
    table = _load(tmp_path, text).table
    assert table.transport == RtuTransport(kind="rtu", port="/dev/ttyUSB2", baudrate=115200)
    assert table.profile == "plain_modbus_table"


def test_a_station_without_a_table_profile_keeps_fogcal_table_v1(tmp_path: Path) -> None:
    table = _load(tmp_path, MINIMAL).table
    assert table.profile == "fogcal_table_v1" and table.transport.kind == "tcp"


_UNIT = """\
  - model: sim
    serial_number: "{serial}"
    rate_hz: 200
    transport: {{kind: serial, port: /dev/pts/{port}}}
    frame_layout: fogcal_sim
    cabled: false
"""


def _units_station(serials: list[str], extra: str = "") -> str:
    units = "".join(_UNIT.format(serial=s, port=i) for i, s in enumerate(serials))
    imu_block = MINIMAL[MINIMAL.index("imu:") : MINIMAL.index("chamber:")]
    return MINIMAL.replace(imu_block, "imus:\n" + units + extra)


def test_imu_is_a_station_of_one_unit(tmp_path: Path) -> None:
    station = _load(tmp_path, MINIMAL)
    assert station.imus is None
    assert station.units == (station.imu,)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.from_regex(r"[A-Z0-9]{1,6}", fullmatch=True), min_size=1, max_size=10))
def test_imus_lists_one_to_eight_distinct_units(tmp_path: Path, serials: list[str]) -> None:
    text = _units_station(serials)
    if len(serials) > MAX_UNITS:
        _fails(tmp_path, text, 4, "imus", "at most 8")
        return
    repeated = next((i for i, s in enumerate(serials) if s in serials[:i]), None)
    if repeated is not None:
        line = 6 + 6 * repeated
        _fails(tmp_path, text, line, f"imus[{repeated}].serial_number", "serials must differ")
        return
    station = _load(tmp_path, text)
    assert [unit.serial_number for unit in station.units] == serials
    assert station.imu == station.units[0]
    assert [unit.transport.port for unit in station.units] == [f"/dev/pts/{i}" for i in range(len(serials))]


def test_imus_problems_are_one_line_at_the_unit(tmp_path: Path) -> None:
    _fails(tmp_path, _units_station([]), 4, "imus", "must list 1 to 8 units")
    text = _units_station(["A", "B"]).replace("    rate_hz: 200\n", "    rate_hz: fast\n", 2)
    _fails(tmp_path, text, 7, "imus[0].rate_hz", "must be a number")
    both = _units_station(["A"]) + MINIMAL[MINIMAL.index("imu:") : MINIMAL.index("chamber:")]
    _fails(tmp_path, both, 4, "imus", "not both")


def test_a_unit_states_its_lever_arm_guess(tmp_path: Path) -> None:
    text = _units_station(["A"]).replace(
        "    cabled: false\n", "    cabled: false\n    lever_arm_m: [0.1, 0, 0]\n"
    )
    assert _load(tmp_path, text).units[0].lever_arm_m == (0.1, 0.0, 0.0)
    _fails(
        tmp_path,
        text.replace("[0.1, 0, 0]", "[2, 0, 0]"),
        11,
        "imus[0].lever_arm_m[0]",
        "must be <= 1",
    )
