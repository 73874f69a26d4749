"""The plan: a procedure unrolled into ordered steps with stable ids (docs/procedure.md, "The plan").

Ids name what a step measures, never its position in the list, so editing an unrelated value
(a soak floor, a hold duration, a temperature) leaves every id, and so a campaign's journal, valid::

    warmup
    p0/soak
    p0/+X/pose                 flip (or, for the pose carried over from the last point, a check)
    p0/+X/rate+10/1            ABBA: +10, -10, -10, +10 → rate+10/1, rate-10/1, rate-10/2, rate+10/2
    p0/+X/static/090           one segment per table azimuth
    p0/+Z/noise                the optional long static record
    p0/fit
    model

Table angle (for a cabled IMU): each pose starts at unwrapped angle 0 (the engine returns the table
there before every flip); a rate segment turns ``rate²/accel`` (accelerating and stopping) plus the
settling plus the recorded revolutions; the opposite segment of the ABBA pair turns it back; a static
hold moves to the absolute angle of its azimuth.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from procedures.measure.schema import Procedure

StepKind = Literal["warmup", "soak", "pose", "rate", "static", "noise", "fit", "model"]
PointRole = Literal["model", "validation", "repeat"]

# Estimates for the ETA only (the engine never waits on them): where the chamber starts before the
# first point, how long a person takes to open the chamber and turn the fixture, and the pose check.
AMBIENT_C = 20.0
OPERATOR_FLIP_ESTIMATE_S = 120.0
POSE_CHECK_ESTIMATE_S = 10.0


@dataclass(frozen=True)
class PlanPoint:
    """A temperature point: ``validation`` and ``repeat`` points are measured but kept out of the model."""

    index: int
    setpoint_c: float
    role: PointRole

    @property
    def in_model(self) -> bool:
        return self.role == "model"


@dataclass(frozen=True)
class Step:
    """One step of the plan. Durations are expectations for the ETA (the engine waits on criteria).

    ``settle_s``: rate — settling after at-rate, max(settle revolutions, settle.min_s); static — after
    the move; pose — the re-stabilisation floor after a flip. ``record_s``: the recorded time (rate:
    ``revolutions`` turns at the commanded rate). ``timeout_s``: the limit on a soak or re-stabilisation.
    """

    id: str
    kind: StepKind
    point: int | None = None
    setpoint_c: float | None = None
    pose: str | None = None
    commanded_rate_dps: float | None = None
    azimuth_deg: float | None = None
    validation: bool = False
    repeat: bool = False
    flip: bool = False
    settle_s: float = 0.0
    record_s: float = 0.0
    expected_duration_s: float = 0.0
    timeout_s: float | None = None


@dataclass(frozen=True)
class AngleBudget:
    """The largest |unwrapped table angle| in one pose and what makes it (``rate_dps`` None: static moves)."""

    max_abs_angle_deg: float
    rate_dps: float | None
    ramp_angle_deg: float
    settle_angle_deg: float
    record_angle_deg: float


def number_label(value: float, sign: bool = False) -> str:
    """``10.0`` → ``10``, ``12.5`` → ``12.5``; with ``sign`` a leading + or -."""
    text = f"{abs(value):.6f}".rstrip("0").rstrip(".")
    if sign:
        return ("-" if value < 0 else "+") + text
    return ("-" if value < 0 else "") + text


def azimuth_label(azimuth_deg: float) -> str:
    """``90`` → ``090``, ``22.5`` → ``022.5``."""
    whole, _, fraction = number_label(azimuth_deg).partition(".")
    return whole.zfill(3) + (f".{fraction}" if fraction else "")


def point_setpoints(procedure: Procedure) -> list[PlanPoint]:
    """The temperature points in run order.

    The model temperatures in their listed order; validation points are merged in keeping the order
    monotonic when the list is (else they follow it); the repeat point closes the campaign.
    """
    model_c = list(procedure.temperatures_c)
    points: list[tuple[float, PointRole]] = [(t, "model") for t in model_c]
    ascending = all(a < b for a, b in itertools.pairwise(model_c))
    descending = len(model_c) > 1 and all(a > b for a, b in itertools.pairwise(model_c))
    for temp_c in procedure.validation_points_c:
        if ascending or descending:
            after = [i for i, (t, _) in enumerate(points) if (t < temp_c if ascending else t > temp_c)]
            points.insert(after[-1] + 1 if after else 0, (temp_c, "validation"))
        else:
            points.append((temp_c, "validation"))
    if procedure.repeat_point_c is not None:
        points.append((procedure.repeat_point_c, "repeat"))
    return [PlanPoint(index, temp_c, role) for index, (temp_c, role) in enumerate(points)]


def pose_order(procedure: Procedure, point_index: int) -> list[str]:
    """Poses of a point: forwards at even points, reversed at odd ones, so the last pose carries over."""
    poses = procedure.poses
    return poses if point_index % 2 == 0 else poses[::-1]


def _has_static(procedure: Procedure, pose: str) -> bool:
    return pose in procedure.position_poses or procedure.static_in_rate_poses


def _rate_segment_angles(procedure: Procedure, rate_dps: float) -> tuple[float, float, float]:
    ramp_deg = rate_dps**2 / procedure.accel_dps2
    settle_deg = max(procedure.settle.revolutions * 360.0, rate_dps * procedure.settle.min_s)
    record_deg = procedure.revolutions * 360.0
    return ramp_deg, settle_deg, record_deg


def _move_s(angle_deg: float, accel_dps2: float) -> float:
    """A rest-to-rest move under the acceleration limit (triangular profile)."""
    return 2.0 * math.sqrt(abs(angle_deg) / accel_dps2)


def angle_budgets(procedure: Procedure) -> dict[str, AngleBudget]:
    """Per pose, the largest |unwrapped table angle| the plan reaches (see the module docstring)."""
    budgets: dict[str, AngleBudget] = {}
    for pose in procedure.poses:
        best = AngleBudget(0.0, None, 0.0, 0.0, 0.0)
        if _has_static(procedure, pose):
            best = AngleBudget(max(procedure.static_hold.azimuths_deg), None, 0.0, 0.0, 0.0)
        if pose in procedure.rate_poses:
            for rate_dps in procedure.rates_dps:
                ramp_deg, settle_deg, record_deg = _rate_segment_angles(procedure, rate_dps)
                total_deg = ramp_deg + settle_deg + record_deg
                if total_deg > best.max_abs_angle_deg:
                    best = AngleBudget(total_deg, rate_dps, ramp_deg, settle_deg, record_deg)
        budgets[pose] = best
    return budgets


def max_total_angle_deg(procedure: Procedure) -> float:
    """The largest |unwrapped table angle| over every pose."""
    return max(budget.max_abs_angle_deg for budget in angle_budgets(procedure).values())


def _rate_sequence(procedure: Procedure, rate_dps: float) -> list[tuple[float, int]]:
    """(signed rate, repetition) in run order: ABBA +,−,−,+ or just +,−."""
    if procedure.abba:
        return [(rate_dps, 1), (-rate_dps, 1), (-rate_dps, 2), (rate_dps, 2)]
    return [(rate_dps, 1), (-rate_dps, 1)]


def build_plan(procedure: Procedure) -> list[Step]:
    """Every step of the campaign in run order, ids stable (see the module docstring)."""
    steps = [Step("warmup", "warmup", expected_duration_s=procedure.imu_warmup_min * 60.0)]
    previous_c = AMBIENT_C
    fixture_pose: str | None = None
    points = point_setpoints(procedure)
    noise_point = _noise_point(procedure, points)
    for point in points:
        at_point = Step(
            "",
            "soak",
            point=point.index,
            setpoint_c=point.setpoint_c,
            validation=not point.in_model,
            repeat=point.role == "repeat",
        )
        soak = procedure.soak
        ramp_s = abs(point.setpoint_c - previous_c) / procedure.ramp_c_per_min * 60.0
        steps.append(
            replace(
                at_point,
                id=f"p{point.index}/soak",
                settle_s=soak.min_after_setpoint_min * 60.0,
                expected_duration_s=ramp_s + _soak_floor_min(procedure) * 60.0,
                timeout_s=soak.timeout_h * 3600.0,
            )
        )
        previous_c = point.setpoint_c
        for pose in pose_order(procedure, point.index):
            in_pose = replace(at_point, pose=pose)
            steps.extend(_pose_steps(procedure, in_pose, flip=pose != fixture_pose))
            fixture_pose = pose
            noise = procedure.noise_record
            if noise is not None and noise.pose == pose and noise_point == point.index:
                steps.append(
                    replace(
                        in_pose,
                        id=f"p{point.index}/{pose}/noise",
                        kind="noise",
                        azimuth_deg=0.0,
                        record_s=noise.duration_min * 60.0,
                        expected_duration_s=noise.duration_min * 60.0,
                    )
                )
        steps.append(replace(at_point, id=f"p{point.index}/fit", kind="fit"))
    steps.append(Step("model", "model"))
    return steps


def _noise_point(procedure: Procedure, points: list[PlanPoint]) -> int | None:
    noise = procedure.noise_record
    if noise is None:
        return None
    if noise.point is not None:
        return noise.point
    return next(p.index for p in points if p.role == "model" and p.setpoint_c == noise.temperature_c)


def _pose_steps(procedure: Procedure, in_pose: Step, *, flip: bool) -> list[Step]:
    """The steps of one pose at one point; ``in_pose`` carries the point and the pose."""
    prefix = f"p{in_pose.point}/{in_pose.pose}"
    restabilise = procedure.restabilise
    if flip:
        pose_step = replace(
            in_pose,
            id=f"{prefix}/pose",
            kind="pose",
            flip=True,
            settle_s=restabilise.min_min * 60.0,
            expected_duration_s=OPERATOR_FLIP_ESTIMATE_S + _restabilise_floor_min(procedure) * 60.0,
            timeout_s=restabilise.timeout_h * 3600.0,
        )
    else:
        pose_step = replace(
            in_pose, id=f"{prefix}/pose", kind="pose", expected_duration_s=POSE_CHECK_ESTIMATE_S
        )
    steps = [pose_step]
    accel = procedure.accel_dps2
    if in_pose.pose in procedure.rate_poses:
        for rate_dps in procedure.rates_dps:
            _, settle_deg, record_deg = _rate_segment_angles(procedure, rate_dps)
            settle_s = settle_deg / rate_dps
            record_s = record_deg / rate_dps
            for signed_rate_dps, repetition in _rate_sequence(procedure, rate_dps):
                steps.append(
                    replace(
                        in_pose,
                        id=f"{prefix}/rate{number_label(signed_rate_dps, sign=True)}/{repetition}",
                        kind="rate",
                        commanded_rate_dps=signed_rate_dps,
                        settle_s=settle_s,
                        record_s=record_s,
                        expected_duration_s=2.0 * rate_dps / accel + settle_s + record_s,
                    )
                )
    if in_pose.pose is not None and _has_static(procedure, in_pose.pose):
        hold = procedure.static_hold
        angle_deg = 0.0
        for azimuth_deg in hold.azimuths_deg:
            move_s = _move_s(azimuth_deg - angle_deg, accel)
            angle_deg = azimuth_deg
            steps.append(
                replace(
                    in_pose,
                    id=f"{prefix}/static/{azimuth_label(azimuth_deg)}",
                    kind="static",
                    azimuth_deg=azimuth_deg,
                    settle_s=hold.settle_s,
                    record_s=hold.duration_s,
                    expected_duration_s=move_s + hold.settle_s + hold.duration_s,
                )
            )
    return steps


def _soak_floor_min(procedure: Procedure) -> float:
    """The least a soak waits once the air is at its set point: the fixed floor (or one full slope
    window), or the adaptive floor (the fit then decides)."""
    soak = procedure.soak
    if soak.mode == "adaptive":
        return soak.adaptive_min_min
    return max(soak.min_after_setpoint_min, soak.window_min)


def _restabilise_floor_min(procedure: Procedure) -> float:
    r = procedure.restabilise
    if r.mode == "adaptive":
        return r.adaptive_min_min
    return max(r.min_min, r.window_min)


def estimated_duration_s(plan: list[Step]) -> float:
    """Expected lab time of ``plan`` (or of what remains of it)."""
    return sum(step.expected_duration_s for step in plan)


LAB_TIME_PARTS = ("ramps", "soaks", "flips", "measurement")


def lab_time_breakdown_s(procedure: Procedure, plan: list[Step]) -> dict[str, float]:
    """``estimated_duration_s`` split into ``LAB_TIME_PARTS``: the chamber's ramps, the waits after them
    (warm-up and soaks), the flips (operator and re-stabilisation) and everything measured or moved."""
    parts = dict.fromkeys(LAB_TIME_PARTS, 0.0)
    previous_c = AMBIENT_C
    for step in plan:
        if step.kind == "soak":
            assert step.setpoint_c is not None
            ramp_s = abs(step.setpoint_c - previous_c) / procedure.ramp_c_per_min * 60.0
            previous_c = step.setpoint_c
            parts["ramps"] += ramp_s
            parts["soaks"] += step.expected_duration_s - ramp_s
        elif step.kind == "warmup":
            parts["soaks"] += step.expected_duration_s
        elif step.kind == "pose" and step.flip:
            parts["flips"] += step.expected_duration_s
        else:
            parts["measurement"] += step.expected_duration_s
    return parts
