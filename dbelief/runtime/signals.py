"""Stopping a run cleanly on SIGINT / SIGTERM."""

from __future__ import annotations

import signal
import threading
from pathlib import Path

__all__ = ["Interrupted", "StopOnSignal"]


class Interrupted(Exception):
    """Training stopped on a signal after writing a checkpoint; ``command`` resumes it. An
    entry point exits with ``128 + signum``, the shell's convention for "ended by this
    signal"."""

    def __init__(self, signum: int, run_dir: Path, command: str):
        super().__init__(f"interrupted by {signal.Signals(signum).name}; resume with: {command}")
        self.signum, self.run_dir, self.command = signum, run_dir, command


class StopOnSignal:
    """While active, SIGINT and SIGTERM only set :attr:`signum`; the loop reads it after each
    step. The handlers are the previous ones again as soon as one signal arrives, so a second
    Ctrl-C acts at once (the checkpoint on disk is whole, since it is written atomically)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum: int | None = None
        self._old: dict = {}

    def _handle(self, signum, frame):
        self.signum = signum
        self._restore()

    def _restore(self):
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}

    def __enter__(self) -> StopOnSignal:
        # Python only lets the main thread install handlers; elsewhere signals act as usual.
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc):
        self._restore()
