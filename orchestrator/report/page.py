"""The page: everything the template shows, rendered into one self-contained HTML file."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import jinja2

from orchestrator.campaign_dir import CampaignDir, write_atomic
from orchestrator.report.format import (
    COMPARED_METHODS,
    METHOD_LABELS,
    NS_PER_S,
    duration_text,
    fixed,
    hours_since,
    iso_time,
    significant,
)
from orchestrator.report.labtime import lab_time_rows, soak_decision_rows
from orchestrator.report.load import ReportData, load_campaign
from orchestrator.report.plots import Plot, allan_plot, draw_model_plots, timeline_plot
from orchestrator.report.tables import (
    CheckRow,
    EventRow,
    ModelRow,
    ValidationRow,
    check_matrix,
    check_rows,
    equipment_rows,
    integrity_by_point,
    model_rows,
    noise_rows,
    point_rows,
    segment_rows,
    thermal_rate_table,
    validation_rows,
)
from orchestrator.report.timeline import event_text, stops_of, timeline_start_ns
from procedures.model.tempmodel import TemperatureModel

TEMPLATE_NAME = "report.html.j2"
SUMMARY_TEMPLATE_NAME = "summary.html.j2"


_NOISE_SOURCES = {
    "measured": "measured",
    "prior": "the configured prior, which the data agree with",
    "prior_unverified": "the configured prior, used unverified (the data cannot tell it from 0)",
    "measured_prior_rejected": "measured: the data reject the configured prior {prior}",
    "unmeasured": "not measured (no residual degree of freedom)",
}


def noise_line(noise: dict[str, Any] | None) -> str | None:
    """The noise a point's fit used (calibration.json's point ``noise``), in one sentence."""
    if not noise:
        return None
    parts = []
    for sensor, label, density, density_unit, instability, unit in (
        ("gyro", "gyro", "arw_deg_rthr", "°/√h", "bias_instability_dph", "°/h"),
        ("accel", "accelerometer", "vrw_mps_rthr", "m/s/√h", "bias_instability_ug", "µg"),
    ):
        info = noise[sensor]

        def values(key: str, info: dict[str, Any] = info) -> str:
            return "[" + ", ".join(significant(v, 3) for v in info[key]) + "]"

        source = _NOISE_SOURCES[info["source"]].format(prior=info[f"{instability}_prior"])
        parts.append(
            f"{label} white {values(density)} {density_unit}, bias instability {values(instability)} {unit} "
            f"({source}; REML {values(instability + '_measured')}, 97.5 % bound "
            f"{values(instability + '_upper')})"
        )
    return "Noise used: " + "; ".join(parts) + "."


def build_context(data: ReportData) -> dict[str, Any]:
    """Everything the template shows, as plain values (the template only lays it out)."""
    calibration = data.calibration
    procedure = data.procedure or {}
    station = data.station or {}
    meta = data.meta or {}
    points = sorted(data.points, key=lambda p: int(p.get("index", 0)))
    start_ns, end_ns = (
        (calibration.campaign.start_ns, calibration.campaign.end_ns)
        if calibration
        else (data.journal_span or (None, None))
    )
    checks: list[CheckRow] = []
    for point in points:
        checks += check_rows(f"point {point.get('index')}", (point.get("quality") or {}).get("checks") or {})
    if calibration is not None:
        model_checks = calibration.temperature_model.quality.checks
        checks += check_rows(
            "temperature model", {k: c.model_dump(by_alias=True) for k, c in model_checks.items()}
        )
    failed = [c for c in checks if c.passed is False]
    point_sections = []
    for point in points:
        index = int(point.get("index", -1))
        rows = point_rows(point, data.truth_points.get(index) if data.dry_run else None)
        point_sections.append(
            {
                "index": index,
                "setpoint_c": point.get("setpoint_c"),
                "imu_temperature_c": fixed(point.get("imu_temperature_c"), 2),
                "imu_temperature_value": point.get("imu_temperature_c"),
                "validation": bool(point.get("validation")),
                "passed": (point.get("quality") or {}).get("pass"),
                "unobservable": list(point.get("unobservable") or []),
                "noise": noise_line(point.get("noise")),
                "rows": rows,
                "groups": [
                    ("Gyro", [r for r in rows if r.family.startswith("gyro.")]),
                    ("Accelerometer and lever arm", [r for r in rows if not r.family.startswith("gyro.")]),
                ],
                "checks": check_rows(f"point {index}", (point.get("quality") or {}).get("checks") or {}),
                "has_expanded": "expanded_uncertainty_k2" in point,
                "thermal_rate": thermal_rate_table(point),
            }
        )
    plots: list[Plot] = []
    residual_plots: list[Plot] = []
    model_table: list[ModelRow] = []
    validation_table: list[ValidationRow] = []
    model: TemperatureModel | None = None
    if calibration is not None:
        try:
            model = TemperatureModel.from_json(calibration.temperature_model.model_dump(by_alias=True))
        except (ValueError, KeyError, TypeError) as error:
            data.notes.append(f"calibration.json: temperature_model cannot be read: {error}")
    if model is not None and calibration is not None:
        model_table = model_rows(calibration, data.procedure)
        validation_table = (
            validation_rows(calibration) if calibration.temperature_model.quality.validation_points else []
        )
        plots, residual_plots = draw_model_plots(data, model)
    timeline = None
    timeline_start = timeline_start_ns(data)
    if timeline_start is not None:
        timeline = timeline_plot(data, timeline_start)
    stops = [
        {
            "cause": s.cause,
            "message": s.message,
            "stopped": iso_time(s.stopped_ns),
            "resumed": iso_time(s.resumed_ns) if s.resumed_ns is not None else "not resumed",
            "gap": duration_text((s.resumed_ns - s.stopped_ns) / NS_PER_S)
            if s.resumed_ns is not None
            else "",
        }
        for s in stops_of(data)
    ]
    events = [
        EventRow(
            iso_time(e.t_ns),
            f"{hours_since(e.t_ns, timeline_start):.3f}" if timeline_start else "",
            e.kind,
            event_text(e),
        )
        for e in data.events
    ]
    noise_plot = allan_plot(data.noise_result) if data.noise_result is not None else None
    calibration_noise = calibration.noise if calibration else None
    segments = segment_rows(data.segments)
    totals = {
        key: sum(getattr(row, key) for row in segments) for key in ("frames", "rejected", "lost", "retries")
    }
    journal_sha = {"procedure": meta.get("procedure_sha256"), "station": meta.get("station_sha256")}
    procedure_sha = calibration.procedure.sha256 if calibration else journal_sha["procedure"]
    return {
        "directory": str(data.campaign.root),
        "notes": data.notes,
        "dry_run": data.dry_run,
        "seed": meta.get("seed"),
        "finished": calibration is not None,
        "steps_done": data.steps_done,
        "steps_total": data.steps_total,
        "imu": calibration.imu
        if calibration
        else {
            "model": (station.get("imu") or {}).get("model", "—"),
            "serial": (station.get("imu") or {}).get("serial_number", "—"),
        },
        "station_name": station.get("name", "—"),
        "station_location": calibration.station
        if calibration
        else {k: station.get(k) for k in ("latitude_deg", "height_m", "gravity_mps2")},
        "equipment": equipment_rows(data.station),
        "operator": station.get("operator") or {},
        "uncertainty": station.get("uncertainty") or {},
        "procedure_name": calibration.procedure.name
        if calibration
        else procedure.get("name") or meta.get("procedure_name", "—"),
        "procedure_description": procedure.get("description", ""),
        "procedure_temperatures": procedure.get("temperatures_c"),
        "procedure_validation": procedure.get("validation_points_c") or [],
        "procedure_sha256": procedure_sha,
        "procedure_sha256_file": data.procedure_sha256,
        "station_sha256": journal_sha["station"],
        "station_sha256_file": data.station_sha256,
        "software_version": calibration.software_version
        if calibration
        else meta.get("software_version", "—"),
        "start": iso_time(start_ns),
        "end": iso_time(end_ns),
        "duration": duration_text((end_ns - start_ns) / NS_PER_S)
        if isinstance(start_ns, int) and isinstance(end_ns, int)
        else "—",
        "extrapolation": calibration.temperature_model.extrapolation if calibration else None,
        "checks": checks,
        "check_scopes": check_matrix(checks)[0],
        "check_matrix": check_matrix(checks)[1],
        "failed": failed,
        "all_passed": calibration is not None and not failed,
        "points": point_sections,
        "model_rows": model_table,
        "compared_methods": [METHOD_LABELS[m] for m in (*COMPARED_METHODS, "constant")],
        "validation_methods": [METHOD_LABELS[m] for m in COMPARED_METHODS],
        "validation_points": [p for p in point_sections if p["validation"]],
        "validation_rows": validation_table,
        "coefficient_plots": plots,
        "residual_plots": residual_plots,
        "timeline": timeline,
        "stops": stops,
        "events": events,
        "lab_time": lab_time_rows(
            data.steps,
            data.events,
            (start_ns, end_ns) if isinstance(start_ns, int) and isinstance(end_ns, int) else None,
        ),
        "soak_decisions": soak_decision_rows(data.events),
        "noise_plot": noise_plot,
        "noise_record": data.noise_record,
        "noise_rows": noise_rows(calibration_noise, data.noise_result, data.truth if data.dry_run else None)
        if (calibration_noise is not None or data.noise_result is not None)
        else [],
        "segments": segments,
        "integrity_by_point": integrity_by_point(segments),
        "totals": totals,
        "files_complete": data.files_complete,
        "files_incomplete": data.files_incomplete,
        "files_superseded": data.files_superseded,
        "fitted_points": len(points),
    }


def _environment() -> jinja2.Environment:
    return jinja2.Environment(
        loader=jinja2.PackageLoader("orchestrator.report", "templates"),
        autoescape=jinja2.select_autoescape(["html", "j2"]),
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )


def render_report(campaign_dir: str | Path) -> str:
    """The report of the campaign in ``campaign_dir`` as one self-contained HTML page."""
    context = build_context(load_campaign(campaign_dir))
    return _environment().get_template(TEMPLATE_NAME).render(**context)


def render_summary(campaign_dir: str | Path) -> str:
    """The summary page of a several-unit campaign: its lab time and each unit's status and links."""
    files = CampaignDir(campaign_dir)
    notes: list[str] = []
    summary: dict[str, Any] = {"lab_hours": math.nan, "lab_hours_per_unit": math.nan, "units": []}
    try:
        summary = json.loads(files.summary.read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        notes.append(f"{files.summary.name}: {error}")
    campaign = load_campaign(campaign_dir)
    meta = campaign.meta or {}
    context = {
        "dry_run": campaign.dry_run,
        "procedure": meta.get("procedure_name", "unknown"),
        "station": (campaign.station or {}).get("name", "unknown"),
        "lab_hours": summary["lab_hours"],
        "lab_hours_per_unit": summary["lab_hours_per_unit"],
        "units": summary["units"],
        "notes": notes,
    }
    return _environment().get_template(SUMMARY_TEMPLATE_NAME).render(**context)


def write_report(campaign_dir: str | Path) -> Path:
    """Write ``campaign_dir/report.html`` (atomically) and return its path. A campaign of several units
    gets each unit's report in its directory and a summary page linking to them."""
    files = CampaignDir(campaign_dir)
    if not files.units.is_dir():
        write_atomic(files.report, render_report(campaign_dir))
        return files.report
    for unit_dir in sorted(p for p in files.units.iterdir() if CampaignDir(p).is_campaign()):
        write_report(unit_dir)
    write_atomic(files.report, render_summary(campaign_dir))
    return files.report
