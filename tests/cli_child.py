"""A ``pitdispatch`` child process for tests, with its stdout lines to wait on.

Importable from any test module (tests/ is on ``sys.path`` through its
conftest); ``tests/conftest.py`` wraps it in the ``cli_process`` fixture.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import threading
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = ["PITDISPATCH", "CliProcess"]
PITDISPATCH = Path(__file__).resolve().parents[1] / ".venv" / "bin" / "pitdispatch"


class CliProcess:
    """One ``pitdispatch ARGS`` child; a thread reads its stdout lines into a queue.

    Its environment has no ``PITDISPATCH_*`` variables but ``PITDISPATCH_DATA_DIR``:
    ``data_dir``, by default a directory of its own beside ``stderr_path`` (so a
    ``serve`` child starts with an empty task store; pass the same one to restart
    on it). stdin is closed and stderr goes to ``stderr_path``.
    """

    def __init__(self, args: Sequence[str], stderr_path: Path,
                 data_dir: Path | None = None) -> None:
        self.args = [str(PITDISPATCH), *args]
        self.stderr_path = stderr_path
        self.lines: list[str] = []
        self._lines: queue.Queue[str | None] = queue.Queue()
        env = {k: v for k, v in os.environ.items() if not k.upper().startswith("PITDISPATCH_")}
        self.data_dir = data_dir or stderr_path.with_name(stderr_path.name + ".data")
        env["PITDISPATCH_DATA_DIR"] = str(self.data_dir)
        self._stderr = stderr_path.open("wb")
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=self._stderr,
                                     stdin=subprocess.DEVNULL, env=env, text=True)
        self._reader = threading.Thread(target=self._read, name="cli-stdout", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._lines.put(line.rstrip("\n"))
        self._lines.put(None)

    def stderr(self) -> str:
        self._stderr.flush()
        return self.stderr_path.read_text(errors="replace")[-4000:]

    def wait_line(self, contains: str, timeout: float) -> str | None:
        """The next stdout line containing ``contains``; None at end of output or timeout.

        Every line read is kept in :attr:`lines`.
        """
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self._lines.get(timeout=left)
            except queue.Empty:
                return None
            if line is None:
                self._lines.put(None)  # later waits see the end too
                return None
            self.lines.append(line)
            if contains in line:
                return line
        return None

    def stop(self, timeout: float = 20.0, sig: int = signal.SIGTERM) -> int | None:
        """Send ``sig`` and wait; SIGKILL if it does not exit in ``timeout`` (None then).

        What it printed meanwhile stays queued for :meth:`wait_line`.
        """
        try:
            if self.proc.poll() is None:
                self.proc.send_signal(sig)
            try:
                return self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout)
                return None
        finally:
            self._reader.join(timeout=5.0)
            self._stderr.close()
