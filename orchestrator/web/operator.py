"""The ``web`` operator: each pose prompt waits for a person to confirm it in the console's page.

The wait is a future the console's confirm request completes, so it costs nothing while it waits; on a
dry-run's virtual clock no time passes meanwhile (the clock moves only in the engine's sleeps).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from drivers.operator import OperatorResponse, PoseRequest


class WebOperator:
    """Prompts are shown by the console (``pending``) and answered by :meth:`confirm` or :meth:`abort`."""

    def __init__(self, *, operator_name: str = "") -> None:
        self.operator_name = operator_name
        self.pending: PoseRequest | None = None
        self._answer: asyncio.Future[OperatorResponse] | None = None
        self._on_change: Callable[[], None] = lambda: None

    def on_change(self, callback: Callable[[], None]) -> None:
        """``callback`` runs whenever a prompt starts or ends (the console pushes its state then)."""
        self._on_change = callback

    async def request_pose(self, request: PoseRequest) -> OperatorResponse:
        self._answer = asyncio.get_running_loop().create_future()
        self.pending = request
        self._on_change()
        try:
            return await self._answer
        finally:
            self.pending = None
            self._answer = None
            self._on_change()

    def confirm(self, prompt_id: str) -> bool:
        """The person says the fixture is in the pose of prompt ``prompt_id``; False if that prompt is
        not the one awaited (answered already, or an old page)."""
        return self._answer_with(prompt_id, OperatorResponse("done", "confirmed in the web console"))

    def abort(self, detail: str) -> bool:
        if self.pending is None:
            return False
        return self._answer_with(self.pending.prompt_id, OperatorResponse("abort", detail))

    def _answer_with(self, prompt_id: str, response: OperatorResponse) -> bool:
        if self.pending is None or self.pending.prompt_id != prompt_id or self._answer is None:
            return False
        if not self._answer.done():
            self._answer.set_result(response)
        return True

    async def wait_at_pause(self, reason: str) -> bool:
        # A pause is answered in the console itself (its resume and stop), not by the operator.
        return False

    async def close(self) -> None:
        self.abort("the campaign ended")
