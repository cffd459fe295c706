"""Structured event log: one line per event on stderr (journald under systemd), key=value or JSON.

`configure` puts the stream behind a bounded queue (`DroppingQueueHandler` -> `logging.handlers.
QueueListener`, a thread): the control loop only enqueues (no formatting I/O, never blocks). When the
queue is full (stderr blocked or too slow) the record is dropped and counted (`dropped()`).

Exit is bounded whatever stderr does: the writer thread is a daemon thread that writes with `os.write` on
its own duplicate of the stream's descriptor and holds no lock while it writes (`FdWriter` has no handler
lock: nothing else ever calls it), so neither interpreter shutdown (`logging.shutdown` takes every
handler's lock) nor sys.stderr's buffer lock can wait on a write blocked on a full pipe. `shutdown(timeout)`
flushes within `timeout` and says whether it did; a caller that gets False leaves with `os._exit`.
`line(text)` sends a plain line (no key=value; with the JSON format an event "message") the same way, for
messages after `configure`.

    event(log, "failsafe", reason="odometry stale", age_s=0.21)
    -> ts=2024-05-01T12:00:00.123Z level=warning logger=rtd event=failsafe reason="odometry stale" age_s=0.21
"""
from __future__ import annotations

import json
import logging
import logging.handlers
import math
import os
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


class FdWriter(logging.Handler):
    """The listener thread's handler: one formatted line per record, written with `os.write` on a private
    duplicate of `stream`'s descriptor (a stream without one, e.g. io.StringIO in tests: `stream.write`).

    No handler lock (`lock` is None): only the listener thread calls it, and a lock held across a write
    blocked on a full pipe is what interpreter shutdown would wait on forever."""

    def __init__(self, stream):
        super().__init__()
        self.stream = stream
        try:
            self.fd: int | None = os.dup(stream.fileno())
        except (AttributeError, OSError, ValueError):
            self.fd = None

    def createLock(self):               # noqa: N802  (logging's name)
        self.lock = None

    def emit(self, record):
        try:
            if getattr(record, "raw_line", False):   # `line()`: as it is, or as a JSON event in JSON mode
                text = record.msg
                if isinstance(self.formatter, JsonFormatter):
                    text = json.dumps({"ts": _ts(record), "level": "error", "logger": record.name,
                                       "event": "message", "text": text})
            else:
                text = self.format(record)
            data = (text + "\n").encode("utf-8", "backslashreplace")
            if self.fd is None:
                self.stream.write(data.decode("utf-8"))
                self.stream.flush()
                return
            while data:
                n = os.write(self.fd, data)
                data = data[n:]
        except Exception:               # a broken stderr: nothing useful to do
            pass

    def flush(self):
        pass

    def close(self):
        fd, self.fd = self.fd, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass
        super().close()


_listener: logging.handlers.QueueListener | None = None
_qhandler: DroppingQueueHandler | None = None


def configure(fmt: str = "kv", level: str = "info", stream=None, queue_size: int = QUEUE_SIZE) -> None:
    """Root logging for the daemon process: a bounded queue in front of one stream handler (a thread)."""
    global _listener, _qhandler
    shutdown()
    h = FdWriter(stream or sys.stderr)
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


def line(text: str) -> None:
    """One plain line on the event stream (after `configure`; before it: straight to stderr). Never blocks."""
    if _qhandler is None or _listener is None:
        sys.stderr.write(text + "\n")
        return
    rec = logging.LogRecord("rtd", logging.ERROR, "", 0, text, None, None)
    rec.raw_line = True
    _qhandler.enqueue(rec)


def shutdown(timeout: float = 2.0) -> bool:
    """Flush pending lines, waiting at most `timeout` s in all: a blocked stderr cannot hold the exit.
    True when everything was written (or nothing was configured); False when the writer is still stuck
    (the caller should then leave with `os._exit`: see the module docstring)."""
    global _listener
    lst, _listener = _listener, None
    root = logging.getLogger()
    if _qhandler is not None and _qhandler in root.handlers:
        root.removeHandler(_qhandler)
    if lst is None or lst._thread is None:
        return True
    end = time.monotonic() + timeout
    try:
        lst.queue.put(lst._sentinel, timeout=timeout)
    except queue.Full:
        return False
    lst._thread.join(max(0.0, end - time.monotonic()))
    if lst._thread.is_alive():
        return False
    lst._thread = None
    for h in lst.handlers:
        h.close()
    return True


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
