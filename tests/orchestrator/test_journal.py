"""The SQLite campaign journal: durability settings, progress, points, timeline, clock, remeasure, kill -9."""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from orchestrator.journal import Journal, JournalError, point_of_step

CREATED_NS = 1_767_225_600_000_000_000


def campaign_meta(**changes: Any) -> dict[str, Any]:
    meta: dict[str, Any] = {
        "procedure_sha256": "a" * 64,
        "station_sha256": "b" * 64,
        "procedure_name": "full_temperature_tripartite",
        "created_ns": CREATED_NS,
        "dry_run": True,
        "software_version": "0.1.0",
        "seed": 7,
        "epoch_ns": CREATED_NS,
        "truth_sha256": "c" * 64,
    }
    meta.update(changes)
    return meta


def test_pragmas_and_campaign_record(tmp_path: Path) -> None:
    with Journal.create(tmp_path, campaign_meta()) as journal:
        assert journal._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        assert journal._db.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    connection = sqlite3.connect(tmp_path / "journal.sqlite")
    assert connection.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    connection.close()
    with Journal.open(tmp_path) as journal:
        assert journal.meta() == campaign_meta()
        assert journal.campaign_span() == (CREATED_NS, CREATED_NS)
        assert journal.integrity_ok()


def test_create_and_open_refuse_the_wrong_directory(tmp_path: Path) -> None:
    Journal.create(tmp_path, campaign_meta()).close()
    with pytest.raises(JournalError, match="already exists"):
        Journal.create(tmp_path, campaign_meta())
    with pytest.raises(JournalError, match="not a campaign directory"):
        Journal.open(tmp_path / "elsewhere")
    with pytest.raises(ValueError, match="created_ns"):
        Journal.create(tmp_path / "new", campaign_meta(created_ns=None))


def test_hash_mismatch_is_a_clear_error(tmp_path: Path) -> None:
    with Journal.create(tmp_path, campaign_meta()) as journal:
        journal.check_hashes("a" * 64, "b" * 64)
        with pytest.raises(JournalError) as caught:
            journal.check_hashes("a" * 64, "d" * 64)
    message = str(caught.value)
    assert (
        "station" in message
        and "bbbbbbbbbbbb" in message
        and "dddddddddddd" in message
        and "\n" not in message
    )


def test_steps_progress_and_attempts(tmp_path: Path) -> None:
    with Journal.create(tmp_path, campaign_meta()) as journal:
        journal.register_steps(["warmup", "p0/soak", "p0/+X/rate+10/1"])
        assert journal.mark_running("warmup", CREATED_NS + 1) == 1
        journal.mark_done("warmup", CREATED_NS + 2, None)
        assert journal.mark_running("p0/+X/rate+10/1", CREATED_NS + 3) == 1
        assert journal.mark_running("p0/+X/rate+10/1", CREATED_NS + 4) == 2  # resumed after a kill
        journal.mark_done("p0/+X/rate+10/1", CREATED_NS + 5, "p0_+X_rate+10_1.mcap")
        with pytest.raises(JournalError, match="was not running"):
            journal.mark_done("p0/soak", CREATED_NS + 6, None)
        journal.register_steps(["warmup", "p0/soak"])
    with Journal.open(tmp_path) as journal:
        assert journal.done_steps() == ["warmup", "p0/+X/rate+10/1"]
        assert journal.is_done("warmup") and not journal.is_done("p0/soak")
        status = journal.status()
        assert (status.steps_done, status.steps_pending, status.steps_running) == (2, 1, ())
        assert status.last_time_ns == CREATED_NS + 5
        assert [row.point for row in journal.steps()] == [None, 0, 0]


def test_points_and_events_are_strict_json(tmp_path: Path) -> None:
    with Journal.create(tmp_path, campaign_meta()) as journal:
        journal.record_point(0, {"index": 0, "gyro": {"bias_dph": [1.5, float("nan"), 2.0]}})
        journal.record_point(0, {"index": 0, "gyro": {"bias_dph": [1.25, 0.5, 2.0]}})
        journal.log_event(CREATED_NS + 10, "prompt", {"pose": "+Y", "slope": float("inf")})
        journal.log_event(CREATED_NS + 20, "response", {"answer": "done"})
        with pytest.raises(ValueError, match="allowed: prompt"):
            journal.log_event(CREATED_NS + 30, "coffee", {})
    with Journal.open(tmp_path) as journal:
        assert journal.points() == [(0, {"index": 0, "gyro": {"bias_dph": [1.25, 0.5, 2.0]}})]
        assert journal.point(1) is None
        events = journal.events()
        assert [(e.t_ns, e.kind) for e in events] == [
            (CREATED_NS + 10, "prompt"),
            (CREATED_NS + 20, "response"),
        ]
        assert events[0].detail == {"pose": "+Y", "slope": None}
        assert journal.status().last_event == events[1]
        raw = journal._db.execute("SELECT detail FROM events ORDER BY event_id").fetchone()[0]
        assert "Infinity" not in raw


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(times=st.lists(st.integers(min_value=CREATED_NS - 10**12, max_value=CREATED_NS + 10**12), max_size=12))
def test_the_clock_never_moves_backwards(tmp_path_factory: pytest.TempPathFactory, times: list[int]) -> None:
    directory = tmp_path_factory.mktemp("clock")
    with Journal.create(directory, campaign_meta()) as journal:
        latest = CREATED_NS
        for index, t_ns in enumerate(times):
            if index % 2:
                journal.advance_clock(t_ns)
            else:
                journal.log_event(t_ns, "info", {"index": index})
            latest = max(latest, t_ns)
            assert journal.last_time_ns() == latest
    with Journal.open(directory) as journal:
        assert journal.last_time_ns() == latest


def test_supersede_point_moves_its_files_and_reopens_its_steps(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir(parents=True)
    with Journal.create(tmp_path, campaign_meta()) as journal:
        for step_id, name in (("p0/+X/rate+10/1", "a.mcap"), ("p1/+X/rate+10/1", "b.mcap"), ("model", None)):
            journal.mark_running(step_id, CREATED_NS + 1)
            if name:
                (data / name).write_bytes(b"segment")
            journal.mark_done(step_id, CREATED_NS + 2, name)
        journal.record_point(1, {"index": 1})
        moved = journal.supersede_point(1, dependent_steps=["model"])
        assert moved == [data / "superseded" / "b.mcap"] and (data / "a.mcap").exists()
        assert journal.done_steps() == ["p0/+X/rate+10/1"] and journal.point(1) is None
        assert journal.status().steps_superseded == 2
        journal.mark_running("p1/+X/rate+10/1", CREATED_NS + 3)
        (data / "b.mcap").write_bytes(b"measured again")
        journal.mark_done("p1/+X/rate+10/1", CREATED_NS + 4, "b.mcap")
        with pytest.raises(JournalError, match="point 5 has no steps"):
            journal.supersede_point(5)
    with Journal.open(tmp_path) as journal:
        assert (data / "b.mcap").read_bytes() == b"measured again"
        assert journal.is_done("p1/+X/rate+10/1") and not journal.is_done("model")


def test_a_kill_between_supersede_and_the_file_moves_is_finished_on_open(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir(parents=True)
    with Journal.create(tmp_path, campaign_meta()) as journal:
        journal.mark_running("p2/+Z/static/000", CREATED_NS)
        (data / "c.mcap").write_bytes(b"old")
        journal.mark_done("p2/+Z/static/000", CREATED_NS + 1, "c.mcap")
        journal._db.execute("UPDATE steps SET state = 'superseded'")  # as if killed before moving the files
    Journal.open(tmp_path).close()
    assert not (data / "c.mcap").exists() and (data / "superseded" / "c.mcap").read_bytes() == b"old"


def test_point_of_step() -> None:
    assert point_of_step("p12/+Y/rate-50/2") == 12
    assert point_of_step("warmup") is None and point_of_step("model") is None


KILLED_WRITER = textwrap.dedent(
    """
    import sys
    from orchestrator.journal import Journal
    from tests.orchestrator.test_journal import CREATED_NS, campaign_meta

    journal = Journal.create(sys.argv[1], campaign_meta())
    i = 0
    while True:
        step = f"p{i % 5}/+X/rate+10/{i}"
        journal.mark_running(step, CREATED_NS + 10 * i)
        journal.log_event(CREATED_NS + 10 * i + 1, "info", {"step": step})
        journal.mark_done(step, CREATED_NS + 10 * i + 2, f"{i}.mcap")
        journal.record_point(i % 5, {"index": i % 5, "after_step": i})
        print(i, flush=True)
        i += 1
    """
)


def test_kill_9_at_any_instant_leaves_a_consistent_journal(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[2]
    child = subprocess.Popen(
        [sys.executable, "-c", KILLED_WRITER, str(tmp_path)], cwd=root, stdout=subprocess.PIPE, text=True
    )
    completed = -1
    try:
        assert child.stdout is not None
        while completed < 40:
            completed = int(child.stdout.readline())
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    with Journal.open(tmp_path) as journal:
        assert journal.integrity_ok()
        done = journal.done_steps()
        assert len(done) >= completed + 1
        assert done == [f"p{i % 5}/+X/rate+10/{i}" for i in range(len(done))]
        rows = journal.steps()
        assert sum(row.state == "running" for row in rows) <= 1
        assert all(row.file == f"{i}.mcap" for i, row in enumerate(rows) if row.state == "done")
        assert journal.last_time_ns() >= max(row.ended_ns or 0 for row in rows)
        assert len(journal.events()) in (len(done), len(done) + 1)
        assert all(result["after_step"] >= len(done) - 5 for _index, result in journal.points())
