"""The terminal back-end of the Operator interface: a person flips the fixture when asked.

Flips come hours apart, sometimes at night, so a prompt rings the terminal bell, runs the station's
notification command, and draws the fixture with the face that must point up, so that nobody has to
work out which axis is which from a label.
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
import threading
from collections.abc import Callable
from typing import TextIO

from drivers.operator import OperatorResponse, PoseRequest

_AXIS_WORDS = {"X": "X arrow", "Y": "Y arrow", "Z": "Z arrow"}


def draw_pose(pose: str) -> str:
    """An isometric sketch of the fixture with the face whose normal is ``pose`` on top."""
    sign, axis = pose[0], pose[1]
    up = f"{sign}{axis}"
    pointing = "UP (away from the table)" if sign == "+" else "UP: the face OPPOSITE the arrow is down"
    label = f" {up} ".center(13)
    lines = [
        "            ^  table axis (up)",
        "            |",
        "       +-------------+",
        "      /" + label + "/|",
        "     /  this face  / |",
        "    /   on top    /  |",
        "   +-------------+   |",
        "   |             |   +",
        "   |   fixture   |  /",
        "   |             | /",
        "   +-------------+/",
        "  ===== rate table =====",
        "",
        f"  Put the fixture so that the IMU's {_AXIS_WORDS[axis]} points {'up' if sign == '+' else 'down'}:",
        f"  body axis {up} along the table axis, {pointing}.",
    ]
    return "\n".join(lines)


class TerminalOperator:
    """Prompts on a terminal and waits for the person to confirm (Enter) or abort (``a``)."""

    def __init__(
        self,
        *,
        stream: TextIO | None = None,
        read_line: Callable[[], str] | None = None,
        operator_name: str = "",
        interactive: bool | None = None,
    ) -> None:
        self._stream = stream or sys.stdout
        self._read_line = read_line or sys.stdin.readline
        self._operator_name = operator_name
        # A pause waits only for a person who can see it: stdin and the output on a terminal.
        self.interactive = (
            interactive
            if interactive is not None
            else read_line is None and sys.stdin.isatty() and self._stream.isatty()
        )

    async def request_pose(self, request: PoseRequest) -> OperatorResponse:
        out = self._stream
        who = f", {self._operator_name}" if self._operator_name else ""
        out.write("\a\n" + "=" * 60 + "\n")
        out.write(f"Fixture flip needed{who}: point {request.point} ({request.setpoint_c:g} °C)\n")
        if request.reason:
            out.write(f"!! {request.reason}\n")
        if request.previous_pose:
            out.write(f"The fixture is now in {request.previous_pose}. The table is stopped and disabled.\n")
        out.write(draw_pose(request.pose) + "\n\n")
        out.write("Open the chamber, flip the fixture, close the chamber, then press Enter ")
        out.write("(type 'a' and Enter to stop the campaign; it can be resumed).\n> ")
        out.flush()
        line = await self._read_line_async()
        if line == "":
            return OperatorResponse("abort", "end of input at the terminal")
        if line.strip().lower() in {"a", "abort", "q", "quit"}:
            return OperatorResponse("abort", "operator stopped the campaign")
        return OperatorResponse("done", "confirmed at the terminal")

    async def wait_at_pause(self, reason: str) -> bool:
        if not self.interactive:
            return False
        out = self._stream
        out.write("\a\n" + "=" * 60 + "\n")
        out.write(f"Campaign paused: {reason}\n")
        out.write("The table is stopped and disabled; the chamber is in the station's safe state.\n")
        out.write("Fix the cause, then press Enter to continue (a latched table fault is reset),\n")
        out.write("or type 'q' and Enter to stop here; the campaign can be resumed later.\n> ")
        out.flush()
        line = await self._read_line_async()
        return line != "" and line.strip().lower() not in {"q", "quit", "a", "abort"}

    async def _read_line_async(self) -> str:
        # A daemon thread rather than the loop's executor: an interrupted prompt leaves the thread
        # blocked on the terminal, and asyncio.run would wait for an executor thread at shutdown.
        loop = asyncio.get_running_loop()
        answer: asyncio.Future[str] = loop.create_future()

        def deliver(line: str | None, error: BaseException | None) -> None:
            if answer.done():
                return
            if error is not None:
                answer.set_exception(error)
            else:
                answer.set_result(line or "")

        def read() -> None:
            try:
                line = self._read_line()
            except Exception as exc:
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(deliver, None, exc)
                return
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(deliver, line, None)

        threading.Thread(target=read, name="terminal prompt", daemon=True).start()
        return await answer

    async def close(self) -> None:
        return None
