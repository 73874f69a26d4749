"""A synthetic campaign directory for the report tests: every file of a campaign (docs/campaign-directory.md),
written with the real assembler, recorder and journal, from known points and a known truth."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from drivers.station import Uncertainty
from orchestrator.campaign_dir import segment_path
from orchestrator.journal import Journal
from orchestrator.recorder import SegmentWriter
from procedures.coefficients import MODELLED_FAMILIES
from procedures.estimate.segment import SegmentRecord
from procedures.model.calibration import assemble_calibration
from procedures.model.calibration_json import dumps_calibration
from procedures.model.tempmodel import FAMILY_SHAPES, TemperatureModelOptions
from tests.procedures.calpoints import campaign_points, truth_coefficients

EPOCH_NS = 1_767_225_600_000_000_000
NS_PER_S = 1_000_000_000
STATION_META = {
    "latitude_deg": "30.5",
    "height_m": "50.0",
    "gravity_mps2": "9.7934",
    "imu_model": "TEST-FOG",
    "imu_serial": "SN-42",
    "rate_hz": "50",
    "frame_layout": "fogcal_sim",
}
PROCEDURE_META = {"name": "quick", "sha256": "0" * 64}
NOISE_RATE_HZ = 50
NOISE_RECORD_S = 1200
AXES = ("x", "y", "z")


def truth_yaml() -> dict[str, Any]:
    """``smooth_truth`` in the truth-file shape (docs/truth.md)."""
    truth: dict[str, Any] = {"gyro": {}, "accel": {}}
    for family in MODELLED_FAMILIES:
        sensor, key = family.split(".")
        coefficients = truth_coefficients(family)
        if len(FAMILY_SHAPES[family]) == 2:
            truth[sensor][key] = {
                AXES[i] + AXES[j]: [float(c) for c in coefficients[:, i, j]]
                for i in range(3)
                for j in range(3)
                if i != j
            }
        else:
            truth[sensor][key] = {AXES[a]: [float(c) for c in coefficients[:, a]] for a in range(3)}
    truth["gyro"]["arw_deg_rthr"] = 0.02
    truth["accel"]["bias_instability_ug"] = {"x": 10.0, "y": 10.0, "z": 10.0}
    return truth


STATION = {
    "name": "test bench 3",
    "latitude_deg": 30.5,
    "height_m": 50.0,
    "imu": {
        "model": "TEST-FOG",
        "serial_number": "SN-42",
        "rate_hz": 50,
        "frame_layout": "fogcal_sim",
        "cabled": False,
        "transport": {"kind": "serial", "port": "/dev/null"},
    },
    "chamber": {
        "model": "Watlow F4T test chamber",
        "serial_number": "CH-7",
        "transport": {"kind": "tcp", "host": "127.0.0.1", "port": 5020},
        "limits": {"min_c": -40, "max_c": 85, "max_ramp_c_per_min": 3},
    },
    "table": {
        "model": "test table",
        "serial_number": "TB-9",
        "transport": {"kind": "tcp", "host": "127.0.0.1", "port": 5021},
        "limits": {"max_rate_dps": 300, "max_accel_dps2": 100},
    },
    "fixture": {"model": "hexahedron", "serial_number": "FX-1"},
    "operator": {"kind": "terminal", "name": "A. Operator"},
    "uncertainty": {"misalignment_urad": 24.0, "gyro_scale_factor_ppm": 5.0},
}


def _writer(directory: Path, segment_id: str) -> SegmentWriter:
    return SegmentWriter(
        segment_path(directory / "data", segment_id), station_meta=STATION_META, procedure_meta=PROCEDURE_META
    )


def _record(
    segment_id: str, point: int, setpoint_c: float, kind: str, start_ns: int, end_ns: int, **counts: Any
) -> SegmentRecord:
    return SegmentRecord(
        segment_id, point, setpoint_c, "+Z", kind, counts.pop("rate", 0.0), None, start_ns, end_ns, **counts
    )


def build_campaign(
    directory: Path, *, interrupted: bool = True, noise: bool = True, dry_run: bool = True
) -> dict[str, Any]:
    """Write the campaign and return its calibration object; times in ns from ``EPOCH_NS``."""
    directory.mkdir(parents=True, exist_ok=True)
    points = campaign_points()
    procedure_text = (Path(__file__).parents[2] / "procedures" / "quick.yaml").read_text(encoding="utf-8")
    (directory / "procedure.yaml").write_text(procedure_text, encoding="utf-8")
    station_text = yaml.safe_dump(STATION, sort_keys=False)
    (directory / "station.yaml").write_text(station_text, encoding="utf-8")
    meta = {
        "procedure_sha256": "0" * 64,
        "station_sha256": "1" * 64,
        "procedure_name": "quick",
        "created_ns": EPOCH_NS,
        "dry_run": dry_run,
        "software_version": "0.1.0",
    }
    if dry_run:
        meta |= {"seed": 7, "epoch_ns": EPOCH_NS}
    journal = Journal.create(directory, meta)
    journal.log_event(EPOCH_NS, "info", {"message": "campaign started or resumed"})
    t = EPOCH_NS
    step_s = 1800
    for point in points:
        index, setpoint_c = point["index"], point["setpoint_c"]
        soak_start = t
        writer = _writer(directory, f"p{index}/soak")
        journal.log_event(t, "soak", {"point": index, "setpoint_c": setpoint_c, "phase": "start"})
        for k in range(0, step_s, 10):
            now = soak_start + k * NS_PER_S
            air = setpoint_c + (22.0 - setpoint_c) * np.exp(-k / 300.0)
            writer.write_chamber_state(now, float(air), setpoint_c, "auto", 0)
            imu_c = point["imu_temperature_c"] + (22.0 - setpoint_c) * np.exp(-k / 600.0)
            writer.write_trace(now, [0.0, 0.0, 0.004], [0.0, 0.0, 1.0], float(imu_c), 50)
        t = soak_start + step_s * NS_PER_S
        journal.log_event(t, "soak", {"point": index, "setpoint_c": setpoint_c, "phase": "stable"})
        writer.write_segment(
            _record(f"p{index}/soak", index, setpoint_c, "soak", soak_start, t, frames=90000)
        )
        writer.finish()
        journal.log_event(t, "prompt", {"prompt_id": f"p{index}/+Z/pose#1", "pose": "+Z", "reason": ""})
        t += 60 * NS_PER_S
        journal.log_event(
            t,
            "response",
            {"prompt_id": f"p{index}/+Z/pose#1", "response": "done", "pose_detected": "+Z", "accepted": True},
        )
        rate_start = t
        writer = _writer(directory, f"p{index}/+Z/rate+30/1")
        for k in range(300):
            now = rate_start + k * NS_PER_S // 10
            writer.write_table_state(now, 3.0 * k, 30.0, 0, 0)
        t = rate_start + 30 * NS_PER_S
        writer.write_chamber_state(t, setpoint_c, setpoint_c, "auto", 0)
        writer.write_segment(
            _record(
                f"p{index}/+Z/rate+30/1",
                index,
                setpoint_c,
                "rate",
                rate_start,
                t,
                rate=30.0,
                frames=1500,
                rejected=2 if index == 1 else 0,
                lost=1 if index == 1 else 0,
                retries=1 if index == 1 else 0,
            )
        )
        writer.finish()
        if index == 1:
            journal.log_event(
                t,
                "fault",
                {
                    "step": f"p{index}/+Z/rate+30/1",
                    "message": "frame loss 0.20% above 0.10%; measuring again",
                },
            )
        if noise and index == 2:
            t = _noise_segment(directory, index, setpoint_c, t)
        journal.record_point(index, {k: v for k, v in point.items()}, t)
        if interrupted and index == 3:
            journal.log_event(t + 5 * NS_PER_S, "interrupt", {"message": "KeyboardInterrupt"})
            t += 3 * 3600 * NS_PER_S
            journal.log_event(t, "resume", {"world_seed": 1000010})
            journal.log_event(t, "info", {"message": "campaign started or resumed"})
        t += 600 * NS_PER_S
    journal.advance_clock(t)
    journal.close()
    calibration = assemble_calibration(
        points,
        imu={"model": "TEST-FOG", "serial": "SN-42"},
        station={"latitude_deg": 30.5, "height_m": 50.0, "gravity_mps2": 9.7934},
        procedure={"name": "quick", "sha256": "0" * 64},
        campaign={"start_ns": EPOCH_NS, "end_ns": t},
        software_version="0.1.0",
        temperature_model=TemperatureModelOptions(),
        systematic=Uncertainty(misalignment_urad=24.0, gyro_scale_factor_ppm=5.0),
    )
    (directory / "calibration.json").write_text(calibration.dumps(), encoding="utf-8")
    if dry_run:
        (directory / "truth.yaml").write_text(yaml.safe_dump(truth_yaml()), encoding="utf-8")
        truth_points = [
            {k: point[k] for k in ("index", "setpoint_c", "imu_temperature_c", "validation", "gyro", "accel")}
            | {"lever_arm_m": [0.02, -0.01, 0.0]}
            for point in points
        ]
        text = dumps_calibration({"format": "fogcal-truth-at-points/1", "points": truth_points})
        (directory / "truth_at_points.json").write_text(text, encoding="utf-8")
    return calibration.model_dump(by_alias=True)


def _noise_segment(directory: Path, index: int, setpoint_c: float, start_ns: int) -> int:
    """A long static record: white noise plus a slow random walk, so σ(τ) has a slope and a floor."""
    rng = np.random.default_rng(3)
    count = NOISE_RATE_HZ * NOISE_RECORD_S
    period_ns = NS_PER_S // NOISE_RATE_HZ
    times = start_ns + np.arange(count, dtype=np.int64) * period_ns
    gyro = rng.normal(0.0, 0.002, (count, 3)) + np.cumsum(rng.normal(0.0, 2e-6, (count, 3)), axis=0)
    accel = rng.normal(0.0, 50e-6, (count, 3)) + np.array([0.0, 0.0, 1.0])
    writer = _writer(directory, f"p{index}/+Z/noise")
    writer.write_imu_arrays(times, np.arange(count), gyro, accel, np.full(count, 25.0), np.zeros(count))
    end_ns = int(times[-1])
    writer.write_segment(
        _record(f"p{index}/+Z/noise", index, setpoint_c, "static", start_ns, end_ns, frames=count)
    )
    writer.finish()
    return end_ns
