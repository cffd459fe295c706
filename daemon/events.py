"""Structured event log: one line per event on stderr (journald under systemd), key=value or JSON.

    event(log, "failsafe", reason="odometry stale", age_s=0.21)
    -> ts=2024-05-01T12:00:00.123Z level=warning logger=rtd event=failsafe reason="odometry stale" age_s=0.21
"""
from __future__ import annotations

import json
import logging
import math
import sys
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


def configure(fmt: str = "kv", level: str = "info", stream=None) -> None:
    """Root logging for the daemon process: one handler, our formatter."""
    h = logging.StreamHandler(stream or sys.stderr)
    h.setFormatter(JsonFormatter() if fmt == "json" else KeyValueFormatter())
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(h)
    root.setLevel(_LEVELS.get(level, logging.INFO))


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
