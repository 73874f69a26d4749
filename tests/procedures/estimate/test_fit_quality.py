"""Quality checks and refusals: unobservable parameters, a wrong pose, temperature drift, false alarms."""

from __future__ import annotations

import dataclasses
import json

from scipy import stats

from procedures.estimate.fit import fit_point
from simulators.scenario import Scenario, ScenarioPlan, station_info
from simulators.world import World
from tests.procedures.conftest import EPOCH_NS, HONEST_OPTIONS, SeedFit, full_truth

SHORT_PLAN = ScenarioPlan(
    setpoints_c=(20.0,), rates_dps=(20.0,), static_hold_s=15.0, soak_s=3600.0 * 3, restabilise_s=60.0
)


def _point(plan: ScenarioPlan, seed: int = 3) -> tuple[World, list]:
    world = World(full_truth(), seed, EPOCH_NS)
    return world, Scenario(world, plan).run_point(0, plan.setpoints_c[0]).segments


def test_without_minus_z_every_accelerometer_parameter_is_named_and_none_is_filled_in() -> None:
    world, segments = _point(dataclasses.replace(SHORT_PLAN, static_poses=("+X", "+Y", "+Z")))
    result = fit_point(segments, station_info(world), index=0, setpoint_c=20.0, options=HONEST_OPTIONS)
    point = result.to_json()
    expected = (
        [f"accel.bias_ug[{i}]" for i in range(3)]
        + [f"accel.scale_factor_ppm[{i}]" for i in range(3)]
        + [f"accel.misalignment_urad[{i}][{j}]" for i in range(3) for j in range(3) if i != j]
    )
    accel_named = [name for name in point["unobservable"] if name.startswith("accel.")]
    assert accel_named == expected
    assert point["accel"]["bias_ug"] == [None, None, None]
    assert point["accel"]["scale_factor_ppm"] == [None, None, None]
    assert all(
        point["accel"]["misalignment_urad"][i][j] is None for i in range(3) for j in range(3) if i != j
    )
    assert point["sigma"]["accel"]["bias_ug"] == [None, None, None]
    # The gyros need no −Z; a single rate magnitude (± rates) leaves only the nonlinearity undetermined.
    gyro = point["gyro"]
    assert all(v is not None for v in gyro["bias_dph"] + gyro["scale_factor_ppm"] + gyro["asymmetry_ppm"])
    assert gyro["nonlinearity_ppm"] is None
    gyro_named = [name for name in point["unobservable"] if name.startswith("gyro.")]
    assert gyro_named == [f"gyro.nonlinearity_ppm[{i}]" for i in range(3)]
    assert point["quality"]["checks"]["observability"] == {"value": 12.0, "limit": 0.0, "pass": False}
    assert point["quality"]["pass"] is False
    json.dumps(point, allow_nan=False)  # strict JSON


def test_a_pose_recorded_as_plus_y_while_the_data_say_plus_x_fails_its_named_check() -> None:
    world, segments = _point(SHORT_PLAN)
    # The fixture stayed at +X when +Y was recorded: +X's data carry the +Y label, the real +Y is gone.
    relabelled = [
        dataclasses.replace(
            s, record=dataclasses.replace(s.record, pose="+Y", segment_id=s.record.segment_id + "(as +Y)")
        )
        for s in segments
        if s.record.pose == "+X"
    ]
    kept = [s for s in segments if s.record.pose not in ("+X", "+Y")]
    result = fit_point(
        kept + relabelled, station_info(world), index=0, setpoint_c=20.0, options=HONEST_OPTIONS
    )
    check = result.checks["pose[+Y]"]
    assert not check.passed and check.value > 80.0
    assert result.checks["pose[+Z]"].passed
    assert not result.passed
    assert "pose recorded as +Y, the accelerometers say +X" in result.findings


def test_temperature_drift_inside_the_point_fails_its_check() -> None:
    world, segments = _point(dataclasses.replace(SHORT_PLAN, soak_s=60.0))  # no soak: the IMU warms up
    result = fit_point(segments, station_info(world), index=0, setpoint_c=20.0, options=HONEST_OPTIONS)
    assert not result.checks["temperature_span_c"].passed


def test_a_segment_too_short_for_one_revolution_is_named_and_fails_the_windows_check() -> None:
    world, segments = _point(SHORT_PLAN)
    first = next(i for i, s in enumerate(segments) if s.record.kind == "rate")
    short = segments[first]
    cut_ns = short.record.start_ns + 12 * 1_000_000_000
    keep_imu = short.imu.t_ns <= cut_ns
    keep_table = short.table.t_ns <= cut_ns
    truncated = dataclasses.replace(
        short,
        imu=type(short.imu)(*(getattr(short.imu, f.name)[keep_imu] for f in dataclasses.fields(short.imu))),
        table=type(short.table)(
            *(getattr(short.table, f.name)[keep_table] for f in dataclasses.fields(short.table))
        ),
    )
    segments[first] = truncated
    result = fit_point(segments, station_info(world), index=0, setpoint_c=20.0, options=HONEST_OPTIONS)
    assert result.checks["segment_windows"].value == 1.0
    assert not result.checks["segment_windows"].passed
    assert any(short.record.segment_id in finding for finding in result.findings)


def test_honest_points_pass_every_check(honest_fits: list[SeedFit]) -> None:
    failed = {
        fit.seed: [name for name, check in fit.result.checks.items() if not check.passed]
        for fit in honest_fits
        if not fit.result.passed
    }
    assert failed == {}


def test_residual_statistics_follow_their_chi2_distribution(honest_fits: list[SeedFit]) -> None:
    # Each check's limit is its χ² quantile at p = 0.999; that the statistic is χ²-distributed on honest
    # data shows at quantiles the seed loop can resolve: about 10 % of the seeds above the 90 % quantile,
    # about half above the median.
    for name in ("gyro_residual_chi2", "accel_residual_chi2", "lever_arm_residual_chi2"):
        above_90, above_50 = 0, 0
        for fit in honest_fits:
            check = fit.result.checks[name]
            dof = check.dof
            assert dof is not None
            above_90 += check.value > stats.chi2.ppf(0.9, dof) / dof
            above_50 += check.value > stats.chi2.ppf(0.5, dof) / dof
        n = len(honest_fits)
        assert above_90 <= 0.3 * n, f"{name}: {above_90}/{n} above the 90 % quantile"
        assert 0.2 * n <= above_50 <= 0.8 * n, f"{name}: {above_50}/{n} above the median"
