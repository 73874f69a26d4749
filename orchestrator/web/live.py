"""The console of a running campaign: its state, its server, and the pause and stop it asks for.

The campaign's runner (``orchestrator.commands.run_engine``) wraps its view, attaches the engine's
controls, starts the console before the devices connect, waits at a pause through it, and closes it
with the campaign's ending, which the page gets as its final event.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

from drivers.table import TableState
from orchestrator.journal import Journal
from orchestrator.view import View
from orchestrator.web.bind import Listener
from orchestrator.web.operator import WebOperator
from orchestrator.web.server import Console, Controls
from orchestrator.web.state import CampaignInfo, LiveState
from procedures.measure.plan import Step


class LiveConsole:
    def __init__(
        self,
        listener: Listener,
        info: CampaignInfo,
        plan: list[Step],
        journal: Journal,
        *,
        operator: WebOperator | None,
        say: Callable[[str], None],
    ) -> None:
        self.state = LiveState(info, plan, journal, operator=operator)
        self._pause: Callable[[str], None] = lambda reason: None
        self._stop: Callable[[str], None] = lambda reason: None
        self._pause_answer: asyncio.Future[bool] | None = None
        self.server = Console(
            listener,
            info.directory,
            self.state.snapshot,
            lambda: self.state.version,
            controls=Controls(self._request_pause, self._request_resume, self._request_stop),
            operator=operator,
            say=say,
        )

    def wrap(self, view: View) -> View:
        return self.state.wrap(view)

    def attach(
        self,
        *,
        table: Callable[[], TableState | None],
        pause: Callable[[str], None],
        stop: Callable[[str], None],
    ) -> None:
        """The engine's table reading and what a pause or a stop request calls."""
        self.state.table = table
        self._pause = pause
        self._stop = stop

    async def start(self) -> None:
        await self.server.start()

    async def wait_at_pause(self, reason: str) -> bool:
        """The campaign paused (hardware safe): True at a resume in the page, False at a stop there."""
        self._pause_answer = asyncio.get_running_loop().create_future()
        self.state.pausing = False
        self.state.paused = reason
        self.state.changed()
        try:
            return await self._pause_answer
        finally:
            self._pause_answer = None
            self.state.paused = None
            self.state.changed()

    async def close(self, ending: dict[str, Any]) -> None:
        self.state.ended = ending
        self.state.changed()
        await self.server.close()

    def _request_pause(self) -> str | None:
        state = self.state
        if state.stopping or state.paused or state.pausing:
            return "the campaign is already pausing, paused or stopping"
        state.pausing = True
        state.changed()
        self._pause("paused at the web console")
        return None

    def _request_resume(self) -> str | None:
        if self._pause_answer is None or self._pause_answer.done():
            return "the campaign is not paused"
        self._pause_answer.set_result(True)
        return None

    def _request_stop(self) -> str | None:
        state = self.state
        if state.stopping:
            return "the campaign is already stopping"
        state.stopping = "stop requested at the web console"
        state.changed()
        if self._pause_answer is not None and not self._pause_answer.done():
            # Paused: the hardware is safe already; ending the pause ends the run as resumable.
            self._pause_answer.set_result(False)
        else:
            self._stop("the web console")
        return None
