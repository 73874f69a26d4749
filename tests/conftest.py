"""The test session shares the machine between pytest-xdist workers.

A ``realtime`` test paces real devices against the wall clock (a simulated IMU streaming at 50× speed
into a separate process, a watchdog timing a frozen host): a second worker busy with a dry-run takes the
CPU time it needs, and frames are lost to the load, not to a bug. Such a test takes the session's lock
exclusively, every other test shares it, so a ``realtime`` test runs while no other test does and the
rest run in parallel. Without xdist there is one process and the lock is never contended.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

_RUN_ID = os.environ.get("PYTEST_XDIST_TESTRUNUID")


def _lock_path(run_id: str) -> Path:
    return Path(tempfile.gettempdir()) / f"fogcal-tests-{run_id}.lock"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    if _RUN_ID is None:
        yield
        return
    exclusive = item.get_closest_marker("realtime") is not None
    with open(_lock_path(_RUN_ID), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def pytest_sessionfinish(session: pytest.Session) -> None:
    # A worker that has finished runs no more tests: a worker still running reopens the file if it
    # needs it, and the last one to finish leaves nothing behind.
    if _RUN_ID is not None:
        _lock_path(_RUN_ID).unlink(missing_ok=True)
