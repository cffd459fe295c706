"""Child processes for the end-to-end tests: `runtime.procs.ChildProcess` with this checkout's environment
(each in its own session, output collected by threads, every wait with a deadline, stopped by process
group on teardown, never by name; started with the parent-death signal, and `runtime.procs.stop_all` at
exit, so a killed test run leaves no child behind)."""
from __future__ import annotations

import atexit
import os
import sys
import tempfile
from pathlib import Path

from daemon.instance import RUN_DIR_ENV
from runtime.procs import ChildProcess, child_env, stop_all

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
# rtd's single-instance locks (daemon.instance): one run directory per test session, so parallel suites on
# one machine never see each other's rtd, while every rtd of this session (demo children too) shares it
os.environ.setdefault(RUN_DIR_ENV, tempfile.mkdtemp(prefix="rtd-run-tests-"))
atexit.register(stop_all)          # a child some test left running is stopped when the session ends


def env() -> dict:
    """The environment of a child: this checkout first on the path, unbuffered, no rtctl default."""
    return child_env(ROOT)


class Proc(ChildProcess):
    """A child of the tests: stdout lines queued (`wait_out`), stderr lines kept (`err`, `wait_err`)."""

    def __init__(self, argv):
        super().__init__(argv, env=env(), cwd=ROOT)
