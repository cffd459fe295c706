"""Structured event log: one line per event on stderr (journald under systemd), key=value or JSON.

`configure` puts the stream behind a bounded queue (`DroppingQueueHandler` -> `logging.handlers.
QueueListener`, a thread): the control loop only enqueues (no formatting I/O, never blocks). When the
queue is full (stderr blocked or too slow) the record is dropped and counted (`dropped()`).

    event(log, "failsafe", reason="odometry stale", age_s=0.21)
    -> ts=2024-05-01T12:00:00.123Z level=warning logger=rtd event=failsafe reason="odometry stale" age_s=0.21
"""
from __future__ import annotations

import json
import logging
import logging.handlers
import math
import queue
import sys
import threading
import time

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


def event(logger: logging.Logger, what: str, level: int = logging.INFO, /, **kv) -> None:
    """Log event `what` with key=value fields (positional-only so any field name is allowed)."""
    if logger.isEnabledFor(level):
        logger.log(level, what, extra={"kv": kv})


def _fmt_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.6g}"
    s = str(v)
    if s == "" or any(c in s for c in ' ="\n\t'):
        return json.dumps(s)
    return s


def _ts(record) -> str:
    t = time.gmtime(record.created)
    return time.strftime("%Y-%m-%dT%H:%M:%S", t) + f".{int(record.msecs):03d}Z"


class KeyValueFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        parts = [f"ts={_ts(record)}", f"level={record.levelname.lower()}", f"logger={record.name}",
                 f"event={_fmt_value(record.getMessage())}"]
        for k, v in getattr(record, "kv", {}).items():
            parts.append(f"{k}={_fmt_value(v)}")
        if record.exc_info:
            parts.append("exc=" + json.dumps(self.formatException(record.exc_info)))
        return " ".join(parts)


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        d = {"ts": _ts(record), "level": record.levelname.lower(), "logger": record.name,
             "event": record.getMessage()}
        for k, v in getattr(record, "kv", {}).items():
            if isinstance(v, float) and not math.isfinite(v):
                v = str(v)
            d[k] = v
        if record.exc_info:
            d["exc"] = self.formatException(record.exc_info)
        return json.dumps(d, default=str)


QUEUE_SIZE = 1000          # pending event lines; beyond that they are dropped (and counted)


class DroppingQueueHandler(logging.handlers.QueueHandler):
    """QueueHandler that never blocks and never writes to stderr itself: a full queue drops the record
    and counts it. Records are passed on unformatted (our formatters run in the listener thread)."""

    def __init__(self, q):
        super().__init__(q)
        self.dropped = 0
        self._lock_drop = threading.Lock()

    def prepare(self, record):
        record.msg = record.getMessage()
        record.args = None
        if record.exc_info:
            record.kv = dict(getattr(record, "kv", {}), exc=logging.Formatter().formatException(record.exc_info))
            record.exc_info = None
            record.exc_text = None
        return record

    def enqueue(self, record):
        try:
            self.queue.put_nowait(record)
        except queue.Full:
            with self._lock_drop:
                self.dropped += 1

    def handleError(self, record):      # noqa: N802  (never print a traceback to a blocked stderr)
        with self._lock_drop:
            self.dropped += 1


class _Stream(logging.StreamHandler):
    def handleError(self, record):      # noqa: N802  (a broken stderr: nothing useful to do)
        pass


_listener: logging.handlers.QueueListener | None = None
_qhandler: DroppingQueueHandler | None = None


def configure(fmt: str = "kv", level: str = "info", stream=None, queue_size: int = QUEUE_SIZE) -> None:
    """Root logging for the daemon process: a bounded queue in front of one stream handler (a thread)."""
    global _listener, _qhandler
    shutdown()
    h = _Stream(stream or sys.stderr)
    h.setFormatter(JsonFormatter() if fmt == "json" else KeyValueFormatter())
    q: queue.Queue = queue.Queue(maxsize=queue_size)
    _qhandler = DroppingQueueHandler(q)
    _listener = logging.handlers.QueueListener(q, h, respect_handler_level=False)
    _listener.start()
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(_qhandler)
    root.setLevel(_LEVELS.get(level, logging.INFO))


def dropped() -> int:
    """Event lines dropped because the queue was full (stderr blocked or slow)."""
    return _qhandler.dropped if _qhandler is not None else 0


def shutdown(timeout: float = 2.0) -> None:
    """Flush pending lines (waiting at most `timeout` s: a blocked stderr cannot hold the exit)."""
    global _listener
    lst, _listener = _listener, None
    root = logging.getLogger()
    if _qhandler is not None and _qhandler in root.handlers:
        root.removeHandler(_qhandler)
    if lst is None or lst._thread is None:
        return
    try:
        lst.queue.put(lst._sentinel, timeout=timeout)
    except queue.Full:
        return
    lst._thread.join(timeout)
    if not lst._thread.is_alive():
        lst._thread = None


def parse_kv_line(line: str) -> dict:
    """Inverse of KeyValueFormatter for tests and tools: {'event': ..., key: str value}."""
    import shlex
    out = {}
    try:
        tokens = shlex.split(line)
    except ValueError:
        return out
    for tok in tokens:
        k, sep, v = tok.partition("=")
        if sep:
            out[k] = v
    return out
