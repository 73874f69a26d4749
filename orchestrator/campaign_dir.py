"""The campaign directory: the one place that names its files, and the durable way to write them.

Layout (docs/campaign-directory.md)::

    DIR/journal.sqlite            the journal (SQLite, WAL): what is done, what runs, every event
    DIR/procedure.yaml            the procedure and the station as used (byte copies)
    DIR/station.yaml
    DIR/fogcal.log                every log line of every run of the campaign
    DIR/calibration.json          written when the model step completes, and by ``fogcal fit``
    DIR/report.html               the calibration report
    DIR/truth.yaml                a dry-run only: the truth it simulated,
    DIR/truth_at_points.json      and that truth evaluated at each measured point
    DIR/data/<segment>.mcap       one file per completed segment
    DIR/data/<segment>.mcap.part  the segment being recorded
    DIR/data/incomplete/          interrupted or unconfirmed segment files, never fitted
    DIR/data/superseded/          files of steps measured again (``fogcal resume --remeasure``)

A campaign of several units (``imus:`` with more than one) keeps each unit's files in a campaign
directory of its own, ``DIR/units/<serial>/`` (journal, procedure, a one-unit station, data,
calibration, report, truth), and ``DIR`` holds the shared journal, inputs and log, ``summary.json`` and
the summary ``report.html``.

Every whole-file write goes through :func:`write_atomic` (temporary file, fsync, rename, fsync of the
directory), so a kill leaves either the old file or the new one. JSON written by fogcal is strict:
:func:`to_strict_json` turns NaN and ±Infinity into ``null``.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import orjson

SEGMENT_SUFFIX = ".mcap"
PART_SUFFIX = ".part"
INCOMPLETE_DIR = "incomplete"
SUPERSEDED_DIR = "superseded"
SUMMARY_FORMAT = "fogcal-summary/1"


@dataclass(frozen=True)
class CampaignDir:
    """The paths of one campaign directory; nothing else in fogcal spells them."""

    root: Path

    def __init__(self, root: str | os.PathLike[str]) -> None:
        object.__setattr__(self, "root", Path(root))

    @property
    def journal(self) -> Path:
        return self.root / "journal.sqlite"

    @property
    def procedure(self) -> Path:
        return self.root / "procedure.yaml"

    @property
    def station(self) -> Path:
        return self.root / "station.yaml"

    @property
    def log(self) -> Path:
        return self.root / "fogcal.log"

    @property
    def calibration(self) -> Path:
        return self.root / "calibration.json"

    @property
    def report(self) -> Path:
        return self.root / "report.html"

    @property
    def web_token(self) -> Path:
        return self.root / "web.token"

    @property
    def truth(self) -> Path:
        return self.root / "truth.yaml"

    @property
    def truth_at_points(self) -> Path:
        return self.root / "truth_at_points.json"

    @property
    def data(self) -> Path:
        return self.root / "data"

    @property
    def incomplete(self) -> Path:
        return self.data / INCOMPLETE_DIR

    @property
    def superseded(self) -> Path:
        return self.data / SUPERSEDED_DIR

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    @property
    def units(self) -> Path:
        return self.root / "units"

    def unit(self, serial: str) -> Path:
        """The campaign directory of unit ``serial`` of a several-unit campaign."""
        return self.units / segment_file_stem(serial)

    def segment(self, segment_id: str) -> Path:
        """Where the completed file of segment ``segment_id`` lives."""
        return segment_path(self.data, segment_id)

    def is_campaign(self) -> bool:
        """Whether a campaign was started here (its journal exists)."""
        return self.journal.exists()


def segment_file_stem(segment_id: str) -> str:
    """The file name stem of a segment: ``/`` becomes ``_``; other characters outside ``[A-Za-z0-9+=,-]``
    (``_`` included) become ``%XX``, so distinct ids never share a file."""
    out: list[str] = []
    for char in segment_id:
        if char == "/":
            out.append("_")
        elif char.isascii() and (char.isalnum() or char in "+=,-"):
            out.append(char)
        else:
            out.extend(f"%{byte:02X}" for byte in char.encode("utf-8"))
    return "".join(out)


def segment_path(data_dir: str | os.PathLike[str], segment_id: str) -> Path:
    """Where a completed segment's file lives: ``data_dir/<stem>.mcap``."""
    return Path(data_dir) / f"{segment_file_stem(segment_id)}{SEGMENT_SUFFIX}"


def is_segment_file(path: Path) -> bool:
    """A segment's file, completed (``.mcap``) or being written (``.mcap.part``)."""
    return path.name.endswith((SEGMENT_SUFFIX, SEGMENT_SUFFIX + PART_SUFFIX))


def fsync_dir(directory: Path) -> None:
    """Make renames and creations in ``directory`` durable."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` durably: temporary file, fsync, rename, fsync the directory."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def write_secret(path: Path, text: str) -> None:
    """``text`` in a new file only its owner may read or write (mode 0600 from its creation, so that it
    is never readable by others, not even for an instant); an older file is replaced."""
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    fsync_dir(path.parent)


def unique_destination(directory: Path, name: str) -> Path:
    """``directory/name``, or ``directory/<stem>.<n><suffixes>`` for the first ``n`` not yet taken."""
    candidate = directory / name
    stem, dot, suffixes = name.partition(".")
    attempt = 1
    while candidate.exists():
        candidate = directory / f"{stem}.{attempt}{dot}{suffixes}"
        attempt += 1
    return candidate


def move_aside(path: Path, subdir: str) -> Path:
    """Move ``path`` into ``path.parent/subdir/`` under a name not yet taken there; fsync both dirs."""
    target_dir = path.parent / subdir
    target_dir.mkdir(exist_ok=True)
    target = unique_destination(target_dir, path.name)
    os.replace(path, target)
    fsync_dir(target_dir)
    fsync_dir(path.parent)
    return target


def _to_json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.astype(np.float64).tolist() if value.dtype.kind == "f" else value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} as JSON")


def to_strict_json(obj: Any) -> bytes:
    """Strict JSON (NaN and ±Infinity become ``null``) whose floats read back exactly.

    numpy arrays and scalars are written as lists and numbers (float32 at its exact float64 value).
    """
    return orjson.dumps(obj, default=_to_json_default)
