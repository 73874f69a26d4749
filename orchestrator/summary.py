"""``summary.json`` of a campaign of several units (docs/campaign-directory.md): each unit's status,
the campaign's lab hours and the lab hours per unit.

Written by the engine's last step and again after ``fogcal resume DIR --unit SERIAL`` completes a unit
that had failed; read from the units' directories, so that both write the same file.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from drivers.clock import NS_PER_S
from drivers.station import Station
from orchestrator.campaign_dir import SUMMARY_FORMAT, CampaignDir, to_strict_json, write_atomic
from procedures.model.calibration_json import Calibration

NS_PER_H = 3600 * NS_PER_S


def build_summary(
    root: Path, station: Station, start_ns: int, end_ns: int, failures: Mapping[str, str]
) -> dict[str, Any]:
    """The summary of the campaign in ``root``: ``failures`` the reason of each unit that failed (by
    serial) and has no calibration since; the span from ``start_ns`` to the latest of ``end_ns`` and
    the units' calibrations."""
    files = CampaignDir(root)
    units = []
    for section in station.units:
        unit_dir = files.unit(section.serial_number)
        calibration = (
            Calibration.load(CampaignDir(unit_dir).calibration)
            if CampaignDir(unit_dir).calibration.is_file()
            else None
        )
        entry: dict[str, Any] = {
            "serial": section.serial_number,
            "model": section.model,
            "directory": unit_dir.relative_to(root).as_posix(),
            "lever_arm_guess_m": None if section.lever_arm_m is None else list(section.lever_arm_m),
        }
        if calibration is None:
            reason = failures.get(section.serial_number, "no calibration")
            entry.update(status="failed", failures=[reason], lever_arm_m=None)
        else:
            found = calibration.quality_failures()
            fitted = [p.lever_arm_m.root for p in calibration.points if p.lever_arm_m is not None]
            end_ns = max(end_ns, calibration.campaign.end_ns)
            entry.update(
                status="quality failed" if found else "completed",
                failures=found,
                # Elements the fit could not determine (null) are left out of the mean.
                lever_arm_m=_mean_vector(fitted) if fitted else None,
            )
        units.append(entry)
    lab_hours = (end_ns - start_ns) / NS_PER_H
    return {
        "format": SUMMARY_FORMAT,
        "campaign": {"start_ns": start_ns, "end_ns": end_ns},
        "lab_hours": lab_hours,
        "lab_hours_per_unit": lab_hours / len(units),
        "units": units,
    }


def write_summary(
    root: Path, station: Station, start_ns: int, end_ns: int, failures: Mapping[str, str]
) -> Path:
    """Write ``root/summary.json`` (atomically) from :func:`build_summary`."""
    path = CampaignDir(root).summary
    write_atomic(
        path, to_strict_json(build_summary(root, station, start_ns, end_ns, failures)).decode() + "\n"
    )
    return path


def _mean_vector(vectors: list[list[float | None]]) -> list[float | None]:
    """The element-wise mean of vectors with undetermined (null) elements left out; null where none is."""
    means: list[float | None] = []
    for column in zip(*vectors, strict=True):
        known = [v for v in column if v is not None]
        means.append(sum(known) / len(known) if known else None)
    return means
