"""Where the campaign's lab time went, from the journal's actual step times, and each adaptive soak's
decision (docs/report.md, "Lab time and soak decisions")."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from orchestrator.journal import Event, StepRow
from orchestrator.report.format import NS_PER_S, is_number

# The parts of ``procedures.measure.plan.LAB_TIME_PARTS``, and what the journal cannot put in one of them.
OTHER = "other (pose checks, fits, stops)"


@dataclass(frozen=True)
class LabTimeRow:
    part: str
    hours: float
    fraction: float


def _soak_starts(events: Sequence[Event]) -> list[int]:
    """When each soak's wait began: the engine logs it once the ramp has reached the set point."""
    return sorted(e.t_ns for e in events if e.kind == "soak" and (e.detail or {}).get("phase") == "start")


def _part_of(step_id: str) -> str:
    """A journal step id's part (``procedures.measure.plan`` ids: ``p0/soak``, ``p0/+X/pose``,
    ``p0/+X/rate+10/1``, ``p0/+X/static/090``, ``p0/+Z/noise``; a resumed soak or a pose check after a
    resume adds ``/resoak-…`` or ``/pose-check-…``)."""
    parts = step_id.split("/")
    if step_id == "warmup":
        return "soaks"
    if "soak" in parts or any(p.startswith("resoak-") for p in parts):
        return "soak"
    if any(p.startswith("pose-check-") for p in parts):
        return "other"
    if parts[-1] == "pose":
        return "flip"
    if len(parts) >= 3 and (parts[2].startswith("rate") or parts[2] in {"static", "noise"}):
        return "measurement"
    return "other"


def lab_time_rows(
    steps: Sequence[StepRow], events: Sequence[Event], span_ns: tuple[int, int] | None
) -> list[LabTimeRow]:
    """The campaign's span split into ramps, soaks (warm-up included), flips (the operator and the
    re-stabilisation: the pose steps that prompted), measurement (rate, static and noise segments) and
    the rest. Empty when there is no span."""
    if span_ns is None or span_ns[1] <= span_ns[0]:
        return []
    prompts = sorted(e.t_ns for e in events if e.kind == "prompt")
    starts = _soak_starts(events)
    parts = {"ramps": 0.0, "soaks": 0.0, "flips": 0.0, "measurement": 0.0}
    for step in steps:
        if step.state != "done" or step.started_ns is None or step.ended_ns is None:
            continue
        begin, end = step.started_ns, step.ended_ns
        part = _part_of(step.step_id)
        if part == "soak":
            waited_from = next((t for t in starts if begin <= t <= end), begin)
            parts["ramps"] += waited_from - begin
            parts["soaks"] += end - waited_from
        elif part == "flip" and any(begin <= t <= end for t in prompts):
            parts["flips"] += end - begin
        elif part in parts:
            parts[part] += end - begin
    span = span_ns[1] - span_ns[0]
    rows = [LabTimeRow(name, value / NS_PER_S / 3600, value / span) for name, value in parts.items()]
    rest = span - sum(parts.values())
    rows.append(LabTimeRow(OTHER, rest / NS_PER_S / 3600, rest / span))
    return rows


def _number(value: Any, spec: str) -> str:
    return format(float(value), spec) if is_number(value) else "—"


def soak_decision_rows(events: Sequence[Event]) -> list[dict[str, str]]:
    """One row per adaptive wait (the ``soak`` events of phase ``decision``), its predictions in words."""
    rows = []
    for event in events:
        detail = event.detail or {}
        if event.kind != "soak" or detail.get("phase") != "decision":
            continue
        fit = detail.get("fit") or {}
        where = f"point {detail.get('point')}" + (
            f", after the flip to {detail['pose']}" if detail.get("pose") else " soak"
        )
        taus = fit.get("taus_s") or []
        rows.append(
            {
                "where": where,
                "minutes": _number((detail.get("elapsed_s") or 0) / 60.0, ".1f"),
                "mode": str(detail.get("mode", "")),
                "taus": ", ".join(_number(t / 60.0, ".1f") for t in taus) if taus else "—",
                "rate": _number(fit.get("rate_c_per_min"), "+.4f"),
                "remaining": _number(fit.get("remaining_c"), "+.3f"),
                "bias_rate": _number(detail.get("bias_from_rate_dph"), ".3f"),
                "bias_change": _number(detail.get("bias_from_change_dph"), ".3f"),
                "allowed": _number(detail.get("bias_allowed_dph"), ".3f"),
                "reference": str(detail.get("reference", "")),
                "fallback": str(detail.get("fallback") or ""),
            }
        )
    return rows
