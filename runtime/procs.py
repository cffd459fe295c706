"""Child processes (the demo's rtd and rt-sitl serve, the end-to-end tests' processes).

`ChildProcess` starts a child in its own session (so its own process group), collects its stdout lines
and either collects its stderr lines or writes them to a file, bounds every wait by a deadline, and stops
the child as a group (SIGTERM, then SIGKILL to the process group): never by name.
`child_env(root)` is the environment of a child: `root` first on the path, unbuffered output, no rtctl
default URL inherited, no RT_JIT (rtd never loads numba; rt-sitl serve chooses its plant with ``--jit``).

No orphans (issue 15, item 14): a tool that starts children calls `install_stop_handlers()` once in its
main thread. Then SIGTERM / SIGINT / SIGHUP raise SystemExit in it (so its `finally` blocks stop their
children, as on its own exit), and at exit (atexit) `stop_all()` stops every child still running: SIGTERM
to its process group, SIGKILL after a grace. A parent killed outright (SIGKILL) cannot clean up: each child
is started with the Linux parent-death signal (PR_SET_PDEATHSIG = SIGTERM), so the kernel stops it when the
thread that started it ends. Start children from a thread that lives as long as they should.
"""
from __future__ import annotations

import atexit
import ctypes
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

#: stdout lines kept unread at most (further ones are dropped: a chatty child never grows us unbounded)
MAX_QUEUED_LINES = 100_000
#: collected stderr lines kept at most (the oldest are dropped first)
MAX_ERR_LINES = 200_000

RTCTL_ENV = "RTCTL_CONNECT"
JIT_ENV = "RT_JIT"            # vehicle.jit.ENV_VAR (not imported here: runtime ships with the daemon)
STOP_GRACE_S = 5.0            # stop_all: SIGTERM, then SIGKILL after this long

_PR_SET_PDEATHSIG = 1
try:                          # looked up now: after fork only this call runs (no imports, no allocation)
    _prctl = ctypes.CDLL(None, use_errno=True).prctl if sys.platform.startswith("linux") else None
except (OSError, AttributeError):
    _prctl = None

_live: set = set()            # ChildProcess objects not yet stopped
_live_lock = threading.Lock()
_handlers_installed = False


def _die_with_parent() -> None:       # preexec_fn: in the child, between fork and exec
    if _prctl is not None:
        _prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)


def stop_all(grace_s: float = STOP_GRACE_S) -> int:
    """Stop every child still running (SIGTERM to each group, one shared grace, then SIGKILL). Returns
    how many were running."""
    with _live_lock:
        kids = [c for c in _live if c.poll() is None]
        _live.clear()
    for c in kids:
        c._signal_group(signal.SIGTERM)
    end = time.monotonic() + grace_s
    for c in kids:
        try:
            c.p.wait(max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    for c in kids:
        if c.poll() is None:
            c.kill()
        c._close_err()
    return len(kids)


def _on_stop_signal(signum, frame):
    # first signal: unwind the main thread (its finally blocks stop the children); later ones are ignored
    # while that bounded cleanup runs
    for name in ("SIGTERM", "SIGINT", "SIGHUP"):
        try:
            signal.signal(getattr(signal, name), signal.SIG_IGN)
        except (AttributeError, ValueError):
            pass
    raise SystemExit(128 + signum)


def install_stop_handlers() -> None:
    """In a tool that starts children (main thread): SIGTERM/SIGINT/SIGHUP end it through SystemExit, and
    every child still running at exit is stopped (`stop_all`)."""
    global _handlers_installed
    if _handlers_installed:
        return
    for name in ("SIGTERM", "SIGINT", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None:
            signal.signal(sig, _on_stop_signal)
    atexit.register(stop_all)
    _handlers_installed = True


def child_env(root: Path | str) -> dict:
    """The environment of a child: `root` first on PYTHONPATH, PYTHONUNBUFFERED=1, no RTCTL_CONNECT, no
    RT_JIT: a parent's RT_JIT=1 never reaches rtd (which must not load numba); rt-sitl serve sets its own
    from ``--jit`` (sitl.cli)."""
    e = dict(os.environ)
    e["PYTHONPATH"] = str(root) + (os.pathsep + e["PYTHONPATH"] if e.get("PYTHONPATH") else "")
    e["PYTHONUNBUFFERED"] = "1"
    e.pop(RTCTL_ENV, None)
    e.pop(JIT_ENV, None)
    return e


class ChildProcess:
    """A child process in its own process group.

    stdout lines are queued (`wait_out`); stderr lines are collected (`err`, `wait_err`, `err_match`) or,
    with `stderr_path`, written to that file."""

    def __init__(self, argv, env: dict | None = None, cwd: Path | str | None = None,
                 stderr_path: Path | None = None):
        self.argv = list(argv)
        self._err_file = open(stderr_path, "wb") if stderr_path is not None else None
        self.p = subprocess.Popen(self.argv, stdout=subprocess.PIPE,
                                  stderr=self._err_file if self._err_file is not None else subprocess.PIPE,
                                  stdin=subprocess.DEVNULL, env=env, cwd=None if cwd is None else str(cwd),
                                  start_new_session=True,
                                  preexec_fn=_die_with_parent if _prctl is not None else None)
        with _live_lock:
            _live.add(self)
        self.out: queue.Queue = queue.Queue(maxsize=MAX_QUEUED_LINES)
        self.err: list[str] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._pump_out, daemon=True).start()
        if self._err_file is None:
            threading.Thread(target=self._pump_err, daemon=True).start()

    @property
    def pid(self) -> int:
        return self.p.pid

    @property
    def err_lines(self) -> list[str]:
        return self.err

    def poll(self) -> int | None:
        return self.p.poll()

    # ---- output -------------------------------------------------------------------------------------
    def _pump_out(self):
        for raw in self.p.stdout:
            try:
                self.out.put_nowait(raw.decode(errors="replace").rstrip("\n"))
            except queue.Full:
                pass

    def _pump_err(self):
        for raw in self.p.stderr:
            line = raw.decode(errors="replace").rstrip("\n")
            with self._cond:
                self.err.append(line)
                if len(self.err) > MAX_ERR_LINES:
                    del self.err[: len(self.err) - MAX_ERR_LINES]
                self._cond.notify_all()

    def wait_out(self, prefix: str, timeout: float) -> str | None:
        """The rest of the first stdout line starting with `prefix`, within `timeout` (None if the child
        ended or the time ran out first). Lines before it are consumed."""
        end = time.monotonic() + timeout
        while True:
            rem = end - time.monotonic()
            if rem <= 0:
                return None
            try:
                line = self.out.get(timeout=min(rem, 0.1))
            except queue.Empty:
                if self.p.poll() is not None and self.out.empty():
                    return None
                continue
            if line.startswith(prefix):
                return line[len(prefix):]

    def wait_err(self, pattern: str, timeout: float) -> str | None:
        """First collected stderr line matching `pattern` within `timeout` (None if the child ended first)."""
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

    # ---- stop ---------------------------------------------------------------------------------------
    def _signal_group(self, sig) -> None:
        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self, timeout: float = 10.0, kill: bool = True) -> int | None:
        """SIGTERM to the process group, wait up to `timeout`; then (kill=True) SIGKILL to the group.
        Returns the exit status (None if it still runs, kill=False)."""
        self._signal_group(signal.SIGTERM)
        try:
            self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            if kill:
                self.kill()
        self._close_err()
        return self.p.poll()

    def kill(self) -> None:
        """SIGKILL to the process group (if the child still runs) and reap it."""
        self._signal_group(signal.SIGKILL)
        try:
            self.p.wait(5)
        except subprocess.TimeoutExpired:
            pass
        self._close_err()

    def _close_err(self):
        if self.p.poll() is not None:
            with _live_lock:
                _live.discard(self)
        if self._err_file is not None and not self._err_file.closed and self.p.poll() is not None:
            self._err_file.close()
