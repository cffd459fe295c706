"""Mission files for `rtctl mission upload`: QGroundControl's `.plan` (JSON) and the plain waypoint file
MAVProxy writes (`QGC WPL 110`, tab separated: seq current frame command p1 p2 p3 p4 x y z autocontinue).

Items keep their frame and command as written (.plan: each SimpleItem's "frame"; WPL: the third column),
and `write_wpl` writes them back so: rtd validates them (x/y/z in metres; frame 1 MAV_FRAME_LOCAL_NED, or
20 MAV_FRAME_LOCAL_FRD = rtd's armed-pose frame, x forward, y right, z down from the pose at arm). Every line
of a WPL file is an item, line 0 included (rtd is no ArduPilot: item 0 is not a home).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from .mission import MissionItem


class MissionFileError(ValueError):
    pass


def _num(v, where: str) -> float:
    if v is None:
        return math.nan
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise MissionFileError(f"{where}: expected a number, got {v!r}")
    return float(v)


def read_plan(text: str, source: str = "plan") -> list[MissionItem]:
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise MissionFileError(f"{source}: not JSON: {e}") from None
    if not isinstance(d, dict) or d.get("fileType") != "Plan":
        raise MissionFileError(f"{source}: not a QGC plan (fileType must be \"Plan\")")
    raw = (d.get("mission") or {}).get("items")
    if not isinstance(raw, list):
        raise MissionFileError(f"{source}: mission.items missing")
    out = []
    for i, it in enumerate(raw):
        w = f"{source}: mission.items[{i}]"
        if not isinstance(it, dict) or it.get("type") != "SimpleItem":
            raise MissionFileError(f"{w}: only SimpleItem is supported (got {it.get('type') if isinstance(it, dict) else it!r})")
        params = it.get("params")
        if not isinstance(params, list) or len(params) != 7:
            raise MissionFileError(f"{w}.params: expected 7 numbers")
        p = [_num(v, f"{w}.params[{k}]") for k, v in enumerate(params)]
        for key in ("command", "frame"):
            if not isinstance(it.get(key), int):
                raise MissionFileError(f"{w}.{key}: expected an integer")
        out.append(MissionItem(len(out), it["frame"], it["command"], p[0], p[1], p[2], p[3], p[4], p[5], p[6],
                               0, int(bool(it.get("autoContinue", True)))))
    return out


def read_wpl(text: str, source: str = "waypoints") -> list[MissionItem]:
    lines = text.splitlines()
    if not lines or lines[0].strip() != "QGC WPL 110":
        raise MissionFileError(f"{source}: first line must be 'QGC WPL 110'")
    out = []
    for n, line in enumerate(lines[1:], start=2):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        f = s.split("\t") if "\t" in s else s.split()
        if len(f) != 12:
            raise MissionFileError(f"{source}:{n}: expected 12 fields, got {len(f)}")
        try:
            seq, cur, frame, cmd = (int(x) for x in f[:4])
            p = [float(x) for x in f[4:11]]
            auto = int(f[11])
        except ValueError as e:
            raise MissionFileError(f"{source}:{n}: {e}") from None
        if seq != len(out):
            raise MissionFileError(f"{source}:{n}: sequence number {seq}, expected {len(out)}")
        out.append(MissionItem(seq, frame, cmd, *p, cur, auto))
    return out


def read_mission(path: str | Path) -> list[MissionItem]:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise MissionFileError(f"{p}: {e.strerror or e}") from None
    if text.lstrip().startswith("{"):
        return read_plan(text, str(p))
    return read_wpl(text, str(p))


def write_wpl(items: list[MissionItem]) -> str:
    """The MAVProxy waypoint format of `items` (what `wp save` writes)."""
    rows = ["QGC WPL 110"]
    for it in items:
        rows.append("\t".join([str(it.seq), str(it.current), str(it.frame), str(it.command)]
                              + [f"{v:.6f}" for v in (it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z)]
                              + [str(it.autocontinue)]))
    return "\n".join(rows) + "\n"
