"""Shared fixtures of the orchestrator tests."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def quick_dry_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete ``fogcal dry-run --procedure quick`` campaign directory, made once per session (about
    a minute). Treat it as read-only: copy it before writing anything into it."""
    directory = tmp_path_factory.mktemp("quick-dry-run") / "campaign"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "orchestrator.cli",
            "dry-run",
            "--procedure",
            "quick",
            "--out",
            str(directory),
        ],
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert done.returncode == 0, f"dry-run failed ({done.returncode}): {done.stderr[-2000:]}"
    return directory
