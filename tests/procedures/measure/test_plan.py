"""The plan builder: step ids, order, pose carry-over, ABBA, points, angles and durations."""

from __future__ import annotations

from typing import Any

import pytest

from procedures.measure.plan import (
    AMBIENT_C,
    OPERATOR_FLIP_ESTIMATE_S,
    Step,
    angle_budgets,
    azimuth_label,
    build_plan,
    estimated_duration_s,
    lab_time_breakdown_s,
    max_total_angle_deg,
    number_label,
    point_setpoints,
)
from procedures.measure.schema import (
    BUILTIN_PROCEDURES,
    Procedure,
    builtin_procedure_path,
    load_procedure,
    procedure_from_data,
)


def _procedure(**fields: Any) -> Procedure:
    return procedure_from_data({"name": "t", **fields}, "t.yaml")


def _ids(procedure: Procedure) -> list[str]:
    return [step.id for step in build_plan(procedure)]


def test_default_plan_starts_and_ends_as_documented() -> None:
    ids = _ids(load_procedure(builtin_procedure_path("full_temperature_tripartite")))
    assert ids[:20] == [
        "warmup",
        "p0/soak",
        "p0/+X/pose",
        "p0/+X/rate+10/1",
        "p0/+X/rate-10/1",
        "p0/+X/rate-10/2",
        "p0/+X/rate+10/2",
        "p0/+X/rate+50/1",
        "p0/+X/rate-50/1",
        "p0/+X/rate-50/2",
        "p0/+X/rate+50/2",
        "p0/+X/rate+100/1",
        "p0/+X/rate-100/1",
        "p0/+X/rate-100/2",
        "p0/+X/rate+100/2",
        "p0/+X/static/000",
        "p0/+X/static/090",
        "p0/+X/static/180",
        "p0/+X/static/270",
        "p0/+Y/pose",
    ]
    assert ids[-2:] == ["p4/fit", "model"]
    assert len(ids) == len(set(ids))
    # Per point: soak, fit, 4 poses, 3 rate poses × 12 rate segments, 4 × 4 static holds.
    assert len(ids) == 2 + 5 * (2 + 4 + 36 + 16)


def test_pose_order_carries_the_fixture_over_between_points() -> None:
    plan = build_plan(_procedure())
    poses = [(step.point, step.pose, step.flip) for step in plan if step.kind == "pose"]
    assert [pose for point, pose, _ in poses if point == 0] == ["+X", "+Y", "+Z", "-Z"]
    assert [pose for point, pose, _ in poses if point == 1] == ["-Z", "+Z", "+Y", "+X"]
    assert [pose for point, pose, _ in poses if point == 2] == ["+X", "+Y", "+Z", "-Z"]
    flips = [flip for _, _, flip in poses]
    # One flip saved at every point after the first.
    assert flips.count(False) == 4
    assert all(flip for point, _, flip in poses[:4])
    carried = [step for step in plan if step.kind == "pose" and not step.flip]
    assert [step.id for step in carried] == ["p1/-Z/pose", "p2/+X/pose", "p3/-Z/pose", "p4/+X/pose"]
    assert all(step.timeout_s is None and step.settle_s == 0 for step in carried)


def test_segments_carry_what_the_engine_needs() -> None:
    steps = {step.id: step for step in build_plan(_procedure())}
    rate = steps["p2/+Y/rate-50/2"]
    assert (rate.kind, rate.point, rate.setpoint_c, rate.pose) == ("rate", 2, 20.0, "+Y")
    assert rate.commanded_rate_dps == -50.0 and rate.azimuth_deg is None
    assert rate.settle_s == pytest.approx(360.0 / 50.0)  # one revolution beats the 5 s floor
    assert rate.record_s == pytest.approx(720.0 / 50.0)
    slow = steps["p0/+X/rate+10/1"]
    assert slow.settle_s == pytest.approx(36.0) and slow.record_s == pytest.approx(72.0)
    fast_settle = steps["p0/+X/rate+100/1"].settle_s
    assert fast_settle == pytest.approx(5.0)  # 3.6 s per revolution: the 5 s floor wins
    static = steps["p3/-Z/static/180"]
    assert (static.kind, static.azimuth_deg, static.record_s, static.settle_s) == ("static", 180.0, 60.0, 5.0)
    assert static.commanded_rate_dps is None
    soak = steps["p1/soak"]
    assert soak.setpoint_c == 5.0 and soak.timeout_s == 4 * 3600 and soak.settle_s == 3600
    assert steps["p0/+X/pose"].timeout_s == 2 * 3600 and steps["p0/+X/pose"].settle_s == 15 * 60


def test_no_abba_gives_one_pair_per_rate() -> None:
    ids = _ids(_procedure(abba=False, rates_dps=[12.5]))
    assert [i for i in ids if i.startswith("p0/+Z/rate")] == ["p0/+Z/rate+12.5/1", "p0/+Z/rate-12.5/1"]


def test_static_holds_follow_static_in_rate_poses() -> None:
    plan = build_plan(_procedure(static_in_rate_poses=False, static_hold={"azimuths_deg": [0, 22.5]}))
    statics = [step.id for step in plan if step.kind == "static" and step.point == 0]
    assert statics == ["p0/-Z/static/000", "p0/-Z/static/022.5"]
    assert not [step for step in plan if step.kind == "rate" and step.pose == "-Z"]


def test_validation_and_repeat_points() -> None:
    procedure = _procedure(validation_points_c=[12.5, 50], repeat_point_c=20)
    points = point_setpoints(procedure)
    assert [(p.setpoint_c, p.role) for p in points] == [
        (-10, "model"),
        (5, "model"),
        (12.5, "validation"),
        (20, "model"),
        (30, "model"),
        (40, "model"),
        (50, "validation"),
        (20, "repeat"),
    ]
    assert [p.index for p in points] == list(range(8))
    plan = build_plan(procedure)
    flagged = {step.point for step in plan if step.validation}
    assert flagged == {2, 6, 7}
    assert {step.point for step in plan if step.repeat} == {7}
    assert all(not step.validation for step in plan if step.point in {0, 1, 3, 4, 5})


def test_validation_points_follow_a_descending_list_and_trail_an_unordered_one() -> None:
    descending = point_setpoints(_procedure(temperatures_c=[40, 20, 0], validation_points_c=[10, 30]))
    assert [p.setpoint_c for p in descending] == [40, 30, 20, 10, 0]
    unordered = point_setpoints(_procedure(temperatures_c=[20, 0, 40], validation_points_c=[10]))
    assert [p.setpoint_c for p in unordered] == [20, 0, 40, 10]


def test_noise_record_is_placed_in_its_point_and_pose() -> None:
    by_index = build_plan(_procedure(noise_record={"point": 1, "pose": "+Z", "duration_min": 90}))
    noise = [step for step in by_index if step.kind == "noise"]
    assert [step.id for step in noise] == ["p1/+Z/noise"]
    ids = [step.id for step in by_index]
    assert ids.index("p1/+Z/noise") == ids.index("p1/+Z/static/270") + 1
    assert noise[0].record_s == 90 * 60 and noise[0].azimuth_deg == 0.0
    by_temperature = _ids(_procedure(noise_record={"temperature_c": 30, "pose": "-Z"}, repeat_point_c=30))
    assert [i for i in by_temperature if i.endswith("/noise")] == ["p3/-Z/noise"]


def test_ids_do_not_change_when_unrelated_values_change() -> None:
    reference = _ids(_procedure())
    unrelated = _procedure(
        temperatures_c=[-20, 0, 15, 35, 50],
        soak={"window_min": 5, "min_after_setpoint_min": 30},
        restabilise={"min_min": 5},
        static_hold={"duration_s": 20, "settle_s": 1},
        settle={"revolutions": 2, "min_s": 1},
        revolutions=3,
        accel_dps2=40,
        imu_warmup_min=5,
        ramp_c_per_min=0.5,
        max_attempts=5,
        temperature_model={"method": "poly2"},
    )
    assert _ids(unrelated) == reference
    # A changed rate renames only its own segments.
    changed = _ids(_procedure(rates_dps=[10, 60, 100]))
    assert len([i for i in changed if "/rate+60/" in i or "/rate-60/" in i]) == 5 * 3 * 4
    assert [i for i in changed if "60" not in i] == [i for i in reference if "50" not in i]


def test_angle_budgets_follow_the_documented_formula() -> None:
    procedure = _procedure()
    budgets = angle_budgets(procedure)
    fast = budgets["+X"]
    assert fast.rate_dps == 100
    assert (fast.ramp_angle_deg, fast.settle_angle_deg, fast.record_angle_deg) == (500.0, 500.0, 720.0)
    assert fast.max_abs_angle_deg == 1720.0
    assert budgets["-Z"].rate_dps is None and budgets["-Z"].max_abs_angle_deg == 270.0
    assert max_total_angle_deg(procedure) == 1720.0
    slow = _procedure(rates_dps=[10])
    assert max_total_angle_deg(slow) == pytest.approx(10**2 / 20 + 360 + 720)


def test_estimated_duration_adds_the_expected_step_times() -> None:
    procedure = _procedure(
        temperatures_c=[10], imu_warmup_min=2, rates_dps=[20], static_hold={"azimuths_deg": [0]}
    )
    plan = build_plan(procedure)
    soak = next(step for step in plan if step.kind == "soak")
    assert soak.expected_duration_s == pytest.approx(abs(10 - AMBIENT_C) / 1.0 * 60 + 60 * 60)
    flip = next(step for step in plan if step.kind == "pose")
    assert flip.expected_duration_s == pytest.approx(OPERATOR_FLIP_ESTIMATE_S + 15 * 60)
    rate = next(step for step in plan if step.kind == "rate")
    assert rate.expected_duration_s == pytest.approx(2 * 20 / 20 + 18 + 36)
    assert estimated_duration_s(plan) == pytest.approx(sum(step.expected_duration_s for step in plan))
    assert estimated_duration_s(plan[5:]) < estimated_duration_s(plan)
    assert estimated_duration_s([Step("model", "model")]) == 0


def test_lab_time_parts_add_up_and_adaptive_waits_use_their_own_floors() -> None:
    fixed = _procedure(temperatures_c=[10, 30])
    adaptive = _procedure(
        temperatures_c=[10, 30],
        soak={"mode": "adaptive", "adaptive_min_min": 5},
        restabilise={"mode": "adaptive", "adaptive_min_min": 2},
    )
    parts = {}
    for name, procedure in (("fixed", fixed), ("adaptive", adaptive)):
        plan = build_plan(procedure)
        parts[name] = lab_time_breakdown_s(procedure, plan)
        assert sum(parts[name].values()) == pytest.approx(estimated_duration_s(plan))
    assert parts["fixed"]["ramps"] == parts["adaptive"]["ramps"] == pytest.approx((10 + 20) * 60.0)
    assert parts["fixed"]["measurement"] == parts["adaptive"]["measurement"]
    assert parts["fixed"]["soaks"] - parts["adaptive"]["soaks"] == pytest.approx(2 * (60 - 5) * 60.0)
    flips = sum(1 for step in build_plan(fixed) if step.kind == "pose" and step.flip)
    assert parts["fixed"]["flips"] - parts["adaptive"]["flips"] == pytest.approx(flips * (15 - 2) * 60.0)


def test_builtin_plans_are_well_formed() -> None:
    for name in BUILTIN_PROCEDURES:
        plan = build_plan(load_procedure(builtin_procedure_path(name)))
        ids = [step.id for step in plan]
        assert len(ids) == len(set(ids)), name
        fits = [step for step in plan if step.kind == "fit"]
        for fit in fits:
            assert ids.index(fit.id) > max(
                ids.index(s.id) for s in plan if s.point == fit.point and s.kind != "fit"
            )


def test_labels() -> None:
    assert number_label(10.0, sign=True) == "+10"
    assert number_label(-12.5, sign=True) == "-12.5"
    assert number_label(0.1) == "0.1"
    assert azimuth_label(0) == "000"
    assert azimuth_label(90) == "090"
    assert azimuth_label(22.5) == "022.5"
