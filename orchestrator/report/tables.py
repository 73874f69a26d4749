"""The report's tables, as rows of display values (the template only lays them out)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel

from orchestrator.report.format import (
    AXES,
    COMPARED_METHODS,
    FAMILY_TITLES,
    METHOD_LABELS,
    NS_PER_S,
    decimals_for,
    duration_text,
    element_label,
    element_name,
    family_elements,
    fixed,
    is_number,
    significant,
)
from orchestrator.report.load import by_family, element_value, family_value
from procedures.coefficients import MODELLED_FAMILIES, POINT_FAMILIES
from procedures.estimate.noise import NoiseResult
from procedures.model.calibration_json import Calibration, Noise


@dataclass(frozen=True)
class Cell:
    """A number in a table: ``text`` as shown, ``value`` exactly as in the source file (or ``None``)."""

    text: str
    value: float | None = None
    css: str = ""


@dataclass(frozen=True)
class CoefficientRow:
    family: str
    quantity: str
    element: str
    unit: str
    name: str
    value: Cell
    sigma: Cell
    expanded: Cell
    truth: Cell | None
    error: Cell | None
    unobservable: bool


def point_rows(point: Mapping[str, Any], truth_point: Mapping[str, Any] | None) -> list[CoefficientRow]:
    """Every coefficient of a point with its σ, its expanded uncertainty and (dry-run) the truth."""
    rows: list[CoefficientRow] = []
    unobservable = set(point.get("unobservable") or [])
    families = [*POINT_FAMILIES, "lever_arm_m"]
    for family in families:
        quantity, unit = FAMILY_TITLES[family]
        for index in family_elements(family):
            name = element_name(family, index)
            value = family_value(point, family, index)
            sigma = family_value(point, family, index, "sigma")
            expanded = family_value(point, family, index, "expanded_uncertainty_k2")
            decimals = decimals_for(sigma)
            is_unobservable = name in unobservable
            value_text = (
                fixed(value, decimals)
                if value is not None
                else ("unobservable" if is_unobservable else "not estimated")
            )
            truth_value = family_value(truth_point, family, index) if truth_point is not None else None
            truth_cell = error_cell = None
            if truth_point is not None:
                truth_cell = Cell(fixed(truth_value, decimals), truth_value)
                if value is not None and truth_value is not None:
                    error = value - truth_value
                    ratio = abs(error) / expanded if expanded else None
                    css = "bad" if ratio is not None and ratio > 1.0 else ""
                    error_cell = Cell(fixed(error, decimals), None, css)
                else:
                    error_cell = Cell("—")
            rows.append(
                CoefficientRow(
                    family=family,
                    quantity=quantity,
                    element=element_label(family, index),
                    unit=unit,
                    name=name,
                    value=Cell(value_text, value, "unobservable" if is_unobservable else ""),
                    sigma=Cell(significant(sigma), sigma),
                    expanded=Cell(significant(expanded), expanded),
                    truth=truth_cell,
                    error=error_cell,
                    unobservable=is_unobservable,
                )
            )
    return rows


@dataclass(frozen=True)
class CheckRow:
    scope: str
    name: str
    value: str
    limit: str
    passed: bool | None


def check_rows(scope: str, checks: Mapping[str, Any]) -> list[CheckRow]:
    rows = []
    for name, check in checks.items():
        check = check if isinstance(check, dict) else {}
        value, limit = check.get("value"), check.get("limit")
        rows.append(
            CheckRow(
                scope,
                name,
                significant(value, 3) if is_number(value) else "—",
                significant(limit, 3) if is_number(limit) else "—",
                check.get("pass") if isinstance(check.get("pass"), bool) else None,
            )
        )
    return rows


def check_matrix(checks: Sequence[CheckRow]) -> tuple[list[str], list[tuple[str, list[CheckRow | None]]]]:
    """(scopes, rows of (check name, the check in each scope or ``None``)): every check at a glance."""
    scopes = list(dict.fromkeys(c.scope for c in checks))
    names = list(dict.fromkeys(c.name for c in checks))
    found = {(c.name, c.scope): c for c in checks}
    return scopes, [(name, [found.get((name, scope)) for scope in scopes]) for name in names]


@dataclass(frozen=True)
class IntegrityRow:
    point: str
    segments: int
    frames: int
    rejected: int
    lost: int
    retries: int
    flagged: int


def integrity_by_point(rows: Sequence[SegmentRow]) -> list[IntegrityRow]:
    """The segment table summed per point (``-1``: the warm-up, outside any point)."""
    summary = []
    for point in dict.fromkeys(r.point for r in rows):
        members = [r for r in rows if r.point == point]
        summary.append(
            IntegrityRow(
                "warm-up" if point == "-1" else point,
                len(members),
                sum(r.frames for r in members),
                sum(r.rejected for r in members),
                sum(r.lost for r in members),
                sum(r.retries for r in members),
                sum(1 for r in members if r.flagged),
            )
        )
    return summary


def _procedure_choice(procedure: Mapping[str, Any] | None, family: str) -> tuple[str, str]:
    """(the procedure's choice for ``family``, where it came from)."""
    model = (procedure or {}).get("temperature_model") or {}
    if model.get("misalignment") == "constant" and family.endswith("misalignment_urad"):
        return "constant", "temperature_model.misalignment: constant"
    families = model.get("families") or {}
    if family in families:
        return str(families[family]), f"temperature_model.families.{family}"
    if "method" in model:
        return str(model["method"]), "temperature_model.method"
    return "pli", "the default, the seed's method"


def _family_score(loo: Any) -> float | None:
    values = np.asarray(
        [v for v in np.ravel(np.asarray(loo, dtype=object)) if is_number(v)], dtype=np.float64
    )
    return float(np.sqrt(np.mean(values**2))) if values.size else None


@dataclass(frozen=True)
class ModelRow:
    family: str
    title: str
    unit: str
    method: str
    reason: str
    loo: list[Cell]


def model_rows(calibration: Calibration, procedure: Mapping[str, Any] | None) -> list[ModelRow]:
    """The method chosen per family, why, and the leave-one-out RMS of every candidate."""
    rows = []
    for family in MODELLED_FAMILIES:
        family_model = by_family(calibration.temperature_model.families, family)
        method = str(family_model.method)
        choice, source = _procedure_choice(procedure, family)
        loo = family_model.loo_rms.model_dump()
        scores = {m: _family_score(loo.get(m)) for m in (*COMPARED_METHODS, "constant")}
        if choice == "auto":
            best = min((s, m) for m, s in scores.items() if s is not None and m in COMPARED_METHODS)
            reason = (
                f"auto ({source}): lowest leave-one-out RMS, {significant(best[0], 3)} "
                f"{FAMILY_TITLES[family][1]}"
            )
        else:
            reason = f"set by the procedure: {METHOD_LABELS.get(choice, choice)} ({source})"
        rows.append(
            ModelRow(
                family,
                FAMILY_TITLES[family][0],
                FAMILY_TITLES[family][1],
                METHOD_LABELS.get(method, method),
                reason,
                [
                    Cell(
                        significant(scores[m], 3) if scores[m] is not None else "n/a",
                        scores[m],
                        "chosen" if m == method else "",
                    )
                    for m in (*COMPARED_METHODS, "constant")
                ],
            )
        )
    return rows


@dataclass(frozen=True)
class ValidationRow:
    family: str
    element: str
    unit: str
    errors: list[Cell]


def validation_rows(calibration: Calibration) -> list[ValidationRow]:
    """The model's RMS error at the validation point(s), per element and method."""
    errors = calibration.temperature_model.quality.validation_error
    if not isinstance(errors, BaseModel):
        return []
    rows = []
    for family in MODELLED_FAMILIES:
        per_method = by_family(errors, family).model_dump()
        for index in family_elements(family):
            cells = []
            for method in COMPARED_METHODS:
                value = element_value(per_method.get(method), index)
                cells.append(Cell(significant(value, 3), value))
            rows.append(
                ValidationRow(
                    FAMILY_TITLES[family][0], element_label(family, index), FAMILY_TITLES[family][1], cells
                )
            )
    return rows


@dataclass(frozen=True)
class SegmentRow:
    segment_id: str
    point: str
    pose: str
    kind: str
    rate: str
    duration: str
    frames: int
    rejected: int
    lost: int
    retries: int
    reconnects: str
    loss: str
    flagged: bool


def _count(value: Any) -> int:
    return int(value) if is_number(value) else 0


def segment_rows(segments: Iterable[Mapping[str, Any]]) -> list[SegmentRow]:
    rows = []
    for s in sorted(segments, key=lambda s: (_count(s.get("start_ns")), str(s.get("segment_id")))):
        frames, rejected, lost = _count(s.get("frames")), _count(s.get("rejected")), _count(s.get("lost"))
        # A frame rejected by its checksum also leaves a gap in the sequence: it is counted in lost.
        expected = frames + lost
        loss = lost / expected if expected else 0.0
        rate = s.get("commanded_rate_dps")
        reconnects = s.get("reconnects")
        rows.append(
            SegmentRow(
                segment_id=str(s.get("segment_id", "?")),
                point=str(s.get("point", "")),
                pose=str(s.get("pose", "")),
                kind=str(s.get("kind", "")),
                rate=f"{rate:+g}" if is_number(rate) and s.get("kind") == "rate" else "",
                duration=duration_text((_count(s.get("end_ns")) - _count(s.get("start_ns"))) / NS_PER_S),
                frames=frames,
                rejected=rejected,
                lost=lost,
                retries=_count(s.get("retries")),
                reconnects=str(_count(reconnects)) if reconnects is not None else "n/r",
                loss=f"{loss:.3%}",
                flagged=rejected + lost > 0 or _count(s.get("retries")) > 0,
            )
        )
    return rows


@dataclass(frozen=True)
class EventRow:
    time: str
    elapsed_h: str
    kind: str
    text: str


def equipment_rows(station: Mapping[str, Any] | None) -> list[tuple[str, str, str, str]]:
    """(role, model, serial, detail) for each device the station file names."""
    if station is None:
        return []
    rows = []
    for role, key in (
        ("IMU", "imu"),
        ("Thermal chamber", "chamber"),
        ("Rate table", "table"),
        ("Fixture", "fixture"),
    ):
        device = station.get(key)
        if not isinstance(device, dict):
            continue
        detail = []
        if key == "imu":
            detail = [
                f"{device.get('rate_hz')} Hz",
                f"layout {device.get('frame_layout')}",
                "cabled" if device.get("cabled") else "slip ring",
            ]
        elif key == "chamber":
            limits = device.get("limits") or {}
            detail = [
                f"profile {device.get('profile', 'watlow_f4t')}",
                f"{limits.get('min_c')}…{limits.get('max_c')} °C",
            ]
        elif key == "table":
            limits = device.get("limits") or {}
            detail = [
                f"profile {device.get('profile', 'fogcal_table_v1')}",
                f"≤ {limits.get('max_rate_dps')} °/s",
            ]
        transport = device.get("transport")
        if isinstance(transport, dict):
            detail.append(f"{transport.get('kind')}")
        rows.append(
            (
                role,
                str(device.get("model", "—")),
                str(device.get("serial_number", "—")),
                ", ".join(str(d) for d in detail),
            )
        )
    return rows


def noise_rows(
    calibration_noise: Noise | None, computed: NoiseResult | None, truth: Mapping[str, Any] | None
) -> list[tuple[str, str, list[str], list[str], list[str]]]:
    """(term, unit, from calibration.json, from the record, truth) per IEEE 952 noise term."""
    computed_json = computed.to_json() if computed is not None else {}
    truth_keys = {
        "gyro_arw_deg_rthr": ("gyro", "arw_deg_rthr"),
        "gyro_bias_instability_dph": ("gyro", "bias_instability_dph"),
        "gyro_rate_random_walk_dph_rthr": ("gyro", "rate_random_walk_dph_rthr"),
        "accel_vrw_mps_rthr": ("accel", "vrw_mps_rthr"),
        "accel_bias_instability_ug": ("accel", "bias_instability_ug"),
    }
    terms = (
        ("gyro_arw_deg_rthr", "Gyro angle random walk", "°/√h"),
        ("gyro_bias_instability_dph", "Gyro bias instability", "°/h"),
        ("gyro_bias_instability_tau_s", "  at τ", "s"),
        ("gyro_rate_random_walk_dph_rthr", "Gyro rate random walk", "°/h/√h"),
        ("accel_vrw_mps_rthr", "Accelerometer velocity random walk", "m/s/√h"),
        ("accel_bias_instability_ug", "Accelerometer bias instability", "µg"),
        ("accel_bias_instability_tau_s", "  at τ", "s"),
    )
    rows = []
    for key, label, unit in terms:

        def texts(values: Any) -> list[str]:
            if isinstance(values, dict):
                values = [values.get(a) for a in AXES]
            if not isinstance(values, list):
                return ["—"] * 3
            return [significant(v, 3) if is_number(v) else "—" for v in values[:3]]

        truth_values: Any = None
        if truth is not None and key in truth_keys:
            sensor, name = truth_keys[key]
            truth_values = (truth.get(sensor) or {}).get(name)
            if is_number(truth_values):
                truth_values = [truth_values] * 3
        rows.append(
            (
                label,
                unit,
                texts(getattr(calibration_noise, key).root if calibration_noise is not None else None),
                texts(computed_json.get(key)),
                texts(truth_values),
            )
        )
    return rows


@dataclass(frozen=True)
class ThermalRateTable:
    """A point's thermal-rate estimate: per axis (axis, coefficient, σ, applied, applied σ, resolved) and
    the windows' IMU temperature rates (segment id, °C/min)."""

    axes: list[tuple[str, str, str, str, str, bool]]
    blocks: int
    windows: list[tuple[str, str]]


def thermal_rate_table(point: Mapping[str, Any]) -> ThermalRateTable | None:
    thermal = point.get("thermal_rate")
    if not isinstance(thermal, Mapping):
        return None
    prior: Any = thermal.get("prior_dph_per_cpm")
    prior_dph_per_cpm = float(prior) if is_number(prior) else 0.0

    def texts(key: str) -> list[str]:
        values = thermal.get(key) or [None] * 3
        return [significant(v, 3) if is_number(v) else "—" for v in values]

    coefficient, sigma = texts("coefficient_dph_per_cpm"), texts("sigma_dph_per_cpm")
    applied, applied_sigma = texts("applied_dph_per_cpm"), texts("applied_sigma_dph_per_cpm")
    sigmas = thermal.get("sigma_dph_per_cpm") or [None] * 3
    axes = [
        (
            AXES[i],
            coefficient[i],
            sigma[i],
            applied[i],
            applied_sigma[i],
            bool(is_number(sigmas[i]) and float(sigmas[i]) < prior_dph_per_cpm),
        )
        for i in range(3)
    ]
    windows = [
        (str(segment), fixed(rate, 4) if is_number(rate) else "—")
        for segment, rate in (thermal.get("window_rates_c_per_min") or {}).items()
    ]
    return ThermalRateTable(axes, int(thermal.get("blocks") or 0), windows)
