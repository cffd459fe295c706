"""Child processes for the end-to-end tests: each in its own session, output collected by threads,
every wait with a deadline, killed by process group on teardown (never by name)."""
from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable


def env() -> dict:
    """The environment of a child: this checkout first on the path, unbuffered, no rtctl default."""
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + (os.pathsep + e["PYTHONPATH"] if e.get("PYTHONPATH") else "")
    e["PYTHONUNBUFFERED"] = "1"
    e.pop("RTCTL_CONNECT", None)
    return e


class Proc:
    """A child process; stdout lines queued (`wait_out`), stderr lines kept (`err`, `wait_err`)."""

    def __init__(self, argv):
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                                  env=env(), start_new_session=True, cwd=str(ROOT))
        self.out: queue.Queue = queue.Queue()
        self.err: list[str] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._pump, args=(self.p.stdout, True), daemon=True).start()
        threading.Thread(target=self._pump, args=(self.p.stderr, False), daemon=True).start()

    @property
    def err_lines(self) -> list[str]:
        return self.err

    def _pump(self, f, is_out):
        for raw in f:
            line = raw.decode(errors="replace").rstrip("\n")
            if is_out:
                self.out.put(line)
            else:
                with self._cond:
                    self.err.append(line)
                    self._cond.notify_all()

    def wait_err(self, pattern: str, timeout: float) -> str | None:
        """First stderr line matching `pattern` within `timeout` (None if the process ended first)."""
        rx = re.compile(pattern)
        end = time.monotonic() + timeout
        seen = 0
        with self._cond:
            while True:
                for line in self.err[seen:]:
                    if rx.search(line):
                        return line
                seen = len(self.err)
                rem = end - time.monotonic()
                if rem <= 0 or (self.p.poll() is not None and seen == len(self.err)):
                    return None
                self._cond.wait(min(rem, 0.1))

    def err_match(self, pattern: str) -> str | None:
        rx = re.compile(pattern)
        with self._cond:
            return next((ln for ln in self.err if rx.search(ln)), None)

    def wait_out(self, prefix: str, timeout: float) -> str | None:
        """The rest of the first stdout line starting with `prefix`, within `timeout`."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.out.get(timeout=0.1)
            except queue.Empty:
                if self.p.poll() is not None and self.out.empty():
                    return None
                continue
            if line.startswith(prefix):
                return line[len(prefix):]
        return None

    def terminate(self, timeout: float = 10.0) -> int | None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
        return self.p.poll()

    def kill(self):
        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            try:
                self.p.wait(5)
            except subprocess.TimeoutExpired:
                pass
