"""Thermal chambers: the :class:`Chamber` interface and its Modbus implementation driven by a profile.

A chamber profile (``drivers/profiles/chamber/*.yaml``, see ``docs/chamber-profiles.md``) is a register
map whose ``device`` section names the fields that play each role::

    device:
      air_c: air_c                      # process value, °C
      setpoint_c: setpoint_c            # writable; its minimum/maximum bound every set point
      mode: control_mode                # optional enum whose names are chamber modes (auto/off/manual)
      alarm: {field: alarm_1_state, inactive: [61, 88, 12]}   # optional; raw values that mean "no alarm"
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from pydantic import Field

from drivers.clock import Clock
from drivers.config import ConfigError, StrictModel, format_field, line_of
from drivers.modbus import ModbusLink
from drivers.regmap import RegisterField, RegisterMap

CHAMBER_MODES = ("auto", "off", "manual")
_INTEGER_TYPES = ("u16", "i16", "u32", "i32", "u64", "i64", "bits")


@dataclass(frozen=True)
class ChamberState:
    """One poll of the chamber: air temperature, set point, mode, alarm (0 = none), time of the reply."""

    air_c: float
    setpoint_c: float
    mode: str
    alarm: int
    t_ns: int


class Chamber(Protocol):
    """A thermal chamber. ``set_setpoint`` and ``set_mode`` return once the controller holds the new
    value (read back); a value the chamber cannot take raises ValueError before anything is sent."""

    async def connect(self) -> None: ...

    async def close(self) -> None: ...

    async def read_state(self) -> ChamberState: ...

    async def set_setpoint(self, setpoint_c: float) -> None: ...

    async def set_mode(self, mode: str) -> None: ...


class AlarmRole(StrictModel):
    field: str = Field(min_length=1)
    inactive: list[int] = Field(default=[0], min_length=1)


class ChamberRoles(StrictModel):
    """The ``device`` section of a chamber profile."""

    air_c: str = Field(min_length=1)
    setpoint_c: str = Field(min_length=1)
    mode: str | None = None
    alarm: AlarmRole | None = None


@dataclass(frozen=True)
class ChamberFields:
    """The resolved fields of a chamber profile."""

    air: RegisterField
    setpoint: RegisterField
    mode: RegisterField | None
    alarm: RegisterField | None
    alarm_inactive: frozenset[int]
    #: The value a controller without an active alarm reads (the first ``inactive`` value).
    alarm_idle: int


def chamber_fields(regmap: RegisterMap) -> ChamberFields:
    """Validate the chamber roles of ``regmap``; ConfigError naming file, line and field otherwise."""
    roles = regmap.device_section(ChamberRoles)
    air = regmap.check_field(roles.air_c, ("device", "air_c"))
    setpoint = regmap.check_field(roles.setpoint_c, ("device", "setpoint_c"), writable=True)
    for role, found in (("air_c", air), ("setpoint_c", setpoint)):
        if found.type == "enum" or found.type == "bits":
            raise _role_error(regmap, (role,), f"field {found.name!r} must be numeric (is {found.type})")
    mode = None
    if roles.mode is not None:
        mode = regmap.check_field(roles.mode, ("device", "mode"), writable=True)
        if mode.type != "enum" or mode.enum is None:
            raise _role_error(regmap, ("mode",), f"field {mode.name!r} must be an enum (is {mode.type})")
        unknown = sorted(set(mode.enum) - set(CHAMBER_MODES))
        if unknown:
            raise _role_error(
                regmap,
                ("mode",),
                f"enum names of {mode.name!r} must be chamber modes "
                f"{', '.join(CHAMBER_MODES)} (got {unknown})",
            )
    alarm = None
    inactive: frozenset[int] = frozenset({0})
    idle = 0
    if roles.alarm is not None:
        alarm = regmap.check_field(roles.alarm.field, ("device", "alarm", "field"))
        if alarm.type not in _INTEGER_TYPES or alarm.scale != 1.0:
            raise _role_error(regmap, ("alarm", "field"), f"field {alarm.name!r} must be an unscaled integer")
        inactive = frozenset(roles.alarm.inactive)
        idle = roles.alarm.inactive[0]
    return ChamberFields(air, setpoint, mode, alarm, inactive, idle)


def _role_error(regmap: RegisterMap, where: tuple[str, ...], message: str) -> ConfigError:
    path = ("device", *where)
    return ConfigError(regmap.source, line_of(regmap.lines, path), format_field(path), message)


class ModbusChamber:
    """A chamber controller on a :class:`ModbusLink`, described by a chamber profile."""

    def __init__(self, link: ModbusLink, regmap: RegisterMap, clock: Clock) -> None:
        self.link = link
        self.regmap = regmap
        self.clock = clock
        self.fields = chamber_fields(regmap)
        names = [self.fields.air.name, self.fields.setpoint.name]
        if self.fields.mode is not None:
            names.append(self.fields.mode.name)
        if self.fields.alarm is not None:
            names.append(self.fields.alarm.name)
        self._poll_names = names

    @property
    def setpoint_range_c(self) -> tuple[float | None, float | None]:
        return self.fields.setpoint.minimum, self.fields.setpoint.maximum

    @property
    def modes(self) -> tuple[str, ...]:
        """The modes this controller can be put in."""
        if self.fields.mode is None or self.fields.mode.enum is None:
            return ("auto",)
        return tuple(self.fields.mode.enum)

    async def connect(self) -> None:
        await self.link.connect()

    async def close(self) -> None:
        await self.link.close()

    async def read_state(self) -> ChamberState:
        values = await self.link.read_fields(self.regmap, self._poll_names)
        t_ns = self.clock.now_ns()
        # A controller without a mode register (F4 legacy without a run event) is always controlling.
        mode = "auto" if self.fields.mode is None else str(values[self.fields.mode.name])
        alarm = 0
        if self.fields.alarm is not None:
            raw = int(values[self.fields.alarm.name])
            alarm = 0 if raw in self.fields.alarm_inactive else raw
        return ChamberState(
            air_c=float(values[self.fields.air.name]),
            setpoint_c=float(values[self.fields.setpoint.name]),
            mode=mode,
            alarm=alarm,
            t_ns=t_ns,
        )

    async def set_setpoint(self, setpoint_c: float) -> None:
        low, high = self.setpoint_range_c
        if (
            setpoint_c != setpoint_c
            or (low is not None and setpoint_c < low)
            or (high is not None and setpoint_c > high)
        ):
            span = f"{'' if low is None else f'{low:g}'}..{'' if high is None else f'{high:g}'}"
            raise ValueError(
                f"{self.link.name}: set point {setpoint_c:g} °C is outside the chamber's range {span} °C "
                f"({self.regmap.name})"
            )
        await self.link.write_field(self.regmap, self.fields.setpoint.name, setpoint_c, verify=True)

    async def set_mode(self, mode: str) -> None:
        if mode not in self.modes:
            raise ValueError(
                f"{self.link.name}: mode {mode!r} is not available on {self.regmap.name} "
                f"(available: {', '.join(self.modes)})"
            )
        if self.fields.mode is None:
            return
        await self.link.write_field(self.regmap, self.fields.mode.name, mode, verify=True)
