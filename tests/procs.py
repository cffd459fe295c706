"""Child processes for the end-to-end tests: `runtime.procs.ChildProcess` with this checkout's environment
(each in its own session, output collected by threads, every wait with a deadline, stopped by process
group on teardown, never by name)."""
from __future__ import annotations

import sys
from pathlib import Path

from runtime.procs import ChildProcess, child_env

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable


def env() -> dict:
    """The environment of a child: this checkout first on the path, unbuffered, no rtctl default."""
    return child_env(ROOT)


class Proc(ChildProcess):
    """A child of the tests: stdout lines queued (`wait_out`), stderr lines kept (`err`, `wait_err`)."""

    def __init__(self, argv):
        super().__init__(argv, env=env(), cwd=ROOT)
