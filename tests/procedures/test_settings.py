"""What the procedure file may ask of the calibration is what the assembler can judge and model."""

from __future__ import annotations

import numpy as np
import pytest

from procedures.coefficients import MODELLED_FAMILIES, POINT_FAMILIES
from procedures.estimate.segment import ImuArrays, Segment, SegmentRecord, TableArrays
from procedures.estimate.windows import segment_mean
from procedures.measure.schema import procedure_from_data
from procedures.model.calibration import acceptance_from_mapping
from procedures.settings import acceptance_limits, fit_options, temperature_model_options


def test_every_limit_and_model_choice_a_procedure_accepts_reaches_the_assembler() -> None:
    procedure = procedure_from_data(
        {
            "name": "all",
            "temperature_model": {"families": dict.fromkeys(MODELLED_FAMILIES, "poly1")},
            "acceptance": {
                **{family: {"max_abs": 1.0} for family in POINT_FAMILIES},
                "validation_error": dict.fromkeys(MODELLED_FAMILIES, 1.0),
            },
        },
        "all.yaml",
    )
    limits = acceptance_from_mapping(acceptance_limits(procedure))
    assert list(limits) == list(POINT_FAMILIES)
    assert [f for f, limit in limits.items() if limit.max_validation_error] == list(MODELLED_FAMILIES)
    assert dict(temperature_model_options(procedure).methods) == dict.fromkeys(MODELLED_FAMILIES, "poly1")


def _static_segment() -> Segment:
    """A hold whose table is at rest from its first poll: 30 s of IMU samples at 100 Hz, polls at 10 Hz."""
    start_ns = 10**18
    t_imu_ns = start_ns + np.arange(3000, dtype=np.int64) * 10_000_000
    t_table_ns = start_ns + np.arange(300, dtype=np.int64) * 100_000_000
    values = np.tile([0.001, 0.002, 1.0], (t_imu_ns.size, 1))
    record = SegmentRecord(
        "p0/+Z/static0", 0, 20.0, "+Z", "static", 0.0, 0.0, start_ns, start_ns + 30 * 10**9
    )
    imu = ImuArrays(
        t_imu_ns, np.arange(t_imu_ns.size, dtype=np.int64), values, values, np.full(t_imu_ns.size, 20.0)
    )
    table = TableArrays(t_table_ns, np.zeros(t_table_ns.size), np.zeros(t_table_ns.size))
    return Segment(record, imu, table)


@pytest.mark.parametrize("settle_s", [2.0, 7.5])
def test_the_static_hold_settle_time_starts_the_fitters_static_window(settle_s: float) -> None:
    procedure = procedure_from_data({"name": "settle", "static_hold": {"settle_s": settle_s}}, "settle.yaml")
    segment = _static_segment()
    mean = segment_mean(segment, fit_options(procedure).windows)
    assert (mean.window_start_ns - segment.record.start_ns) / 1e9 == pytest.approx(settle_s)
