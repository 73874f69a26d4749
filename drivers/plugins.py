"""Device drivers found through Python entry points: the station's ``driver:`` (and the operator's
``kind:``) names one (docs/station.md, "Drivers and plug-ins").

Each device kind has an entry-point group; fogcal's own drivers register in it the same way a plug-in
package does (``pyproject.toml``), so a name the station file gives is looked up in one place:

========  ====================  =================================================
section   group                 the factory returns
========  ====================  =================================================
chamber   ``fogcal.chambers``   a :class:`drivers.chamber.Chamber`
table     ``fogcal.tables``     a :class:`drivers.table.RateTable`
imu       ``fogcal.imus``       a :class:`drivers.imu.ImuSource`
operator  ``fogcal.operators``  a :class:`drivers.operator.Operator`
========  ====================  =================================================

An entry point loads a factory (:class:`DriverFactory`): a callable given its station section as a
mapping and a :class:`DriverContext`, returning the device. A factory does no I/O (``connect()`` or
``start()`` does), so that ``fogcal check`` can build the devices to validate their sections.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Literal, Protocol, TypeVar

from pydantic import BaseModel, ValidationError

from drivers.clock import Clock
from drivers.config import PathKey, validation_to_config_error
from drivers.imu import LAB_READ_POLICY, ReadPolicy

Kind = Literal["chamber", "table", "imu", "operator"]

GROUPS: dict[Kind, str] = {
    "chamber": "fogcal.chambers",
    "table": "fogcal.tables",
    "imu": "fogcal.imus",
    "operator": "fogcal.operators",
}

SettingsT = TypeVar("SettingsT", bound=BaseModel)


class LinkCounters(Protocol):
    """What the campaign totals of a device's link (``ModbusCounters`` has them)."""

    retries: int
    reconnects: int


@dataclass
class DriverContext:
    """What a factory receives besides its section.

    ``clock``: the campaign clock every time and sleep of the device must use (a virtual one in a
    dry-run). ``read_policy``: how an IMU reads its stream (the simulated lab injects its own). ``file``,
    ``lines``, ``prefix``: where the section is in the station file, so that :meth:`validate` reports
    ``FILE:LINE: table.port: ...``. ``base_dir``: relative paths of the section are relative to it.
    """

    clock: Clock
    read_policy: ReadPolicy = LAB_READ_POLICY
    file: str = "station"
    lines: Mapping[PathKey, int] = field(default_factory=dict)
    prefix: PathKey = ()
    base_dir: Path | None = None
    links: list[LinkCounters] = field(default_factory=list)

    def validate(self, model: type[SettingsT], section: Mapping[str, Any]) -> SettingsT:
        """``section`` as ``model`` (a pydantic model); a problem is a one-line ``ConfigError`` (exit 2)."""
        try:
            return model.model_validate(dict(section), context={"base_dir": self.base_dir})
        except ValidationError as exc:
            raise validation_to_config_error(exc, self.file, self.lines, self.prefix) from None

    def count_link(self, counters: LinkCounters) -> None:
        """Add a link's retries and reconnects to the campaign's (``run.json``, the report)."""
        self.links.append(counters)


class DriverFactory(Protocol):
    """What an entry point of a ``fogcal.*`` group loads.

    ``section``: the device's station section as a mapping, the keys the file gives (fogcal's common
    keys of docs/station.md, such as ``model`` and ``limits``, and the driver's own); validate it with
    ``context.validate``.
    Returns the device, not yet connected: build it without I/O.
    """

    def __call__(self, section: Mapping[str, Any], context: DriverContext) -> Any: ...


def installed(kind: Kind) -> list[str]:
    """The driver names installed for ``kind``, sorted."""
    return sorted({ep.name for ep in entry_points(group=GROUPS[kind])})


def factory(kind: Kind, name: str) -> DriverFactory:
    """The factory registered as ``name`` for ``kind``; KeyError when none is installed."""
    found = [ep for ep in entry_points(group=GROUPS[kind]) if ep.name == name]
    if not found:
        raise KeyError(name)
    loaded: DriverFactory = found[0].load()
    return loaded


def not_installed(kind: Kind, name: str) -> str:
    """The one-line reason ``name`` is not a driver of ``kind``, naming those installed."""
    names = installed(kind)
    # fogcal's own drivers are entry points too: an installation from before they were has none.
    hint = "" if names else " (none: reinstall fogcal, which registers its own drivers)"
    return f"allowed: {', '.join(names)}{hint} (got {name!r})"
