"""A ``fogcal`` command with a web console as a child process: its URL read from stderr, and stopped by
its PID however the test ends."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

URL_LINE = re.compile(r"web console at (http://\S+)")
START_TIMEOUT_S = 60.0


class ConsoleProcess:
    def __init__(self, args: list[str], cwd: Path) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-m", "orchestrator.cli", *args],
            cwd=cwd,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.stderr_lines: list[str] = []
        self._url: str | None = None
        self._found = threading.Event()
        # stderr is read to its end, so the child never blocks on a full pipe.
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.process.stderr is not None
        for line in self.process.stderr:
            self.stderr_lines.append(line)
            match = URL_LINE.search(line)
            if match and self._url is None:
                self._url = match.group(1)
                self._found.set()
        self._found.set()

    @property
    def url(self) -> str:
        self._found.wait(START_TIMEOUT_S)
        assert self._url is not None, "".join(self.stderr_lines)
        return self._url

    def wait(self, timeout_s: float) -> int:
        code = self.process.wait(timeout_s)
        self._reader.join(5.0)
        return code

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait(30)
        self._reader.join(5.0)


@contextmanager
def console_process(args: list[str], cwd: Path) -> Iterator[ConsoleProcess]:
    child = ConsoleProcess(args, cwd)
    try:
        yield child
    finally:
        child.stop()
