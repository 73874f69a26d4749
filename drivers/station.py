"""The station file: which devices a lab has, how to reach them, their limits (docs/station.md).

Data only: the gravity, Earth-rate and pose computations that use these numbers live in
``procedures/estimate/earth.py`` (``drivers`` imports no other package of ours). Relative paths in the file
(frame layouts, register-map profiles) are resolved against the station file's directory.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    ConfigDict,
    Discriminator,
    Field,
    ModelWrapValidatorHandler,
    PrivateAttr,
    Tag,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from drivers.config import FieldValueError, PathKey, StrictModel, read_yaml, validate_data
from drivers.espec import DEFAULT_TCP_PORT as ESPEC_TCP_PORT
from drivers.frames import load_can_layout
from drivers.plugins import Kind, installed, not_installed
from drivers.regmap import PROFILES_DIR, builtin_profiles, profile_path
from drivers.table import DEFAULT_TABLE_PROFILE

NonEmptyStr = Annotated[str, Field(min_length=1)]
PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]
FiniteNonNegativeFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
TcpPort = Annotated[int, Field(ge=1, le=65535)]
ModbusUnitId = Annotated[int, Field(ge=0, le=247)]
Baudrate = Annotated[int, Field(gt=0)]
LeverArmComponent = Annotated[float, Field(ge=-1.0, le=1.0, allow_inf_nan=False)]


def _profile_reference(value: str, info: ValidationInfo, kind: str) -> str:
    """A built-in profile name must be shipped; a path to a YAML file is resolved and must exist."""
    if not value:
        raise ValueError("must not be empty: a built-in name or a path to a YAML file")
    path = profile_path(kind, value)
    if path.parent == PROFILES_DIR / kind:
        if not path.is_file():
            known = ", ".join(builtin_profiles(kind)) or "none"
            raise ValueError(
                f"no built-in {kind} profile {value!r} (built in: {known}; or a path to a YAML file)"
            )
        return value
    path = path.expanduser()
    base_dir = (info.context or {}).get("base_dir")
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    if not path.is_file():
        raise ValueError(f"file not found: {path}")
    return str(path)


# The drivers whose sections the models below describe in full; any other installed name is a plug-in's,
# whose own keys its factory validates (drivers/plugins.py). All of them resolve through entry points.
BUILTIN_DRIVERS: dict[Kind, tuple[str, ...]] = {
    "chamber": ("modbus", "espec_p300"),
    "table": ("modbus",),
    "imu": ("frames",),
    "operator": ("terminal", "command", "fixture", "web"),
}


def _installed_driver(kind: Kind, name: str) -> str:
    if name not in installed(kind):
        raise ValueError(not_installed(kind, name))
    return name


def _driver_tag(kind: Kind, key: str, default: str | None) -> Any:
    """The union member a section validates as: its built-in driver's model, or a plug-in's section."""

    def tag(value: Any) -> str | None:
        if isinstance(value, dict):
            name = value.get(key, value.get("protocol", default) if kind == "chamber" else default)
        else:
            name = getattr(value, key, default)
        if name is None:
            return None
        return name if name in BUILTIN_DRIVERS[kind] else "plugin"

    return Discriminator(tag)


class _PluginSection(StrictModel):
    """A plug-in driver's section: fogcal reads its common keys; the driver's factory validates the rest."""

    model_config = ConfigDict(extra="allow", frozen=True, validate_default=True)


def _argv_reference(argv: list[str], placeholder: str, required: bool) -> list[str]:
    if required and not any(placeholder in token for token in argv):
        raise ValueError(f"the argument vector must contain the token {placeholder}")
    return argv


class SerialTransport(StrictModel):
    """An IMU on a serial port (RS-232/RS-422 adapter; a pty in simulation). 8N1."""

    kind: Literal["serial"]
    port: NonEmptyStr
    baudrate: Baudrate = 921600


class CanTransport(StrictModel):
    """An IMU on a CAN bus through python-can."""

    kind: Literal["can"]
    interface: NonEmptyStr = "socketcan"
    channel: NonEmptyStr
    bitrate: Baudrate = 1_000_000
    # The frame layout names the CAN ids of its frames; set these to override them (same order), with
    # extended_id their format. Frames on any other id are ignored.
    arbitration_ids: list[Annotated[int, Field(ge=0, le=0x1FFFFFFF)]] | None = None
    extended_id: bool = False

    @property
    def id_format(self) -> bool | None:
        """The id format the driver listens for: ``extended_id`` with ids of the station's own, else the
        layout's (None)."""
        return None if self.arbitration_ids is None else self.extended_id

    @model_validator(mode="after")
    def _ids_fit_the_id_format(self) -> CanTransport:
        if self.arbitration_ids is None:
            return self
        if not self.arbitration_ids:
            raise FieldValueError(("arbitration_ids",), "must list at least one id, or be left out")
        if len(set(self.arbitration_ids)) != len(self.arbitration_ids):
            raise FieldValueError(("arbitration_ids",), "ids must be distinct")
        if not self.extended_id:
            for i, can_id in enumerate(self.arbitration_ids):
                if can_id > 0x7FF:
                    raise FieldValueError(
                        ("arbitration_ids", i),
                        f"{can_id:#x} needs a 29-bit id: set extended_id: true (11-bit ids are <= 0x7ff)",
                    )
        return self


class ImuSection(StrictModel):
    """What fogcal reads of every IMU section, whatever its driver."""

    driver: str = "frames"
    model: NonEmptyStr
    serial_number: NonEmptyStr
    rate_hz: PositiveFloat
    # True when the IMU's cable runs off the table without a slip ring: then the table's
    # unwrapped angle must be bounded (table.limits.max_total_angle_deg).
    cabled: bool
    # Where the unit's accelerometers sit from the fixture centre (m, unit axes), as the fixture's
    # drawing says: the fit measures the lever arm, summary.json sets the two side by side.
    lever_arm_m: tuple[LeverArmComponent, LeverArmComponent, LeverArmComponent] | None = None

    @field_validator("driver")
    @classmethod
    def _driver(cls, value: str) -> str:
        return _installed_driver("imu", value)


class PluginImu(ImuSection, _PluginSection):
    @property
    def frame_layout(self) -> str:
        """What decodes the stream, for the recording's metadata: the plug-in driver."""
        return f"driver:{self.driver}"


class Imu(ImuSection):
    """Binary frames described by a frame layout, on a serial port or a CAN bus."""

    driver: Literal["frames"] = "frames"
    transport: Annotated[SerialTransport | CanTransport, Field(discriminator="kind")]
    frame_layout: str

    @field_validator("frame_layout")
    @classmethod
    def _layout(cls, value: str, info: ValidationInfo) -> str:
        return _profile_reference(value, info, "imu")

    @model_validator(mode="after")
    def _one_id_per_can_frame(self) -> Imu:
        transport = self.transport
        if isinstance(transport, CanTransport) and transport.arbitration_ids is not None:
            frames = len(load_can_layout(self.frame_layout).frame_ids)
            if len(transport.arbitration_ids) != frames:
                raise FieldValueError(
                    ("transport", "arbitration_ids"),
                    f"the layout {self.frame_layout!r} sends {frames} frames per sample: give {frames} ids, "
                    "in the layout's frame order",
                )
        return self


class TcpTransport(StrictModel):
    """Modbus TCP."""

    kind: Literal["tcp"]
    host: NonEmptyStr
    port: TcpPort
    unit_id: ModbusUnitId = 1


class RtuTransport(StrictModel):
    """Modbus RTU on a serial line (RS-485/RS-232)."""

    kind: Literal["rtu"]
    port: NonEmptyStr
    baudrate: Baudrate = 9600
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Literal[1, 2] = 1
    unit_id: Annotated[int, Field(ge=1, le=247)] = 1


class EspecSerialTransport(StrictModel):
    """An ESPEC controller's own serial port (RS-232, or RS-485 with ``address``), 8N1."""

    kind: Literal["serial"]
    port: NonEmptyStr
    # ChamberConnectLibrary's default; the controller's communication setting decides.
    baudrate: Baudrate = 9600
    # The controller's RS-485 address, sent as "<address>," before each command; None on RS-232.
    address: Annotated[int, Field(ge=0, le=99)] | None = None


CHAMBER_TRANSPORTS = {"modbus": ("tcp", "rtu"), "espec_p300": ("tcp", "serial")}


class ChamberLimits(StrictModel):
    min_c: float
    max_c: float
    max_ramp_c_per_min: PositiveFloat

    @model_validator(mode="after")
    def _ordered(self) -> ChamberLimits:
        if self.min_c >= self.max_c:
            raise FieldValueError(("max_c",), f"must be > min_c ({self.min_c:g}) (got {self.max_c:g})")
        return self


class SafeState(StrictModel):
    """Where the chamber is left on any abort: controlling at ``setpoint_c``, or switched off."""

    setpoint_c: float | None = 20.0
    mode: Literal["auto", "off"] = "auto"

    @model_validator(mode="after")
    def _complete(self) -> SafeState:
        if self.mode == "auto" and self.setpoint_c is None:
            raise FieldValueError(("setpoint_c",), "mode auto needs a set point (or set mode: off)")
        return self


class ChamberSection(StrictModel):
    """What fogcal reads of every chamber section, whatever its driver."""

    driver: str = "modbus"
    model: NonEmptyStr
    serial_number: NonEmptyStr
    # docs/mcap-format.md: /chamber/state is polled at >= 0.1 Hz.
    poll_period_s: Annotated[float, Field(gt=0, le=10.0)] = 1.0
    limits: ChamberLimits
    safe_state: SafeState = SafeState()

    @field_validator("driver")
    @classmethod
    def _driver(cls, value: str) -> str:
        return _installed_driver("chamber", value)

    @model_validator(mode="after")
    def _safe_state_within_limits(self) -> ChamberSection:
        setpoint_c = self.safe_state.setpoint_c
        if setpoint_c is not None and not self.limits.min_c <= setpoint_c <= self.limits.max_c:
            raise FieldValueError(
                ("safe_state", "setpoint_c"),
                f"must be within limits.min_c..max_c ({self.limits.min_c:g}..{self.limits.max_c:g}) "
                f"(got {setpoint_c:g})",
            )
        return self


class PluginChamber(ChamberSection, _PluginSection):
    pass


class Chamber(ChamberSection):
    """The built-in drivers: ``modbus`` (a register map, ``profile``) and ``espec_p300`` (the ESPEC
    P-300/SCP-220 ASCII protocol). ``protocol`` is the older name of ``driver``, and follows it."""

    driver: Literal["modbus", "espec_p300"] = "modbus"
    protocol: Literal["modbus", "espec_p300"] = "modbus"
    transport: Annotated[TcpTransport | RtuTransport | EspecSerialTransport, Field(discriminator="kind")]
    profile: str = "watlow_f4t"
    timeout_s: PositiveFloat = 1.0
    retries: Annotated[int, Field(ge=0, le=20)] = 3

    @model_validator(mode="before")
    @classmethod
    def _espec_tcp_port(cls, data: Any) -> Any:
        """``driver`` and ``protocol`` agree; a P-300 behind a serial-to-TCP adaptor listens on the
        adaptor's port, 10001 unless set."""
        if isinstance(data, dict) and ("driver" in data or "protocol" in data):
            name = data.get("driver", data.get("protocol"))
            if data.get("protocol", name) != name:
                raise FieldValueError(("protocol",), "is the older name of driver: give one of them")
            data = {**data, "driver": name, "protocol": name}
        if isinstance(data, dict) and data.get("protocol") == "espec_p300":
            transport = data.get("transport")
            if isinstance(transport, dict) and transport.get("kind") == "tcp" and "port" not in transport:
                return {**data, "transport": {**transport, "port": ESPEC_TCP_PORT}}
        return data

    @field_validator("profile")
    @classmethod
    def _profile(cls, value: str, info: ValidationInfo) -> str:
        return _profile_reference(value, info, "chamber")

    @model_validator(mode="after")
    def _transport_fits_the_protocol(self) -> Chamber:
        allowed = CHAMBER_TRANSPORTS[self.protocol]
        if self.transport.kind not in allowed:
            raise FieldValueError(
                ("transport", "kind"),
                f"protocol {self.protocol} runs over {' or '.join(allowed)} (got {self.transport.kind})",
            )
        if self.protocol == "espec_p300" and "profile" in self.model_fields_set:
            raise FieldValueError(("profile",), "protocol espec_p300 has no register profile; leave it out")
        return self


class TableLimits(StrictModel):
    max_rate_dps: PositiveFloat
    max_accel_dps2: PositiveFloat
    # None: slip ring, the table may turn forever. A number: a cabled IMU, |unwrapped angle| bound.
    max_total_angle_deg: PositiveFloat | None = None


class TableSection(StrictModel):
    """What fogcal reads of every table section, whatever its driver."""

    driver: str = "modbus"
    model: NonEmptyStr
    serial_number: NonEmptyStr
    # docs/mcap-format.md: /table/state is polled at >= 10 Hz while recording.
    poll_period_s: Annotated[float, Field(gt=0, le=0.1)] = 0.1
    limits: TableLimits

    @field_validator("driver")
    @classmethod
    def _driver(cls, value: str) -> str:
        return _installed_driver("table", value)


class PluginTable(TableSection, _PluginSection):
    pass


class Table(TableSection):
    """The built-in driver, ``modbus``: a Modbus table described by a profile."""

    driver: Literal["modbus"] = "modbus"
    transport: Annotated[TcpTransport | RtuTransport, Field(discriminator="kind")]
    profile: str = DEFAULT_TABLE_PROFILE
    timeout_s: PositiveFloat = 1.0
    retries: Annotated[int, Field(ge=0, le=20)] = 3
    # The table's watchdog register is u16 milliseconds.
    watchdog_timeout_s: Annotated[float, Field(ge=0.01, le=65.535)] = 1.0
    heartbeat_period_s: PositiveFloat = 0.2

    @field_validator("profile")
    @classmethod
    def _profile(cls, value: str, info: ValidationInfo) -> str:
        return _profile_reference(value, info, "table")

    @model_validator(mode="after")
    def _heartbeat_beats_watchdog(self) -> Table:
        # Two heartbeats per watchdog period, so one late beat does not trip a controlled stop.
        if self.heartbeat_period_s >= self.watchdog_timeout_s / 2:
            raise FieldValueError(
                ("heartbeat_period_s",),
                f"must be < watchdog_timeout_s / 2 ({self.watchdog_timeout_s / 2:g}) "
                f"(got {self.heartbeat_period_s:g})",
            )
        return self


class Fixture(StrictModel):
    model: NonEmptyStr
    serial_number: NonEmptyStr


class _OperatorBase(StrictModel):
    """What fogcal reads of every operator section, whatever its kind."""

    kind: str
    name: NonEmptyStr
    # Run on each prompt, no shell; every "{message}" in a token is replaced by the prompt text.
    notify: list[NonEmptyStr] | None = None

    @field_validator("notify")
    @classmethod
    def _notify(cls, value: list[str] | None) -> list[str] | None:
        if value is not None and not value:
            raise ValueError("must list the program and its arguments, or be left out")
        return value

    @field_validator("kind")
    @classmethod
    def _kind(cls, value: str) -> str:
        return _installed_driver("operator", value)


class PluginOperator(_OperatorBase, _PluginSection):
    pass


class TerminalOperator(_OperatorBase):
    """A person at the terminal confirms each pose."""

    kind: Literal["terminal"]


class WebOperator(_OperatorBase):
    """A person confirms each pose in the web console's page (docs/web-console.md)."""

    kind: Literal["web"]


class CommandOperator(_OperatorBase):
    """A program changes the pose: ``argv`` run with every "{pose}" replaced (e.g. ``+X``), no shell."""

    kind: Literal["command"]
    argv: Annotated[list[NonEmptyStr], Field(min_length=1)]
    timeout_s: PositiveFloat = 600.0

    @field_validator("argv")
    @classmethod
    def _argv(cls, value: list[str]) -> list[str]:
        return _argv_reference(value, "{pose}", required=True)


class FixtureOperator(_OperatorBase):
    """A motorised fixture (or the simulated one) reached over TCP."""

    kind: Literal["fixture"]
    host: NonEmptyStr
    port: TcpPort
    timeout_s: PositiveFloat = 600.0


class Uncertainty(StrictModel):
    """The systematic budget (docs/fitter.md, §8), combined with the fit's σ on the certificate.

    Each a standard uncertainty (1σ; a bound ±a of a rectangular distribution is a/√3):
    ``misalignment_urad`` the fixture's face orthogonality, ``gyro_scale_factor_ppm`` the table's rate
    accuracy, ``time_base_ppm`` the time base, ``accel_scale_factor_ppm`` the local gravity value,
    ``gyro_bias_dph`` and ``accel_bias_ug`` on the biases.
    """

    misalignment_urad: FiniteNonNegativeFloat = 0.0
    gyro_scale_factor_ppm: FiniteNonNegativeFloat = 0.0
    accel_scale_factor_ppm: FiniteNonNegativeFloat = 0.0
    gyro_bias_dph: FiniteNonNegativeFloat = 0.0
    accel_bias_ug: FiniteNonNegativeFloat = 0.0
    time_base_ppm: FiniteNonNegativeFloat = 0.0


ImuUnion = Annotated[
    Annotated[Imu, Tag("frames")] | Annotated[PluginImu, Tag("plugin")],
    _driver_tag("imu", "driver", "frames"),
]
# Units on one fixture: the hexahedron fixtures in use carry up to eight.
MAX_UNITS = 8


class Station(StrictModel):
    """A validated station file."""

    name: NonEmptyStr
    latitude_deg: Annotated[float, Field(ge=-90.0, le=90.0)]
    height_m: Annotated[float, Field(ge=-500.0, le=9000.0)]
    # Measured local gravity; None: WGS-84 normal gravity from latitude and height.
    gravity_mps2: Annotated[float, Field(ge=9.7, le=9.9)] | None = None
    # The units under test: ``imus`` lists 1 to MAX_UNITS of them; ``imu`` is the older one-unit form and
    # means a list of one. ``imus`` comes first so that a problem in its first unit is reported there.
    imus: Annotated[list[ImuUnion], Field(min_length=1, max_length=MAX_UNITS)] | None = None
    imu: ImuUnion
    chamber: Annotated[
        Annotated[Chamber, Tag("modbus")]
        | Annotated[Chamber, Tag("espec_p300")]
        | Annotated[PluginChamber, Tag("plugin")],
        _driver_tag("chamber", "driver", "modbus"),
    ]
    table: Annotated[
        Annotated[Table, Tag("modbus")] | Annotated[PluginTable, Tag("plugin")],
        _driver_tag("table", "driver", "modbus"),
    ]
    fixture: Fixture | None = None
    operator: Annotated[
        Annotated[TerminalOperator, Tag("terminal")]
        | Annotated[CommandOperator, Tag("command")]
        | Annotated[FixtureOperator, Tag("fixture")]
        | Annotated[WebOperator, Tag("web")]
        | Annotated[PluginOperator, Tag("plugin")],
        _driver_tag("operator", "kind", None),
    ]
    uncertainty: Uncertainty = Uncertainty()
    # Campaign-clock seconds per real second: 1 for a lab. A station printed by ``fogcal simulate
    # --speed X`` says X, so that ``fogcal run`` keeps time with the simulated hardware.
    clock_speed: Annotated[float, Field(gt=0, le=10_000)] = 1.0

    @model_validator(mode="wrap")
    @classmethod
    def _one_form_of_units(cls, data: Any, handler: ModelWrapValidatorHandler[Station]) -> Station:
        """``imu`` or ``imus``, not both; with ``imus`` the first unit is also ``imu`` (what a one-unit
        reader of the station, such as ``fogcal imu``, talks to), its problems reported once, at ``imus``."""
        if not isinstance(data, dict) or "imus" not in data:
            return handler(data)
        if "imu" in data:
            raise FieldValueError(("imus",), "give either imu (one unit) or imus (a list of units), not both")
        units = data["imus"]
        if not isinstance(units, list) or not units:
            raise FieldValueError(("imus",), f"must list 1 to {MAX_UNITS} units (got {units!r})")
        try:
            return handler({**data, "imu": units[0]})
        except ValidationError as exc:
            errors = [e for e in exc.errors() if e["loc"][:1] != ("imu",)]
            raise ValidationError.from_exception_data(exc.title, errors) from None  # type: ignore[arg-type]

    @model_validator(mode="after")
    def _units_distinct(self) -> Station:
        serials = [unit.serial_number for unit in self.units]
        for i, serial in enumerate(serials):
            if serial in serials[:i]:
                raise FieldValueError(
                    ("imus", i, "serial_number"), f"{serial!r} is already a unit's: serials must differ"
                )
        return self

    @model_validator(mode="after")
    def _cabled_imu_bounds_the_table(self) -> Station:
        if any(unit.cabled for unit in self.units) and self.table.limits.max_total_angle_deg is None:
            raise FieldValueError(
                ("table", "limits", "max_total_angle_deg"),
                "a cabled IMU (imu.cabled: true) needs a bound on the unwrapped table angle",
            )
        return self

    @property
    def units(self) -> tuple[Imu | PluginImu, ...]:
        """Every unit under test, in the file's order (one for a station with ``imu:``)."""
        return tuple(self.imus) if self.imus is not None else (self.imu,)

    # Where it was read from (file, the line of each key, its directory): a driver's factory reports
    # a problem in its section at its line.
    _source: tuple[str, dict[PathKey, int], Path | None] = PrivateAttr(default=("station", {}, None))

    @property
    def source(self) -> tuple[str, dict[PathKey, int], Path | None]:
        return self._source


def load_station(path: str | Path) -> Station:
    """Read and validate a station file; any problem is a one-line :class:`~drivers.config.ConfigError`."""
    path = Path(path)
    data, lines = read_yaml(path)
    station = validate_data(Station, data, path, lines, {"base_dir": path.parent})
    station._source = (str(path), lines, path.parent)
    return station
