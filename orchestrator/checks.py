"""``fogcal check``: validate a procedure (and a station) and show what the campaign would do.

Everything a run checks at load, before any command is sent: both files (and each device's section as
its driver reads it, the table profile too), the station's limits against the whole procedure (rates,
acceleration, chamber range and ramp, a cabled IMU's total angle), and the plan the engine would
execute, with its expected lab time.
"""

from __future__ import annotations

from pathlib import Path

from drivers.clock import RealClock
from drivers.station import load_station
from orchestrator.commands import build_devices, load_procedure_text, read_text, resolve_procedure_path
from procedures.measure.limits import check_against_station
from procedures.measure.plan import angle_budgets, build_plan, estimated_duration_s, lab_time_breakdown_s


def check_files(procedure: str, station_path: Path | None) -> list[str]:
    """What ``fogcal check`` shows, one line each; bad input raises."""
    lines: list[str] = []
    procedure_path = resolve_procedure_path(procedure)
    proc = load_procedure_text(read_text(procedure_path), str(procedure_path))
    if station_path is not None:
        station = load_station(station_path)
        # Each driver reads its section (and the table its profile) as a run would, without connecting:
        # a bad one is refused here, not at connect.
        build_devices(station, RealClock())
        check_against_station(proc, station)
        lines.append(f"station {station.name}: ok ({station_path})")
    plan = build_plan(proc)
    points = [s for s in plan if s.kind == "soak"]
    flips = sum(1 for s in plan if s.kind == "pose" and s.flip)
    segments = sum(1 for s in plan if s.kind in {"rate", "static", "noise"})
    lines.append(f"procedure {proc.name}: ok ({procedure_path})")
    lines.append(
        f"plan: {len(plan)} steps, {len(points)} points "
        f"({', '.join(f'{s.setpoint_c:g} °C' for s in points)}), {segments} segments, {flips} flips"
    )
    for pose, budget in angle_budgets(proc).items():
        lines.append(f"  {pose}: largest |unwrapped table angle| {budget.max_abs_angle_deg:.0f}°")
    hours = estimated_duration_s(plan) / 3600
    lines.append(f"expected lab time: {hours:.1f} h (soaks wait on their criteria, not on this estimate)")
    parts = ", ".join(f"{name} {s / 3600:.1f} h" for name, s in lab_time_breakdown_s(proc, plan).items())
    lines.append(f"  {parts}")
    # Every unit of a campaign shares its chamber time: the lab hours per unit divide by their count.
    units = 1
    lines.append(f"lab hours per unit: {hours / units:.1f} h ({units} unit)")
    return lines
