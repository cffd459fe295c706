"""rtd's funnel telemetry from a MAVLink telemetry log (.tlog: rtd's own `log.tlog`, MAVProxy's, QGC's).

A .tlog is a sequence of (8-byte big-endian microsecond timestamp, raw MAVLink frame). The frames are
parsed with pymavlink; rtd's DEBUG_FLOAT_ARRAY ``RT_FUNNEL`` messages (`wire.telemetry.decode_funnel`) are
turned into columns with the names of the per-tick log (`tracking.record`) where they exist, so the funnel
figures of `analysis.plot` draw from them. Rows are the telemetry periods in which the law ran (mode 1),
with a new reference time; the telemetry rate (``telemetry.rate_hz``, 10 Hz by default) is the resolution.
"""
from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np

from wire.mavlink import new_mav
from wire.telemetry import DERIVED, FIELDS, decode_funnel

#: the columns of `read_funnel`: the array's fields, then the derived values (margins)
KEYS = tuple(f.key for f in FIELDS) + tuple(DERIVED)

ACTIVE = 1                      # telemetry `mode` while the law runs


def read_frames(path: str | Path):
    """(timestamp_us, message) of every valid frame of a .tlog (corrupt bytes are skipped)."""
    data = Path(path).read_bytes()
    mav = new_mav(255, 0)
    i, n = 0, len(data)
    while i + 8 < n:
        usec = struct.unpack_from(">Q", data, i)[0]
        i += 8
        start = data[i]
        if start == 0xFD and i + 10 <= n:           # MAVLink 2: len, incompat flags (signature 13 bytes)
            size = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        elif start == 0xFE and i + 6 <= n:
            size = 8 + data[i + 1]
        else:
            i += 1 - 8                                # not a frame start: resynchronise byte by byte
            continue
        frame = data[i:i + size]
        i += size
        mav.buf, mav.buf_index = bytearray(), 0          # one frame per record: no half frame carried over
        mav.expected_length = 8
        try:
            msgs = mav.parse_buffer(frame) or []
        except Exception:
            msgs = []
        for m in msgs:
            if m.get_type() != "BAD_DATA":
                yield usec, m


def read_funnel(path: str | Path) -> dict[str, np.ndarray]:
    """rtd's telemetry of a .tlog as columns: every key of `KEYS` (the array's fields and the derived margins) plus ``tlog_time`` (s since
    the epoch) and, for the plots, ``boundary_breach`` / ``yaw_breach`` (from the margins). Only the
    periods with the law running and a reference time newer than the previous row's are kept; when the
    reference time restarts (a new arm) the longest stretch is returned."""
    rows, stamps = [], []
    for usec, m in read_frames(path):
        f = decode_funnel(m)
        if f is None or f["mode"] != ACTIVE or not math.isfinite(f["t"]):
            continue
        rows.append([f[k] for k in KEYS])
        stamps.append(usec * 1e-6)
    if not rows:
        return {k: np.zeros(0) for k in KEYS} | {"tlog_time": np.zeros(0)}
    a = np.asarray(rows, dtype=float)
    ts = np.asarray(stamps)
    t = a[:, 0]
    # stretches of strictly increasing reference time; repeats (no new tick since the last period) dropped
    keep = np.concatenate(([True], np.diff(t) != 0))
    a, ts, t = a[keep], ts[keep], t[keep]
    cuts = np.flatnonzero(np.diff(t) < 0) + 1
    bounds = np.concatenate(([0], cuts, [len(t)]))
    k = int(np.argmax(np.diff(bounds)))
    sl = slice(bounds[k], bounds[k + 1])
    out = {k: a[sl, i] for i, k in enumerate(KEYS)}
    out["tlog_time"] = ts[sl]
    out["boundary_breach"] = ((out["margin_outer"] <= 0) | (out["margin_inner"] <= 0)).astype(float)
    out["yaw_breach"] = (out["yaw_margin"] <= 0).astype(float)
    return out
