"""Shared support of the end-to-end campaign tests: ``fogcal`` in a subprocess, watching a campaign's
journal and files while it runs, killing it at a chosen moment, and checking a campaign directory.

Each reference campaign (an uninterrupted dry-run) runs once per test session and is shared: dry-runs
are deterministic, so a killed-and-resumed campaign's points completed before the kill must equal the
reference's bit for bit.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.reader import make_reader

SHORT_PROCEDURE = Path(__file__).with_name("short_campaign.yaml")
PROCESS_TIMEOUT_S = 900.0

_references: dict[str, Path] = {}


def fogcal_argv(*args: str | Path) -> list[str]:
    """The installed ``fogcal`` command (its entry point where the console script is missing)."""
    script = Path(sys.executable).with_name("fogcal")
    command = [str(script)] if script.is_file() else [sys.executable, "-c", _ENTRY_POINT]
    return [*command, *map(str, args)]


_ENTRY_POINT = "import sys; from orchestrator.cli import main; sys.exit(main())"


def run_fogcal(*args: str | Path, timeout_s: float = PROCESS_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
    return subprocess.run(fogcal_argv(*args), capture_output=True, text=True, timeout=timeout_s, check=False)


def reference_campaign(base: Path, procedure: str | Path) -> Path:
    """An uninterrupted dry-run of ``procedure`` (seed 1), made once per session under ``base``."""
    key = str(procedure)
    if key not in _references:
        out = base / f"reference-{Path(key).stem}"
        done = run_fogcal("dry-run", "--procedure", procedure, "--out", out)
        assert done.returncode == 0, done.stderr
        _references[key] = out
    return _references[key]


@dataclass
class Running:
    """A ``fogcal`` subprocess whose output lines are collected by a thread (so its pipe never fills)."""

    process: subprocess.Popen[str]
    lines: list[str] = field(default_factory=list)
    _reader: threading.Thread | None = None

    @classmethod
    def start(cls, *args: str | Path, stdin: int | IO[Any] | None = subprocess.DEVNULL) -> Running:
        process = subprocess.Popen(
            fogcal_argv(*args),
            stdin=stdin,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
        )
        running = cls(process)
        running._reader = threading.Thread(target=running._read, daemon=True)
        running._reader.start()
        return running

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_until(
        self,
        condition: Callable[[], bool],
        what: str,
        timeout_s: float = PROCESS_TIMEOUT_S,
        poll_s: float = 0.01,
    ) -> None:
        """Poll ``condition`` every ``poll_s`` until it holds; fail if the process ends first."""
        deadline = time.monotonic() + timeout_s
        while not condition():
            if self.process.poll() is not None:
                raise AssertionError(
                    f"fogcal exited ({self.process.returncode}) before {what}:\n"
                    + "\n".join(self.lines[-30:])
                )
            if time.monotonic() > deadline:
                self.kill()
                raise AssertionError(f"timed out waiting for {what}")
            time.sleep(poll_s)

    def freeze_when(self, condition: Callable[[], bool], what: str) -> None:
        """Stop the process (SIGSTOP) at a moment ``condition`` holds, checked again once it is frozen.

        A dry-run passes through a state in milliseconds, faster than a poll sees reliably; a state seen
        while the process runs may be gone by the time a signal lands. Frozen, with its recorder process
        (which writes the segment files), what the files and the journal say no longer moves, so the
        caller kills at a moment it has verified.
        """
        while True:
            self.wait_until(condition, what, poll_s=0.001)
            frozen = [self.process.pid, *_descendants(self.process.pid)]
            for pid in frozen:
                os.kill(pid, signal.SIGSTOP)
            if condition():
                return
            for pid in frozen:
                os.kill(pid, signal.SIGCONT)

    def signal(self, signum: int) -> None:
        os.kill(self.process.pid, signum)

    def kill(self) -> None:
        if self.process.poll() is None:
            self.signal(signal.SIGKILL)
        self.wait()

    def wait(self, timeout_s: float = PROCESS_TIMEOUT_S) -> int:
        code = self.process.wait(timeout_s)
        if self._reader is not None:
            self._reader.join(10.0)
        return code


def _descendants(pid: int) -> list[int]:
    """The processes started by ``pid`` and by those, from /proc."""
    parents: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # ended meanwhile
        parents.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found: list[int] = []
    todo = [pid]
    while todo:
        children = parents.get(todo.pop(), [])
        found += children
        todo += children
    return found


# -- the journal, read as another process would while the campaign runs ---------------------------------


def _query(directory: Path, sql: str, args: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    path = directory / "journal.sqlite"
    if not path.exists():
        return []
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=30.0)
    try:
        return db.execute(sql, args).fetchall()
    except sqlite3.OperationalError:
        return []  # not yet created
    finally:
        db.close()


def step_states(directory: Path) -> dict[str, str]:
    rows = _query(directory, "SELECT step_id, state FROM steps WHERE state != 'superseded'")
    return {str(step_id): str(state) for step_id, state in rows}


def running_steps(directory: Path) -> list[str]:
    return [row[0] for row in _query(directory, "SELECT step_id FROM steps WHERE state = 'running'")]


def events(directory: Path, kind: str) -> list[dict[str, Any]]:
    rows = _query(directory, "SELECT detail FROM events WHERE kind = ? ORDER BY event_id", (kind,))
    return [json.loads(row[0]) for row in rows]


def step_attempts(directory: Path, step_id: str) -> int:
    rows = _query(
        directory, "SELECT attempts FROM steps WHERE step_id = ? AND state != 'superseded'", (step_id,)
    )
    return int(rows[0][0]) if rows else 0


# -- checking a campaign directory ----------------------------------------------------------------------


def calibration(directory: Path) -> dict[str, Any]:
    result: dict[str, Any] = json.loads((directory / "calibration.json").read_text(encoding="utf-8"))
    return result


def points_by_index(directory: Path) -> dict[int, str]:
    """Each point object of ``calibration.json`` as canonical JSON text (equal text: equal bits)."""
    return {p["index"]: json.dumps(p, sort_keys=True) for p in calibration(directory)["points"]}


def segment_records(path: Path) -> list[dict[str, Any]]:
    """The ``/campaign/segment`` messages of a file, read through the indexed (summary) reader."""
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, f"{path}: no summary or chunk index"
        return [json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=["/campaign/segment"])]


def check_data_dir(directory: Path) -> list[dict[str, Any]]:
    """Every ``data/*.mcap`` opens indexed, each segment id appears once, and every done step's file is
    there; returns the segment records."""
    data = directory / "data"
    records: list[dict[str, Any]] = []
    for path in sorted(data.glob("*.mcap")):
        records.extend(segment_records(path))
    ids = [r["segment_id"] for r in records]
    duplicates = sorted({i for i in ids if ids.count(i) > 1})
    assert not duplicates, f"segments recorded twice in data/: {duplicates}"
    assert not list(data.glob("*.part")), "a partial file was left in data/"
    for step_id, file in _query(directory, "SELECT step_id, file FROM steps WHERE state = 'done'"):
        if file is not None and file != "calibration.json":
            assert (data / file).is_file(), f"done step {step_id}: its file {file} is missing"
    return records


def all_plan_steps_done(directory: Path, plan_ids: list[str]) -> bool:
    states = step_states(directory)
    return all(states.get(step_id) == "done" for step_id in plan_ids)


def wait_for_file_size(path: Path, size_bytes: int) -> Callable[[], bool]:
    def grown() -> bool:
        try:
            return path.stat().st_size >= size_bytes
        except FileNotFoundError:
            return False

    return grown


__all__ = ["SHORT_PROCEDURE", "Running", "check_data_dir", "reference_campaign", "run_fogcal"]
