"""What the console's page shows, as one JSON object (``GET /api/state``, docs/web-console.md).

Progress, the prompts and their answers and the points' results are read from the journal, so a
console of a running campaign and ``fogcal serve`` of its directory (another process) agree with
``fogcal status``. A live console adds what only the running process knows: the engine's view (the
step under way, the chamber, the IMU temperature), the table's last poll, the trend of the last hour,
the prompt awaited and the pause. Nothing here writes: the console only reads.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.chamber import ChamberState
from drivers.clock import NS_PER_S
from drivers.table import TableState
from orchestrator.campaign_dir import CampaignDir
from orchestrator.journal import Journal
from orchestrator.soak import SoakStatus
from orchestrator.view import View
from orchestrator.web.operator import WebOperator
from procedures.measure.plan import Step, estimated_duration_s

TREND_SPAN_S = 3600.0
# A chamber poll is at most 10 s of campaign time apart: an hour of them, and a little slack.
TREND_MAX_SAMPLES = 400
MESSAGES_KEPT = 8
FORMAT = "fogcal-console-state/1"


@dataclass(frozen=True)
class CampaignInfo:
    directory: Path
    procedure: str
    station: str
    dry_run: bool


def _finite(value: float | None) -> float | None:
    return value if value is not None and math.isfinite(value) else None


def _point_row(index: int, point: dict[str, Any]) -> dict[str, Any]:
    quality = point.get("quality") or {}
    checks = quality.get("checks") or {}
    gyro = point.get("gyro") or {}
    accel = point.get("accel") or {}
    return {
        "index": index,
        "setpoint_c": point.get("setpoint_c"),
        "imu_temperature_c": point.get("imu_temperature_c"),
        "pass": bool(quality.get("pass", True)),
        "failed": sorted(name for name, check in checks.items() if check.get("pass") is False),
        "gyro_bias_dph": gyro.get("bias_dph"),
        "gyro_scale_factor_ppm": gyro.get("scale_factor_ppm"),
        "accel_bias_ug": accel.get("bias_ug"),
    }


def journal_state(info: CampaignInfo, plan: list[Step], journal: Journal) -> dict[str, Any]:
    """The part of the state the journal holds: progress, ETA, the last prompt and answer, the points."""
    done = set(journal.done_steps())
    remaining = [s for s in plan if s.id not in done]
    count = len(plan) - len(remaining)
    prompts: dict[str, dict[str, Any]] = {}
    last_prompt: str | None = None
    for event in journal.events():
        if event.kind == "prompt":
            last_prompt = str(event.detail.get("prompt_id"))
            prompts[last_prompt] = {
                "id": last_prompt,
                "pose": event.detail.get("pose"),
                "reason": event.detail.get("reason") or "",
                "answer": None,
            }
        elif event.kind == "response" and event.detail.get("prompt_id") in prompts:
            prompts[str(event.detail["prompt_id"])]["answer"] = {
                "response": event.detail.get("response"),
                "pose_detected": event.detail.get("pose_detected"),
                "accepted": event.detail.get("accepted"),
            }
    files = CampaignDir(info.directory)
    complete = journal.is_done("model")
    return {
        "format": FORMAT,
        "campaign": {
            "directory": str(info.directory),
            "procedure": info.procedure,
            "station": info.station,
            "dry_run": info.dry_run,
        },
        "progress": {
            "done": count,
            "total": len(plan),
            "text": f"{count} of {len(plan)} steps",
            "next_step": remaining[0].id if remaining else None,
            "phase": remaining[0].kind if remaining else "complete",
            "eta_s": estimated_duration_s(remaining),
        },
        "prompt": prompts[last_prompt] if last_prompt is not None else None,
        "points": [_point_row(index, point) for index, point in journal.points()],
        "complete": complete,
        "report": "/report.html" if complete and files.report.is_file() else None,
        # A read-only view: live values, controls and the end of the stream are a live console's.
        "chamber": None,
        "table": None,
        "imu": None,
        "trend": None,
        "control": {"live": False, "can_control": False},
        "messages": [],
        "ended": None,
        "final": complete,
    }


class LiveState:
    """The running campaign's state: the journal's part and what the engine shows (a :class:`View` tee).

    ``version`` counts changes; the server pushes a new state only when it moved, at a bounded rate."""

    def __init__(
        self,
        info: CampaignInfo,
        plan: list[Step],
        journal: Journal,
        *,
        operator: WebOperator | None = None,
        can_control: bool = True,
    ) -> None:
        self.info = info
        self.plan = plan
        self.journal = journal
        self.operator = operator
        self.can_control = can_control
        self.version = 0
        self.table: Callable[[], TableState | None] = lambda: None
        self._step: tuple[Step, int] | None = None
        self._status = ""
        self._fraction: float | None = None
        self._chamber: ChamberState | None = None
        self._imu_temperature_c: float | None = None
        self._trend: deque[tuple[int, float | None, float | None, float | None]] = deque(
            maxlen=TREND_MAX_SAMPLES
        )
        self._messages: deque[str] = deque(maxlen=MESSAGES_KEPT)
        self.pausing = False
        self.paused: str | None = None
        self.stopping: str | None = None
        self.ended: dict[str, Any] | None = None
        if operator is not None:
            operator.on_change(self.changed)

    def changed(self) -> None:
        self.version += 1

    def wrap(self, inner: View) -> View:
        return _TeeView(inner, self)

    def snapshot(self) -> dict[str, Any]:
        state = journal_state(self.info, self.plan, self.journal)
        progress = state["progress"]
        if self._step is not None and not state["complete"]:
            step, position = self._step
            progress.update(
                step=step.id,
                phase=f"{step.kind}: {self._status}" if self._status else step.kind,
                step_fraction=self._fraction,
                eta_s=estimated_duration_s(self.plan[position - 1 :]),
            )
        chamber = self._chamber
        state["chamber"] = (
            None
            if chamber is None
            else {
                "air_c": _finite(chamber.air_c),
                "setpoint_c": _finite(chamber.setpoint_c),
                "mode": chamber.mode,
                "alarm": chamber.alarm,
            }
        )
        table = self.table()
        state["table"] = (
            None
            if table is None
            else {
                "rate_dps": _finite(table.rate_dps),
                "angle_deg": _finite(table.angle_deg),
                "enabled": table.enabled,
                "fault": table.fault,
            }
        )
        state["imu"] = None if self._imu_temperature_c is None else {"temperature_c": self._imu_temperature_c}
        state["trend"] = self._trend_json()
        prompt = state["prompt"]
        pending = self.operator.pending if self.operator is not None else None
        if pending is not None:
            state["prompt"] = {
                **(prompt if prompt is not None and prompt["id"] == pending.prompt_id else {}),
                "id": pending.prompt_id,
                "pose": pending.pose,
                "point": pending.point,
                "setpoint_c": pending.setpoint_c,
                "previous_pose": pending.previous_pose,
                "attempt": pending.attempt,
                "reason": pending.reason,
                "answer": None,
            }
        if state["prompt"] is not None:
            state["prompt"]["awaiting"] = pending is not None
        state["control"] = {
            "live": True,
            "can_control": self.can_control,
            "pausing": self.pausing,
            "paused": self.paused,
            "stopping": self.stopping,
        }
        state["messages"] = list(self._messages)
        state["ended"] = self.ended
        state["final"] = self.ended is not None
        return state

    def _trend_json(self) -> dict[str, list[Any]]:
        if not self._trend:
            return {"t_s": [], "air_c": [], "imu_c": [], "rate_dps": []}
        newest_ns = self._trend[-1][0]
        rows = [r for r in self._trend if newest_ns - r[0] <= TREND_SPAN_S * NS_PER_S]
        return {
            "t_s": [(r[0] - newest_ns) / NS_PER_S for r in rows],
            "air_c": [r[1] for r in rows],
            "imu_c": [r[2] for r in rows],
            "rate_dps": [r[3] for r in rows],
        }

    # -- what the engine's view is told ---------------------------------------------------------------

    def on_step(self, step: Step, position: tuple[int, int]) -> None:
        self._step = (step, position[0])
        self._status = ""
        self._fraction = None
        self.changed()

    def on_status(self, text: str) -> None:
        self._status = text
        self.changed()

    def on_chamber(self, state: ChamberState, imu_temperature_c: float | None) -> None:
        self._chamber = state
        # The engine's value is a numpy scalar (the last sample of an IMU block).
        imu_c = None if imu_temperature_c is None else _finite(float(imu_temperature_c))
        self._imu_temperature_c = imu_c
        table = self.table()
        rate = None if table is None else _finite(table.rate_dps)
        self._trend.append((state.t_ns, _finite(state.air_c), imu_c, rate))
        self.changed()

    def on_progress(self, fraction: float) -> None:
        self._fraction = min(1.0, max(0.0, fraction))
        self.changed()

    def on_message(self, text: str) -> None:
        self._messages.append(text)
        self.changed()


class _TeeView:
    """The engine's view, with every event also given to the console's state."""

    def __init__(self, inner: View, state: LiveState) -> None:
        self._inner = inner
        self._state = state

    def step(self, step: Step, position: tuple[int, int]) -> None:
        self._inner.step(step, position)
        self._state.on_step(step, position)

    def status(self, text: str) -> None:
        self._inner.status(text)
        self._state.on_status(text)

    def soak(self, what: str, status: SoakStatus) -> None:
        self._inner.soak(what, status)
        self._state.on_status(f"{what}: {status.describe()}")

    def chamber(self, state: ChamberState, imu_temperature_c: float | None) -> None:
        self._inner.chamber(state, imu_temperature_c)
        self._state.on_chamber(state, imu_temperature_c)

    def progress(self, fraction: float) -> None:
        self._inner.progress(fraction)
        self._state.on_progress(fraction)

    def point(self, point: dict[str, Any]) -> None:
        self._inner.point(point)
        self._state.changed()

    def message(self, text: str) -> None:
        self._inner.message(text)
        self._state.on_message(text)

    def note(self, text: str) -> None:
        self._inner.note(text)
        self._state.on_message(text)

    def aside(self) -> AbstractContextManager[None]:
        return self._inner.aside()

    def close(self) -> None:
        self._inner.close()
