"""The event loop of every fogcal run: uvloop's (libuv) rather than asyncio's pure-Python one.

A dry-run is bound by event-loop turns: each of its ~160 000 table polls is a request, a reply and the
task switches between them, all on one loop; libuv does a turn in a fraction of the time (see
``bench/modbus_rtt.py``). A lab run polls far less often but gets the same, well-tried loop, so that
what the dry-runs and tests exercise is what runs in the lab.
"""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from typing import Any, TypeVar

import uvloop

T = TypeVar("T")


def run(main: Coroutine[Any, Any, T]) -> T:
    """Run ``main`` to completion on a new uvloop event loop, as ``asyncio.run`` does on its own."""
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        return runner.run(main)
