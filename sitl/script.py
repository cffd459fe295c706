"""Operator scripts for `rt-sitl demo --script FILE`: what a ground station does during the run, at
given reference times (lockstep: simulated time; realtime: time since the arm).

    # FILE (TOML); paths are relative to FILE
    [[events]]
    t = 60.0
    kind = "upload"          # a QGC .plan or WPL 110 mission file, MAVLink mission protocol
    file = "survey-a.waypoints"
    [[events]]
    t = 200.0
    kind = "goto"            # SET_POSITION_TARGET_LOCAL_NED; yaw optional (rad)
    x = 4.0
    y = 2.0
    z = 3.0
    yaw = 1.0
    [[events]]
    t = 300.0
    kind = "hold"            # COMMAND_LONG MAV_CMD_NAV_LOITER_UNLIM

`ScriptRunner` is a ground-station client on rtd's GCS link (a thread, bounded by `max_s`): it follows the
reference time in rtd's RT_FUNNEL telemetry and fires each event once that time has passed; what rtd
answered goes to `results` (and the demo's script.json).
"""
from __future__ import annotations

import math
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from vehicle.params import ConfigError
from wire.mavlink import M, Link, heartbeat, wait_readable
from wire.mission import MissionClient, MissionItem, position_target
from wire.mission_file import MissionFileError, read_mission
from wire.telemetry import decode_funnel

KINDS = ("upload", "goto", "hold")


@dataclass(frozen=True)
class ScriptEvent:
    t: float
    kind: str
    items: tuple = ()                 # upload
    source: str = ""
    target: tuple = ()                # goto: (x, y, z)
    yaw: float | None = None


def load_script(path: str | Path) -> list[ScriptEvent]:
    p = Path(path)
    try:
        d = tomllib.loads(p.read_text())
    except OSError as e:
        raise ConfigError(f"script {p}: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"script {p}: not valid TOML: {e}") from None
    evs = d.get("events")
    if not isinstance(evs, list) or not evs:
        raise ConfigError(f"script {p}: events: expected one or more [[events]] tables")
    out = []
    for i, e in enumerate(evs):
        w = f"events[{i}]"
        if not isinstance(e, dict):
            raise ConfigError(f"{w}: expected a table")
        kind, t = e.get("kind"), e.get("t")
        if kind not in KINDS:
            raise ConfigError(f"{w}.kind: expected one of {', '.join(KINDS)}, got {kind!r}")
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not (math.isfinite(t) and t >= 0):
            raise ConfigError(f"{w}.t: expected a time >= 0 in seconds")
        allowed = {"upload": {"t", "kind", "file"}, "goto": {"t", "kind", "x", "y", "z", "yaw"},
                   "hold": {"t", "kind"}}[kind]
        for k in e:
            if k not in allowed:
                raise ConfigError(f"{w}.{k}: unknown key for kind {kind!r}")
        if kind == "upload":
            f = e.get("file")
            if not isinstance(f, str):
                raise ConfigError(f"{w}.file: expected a mission file path")
            try:
                items = read_mission(p.parent / f)
            except MissionFileError as err:
                raise ConfigError(f"{w}.file: {err}") from None
            out.append(ScriptEvent(float(t), kind, tuple(items), f))
        elif kind == "goto":
            xyz = []
            for k in ("x", "y", "z"):
                v = e.get(k)
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ConfigError(f"{w}.{k}: expected a finite number (m, NED)")
                xyz.append(float(v))
            yaw = e.get("yaw")
            if yaw is not None and (isinstance(yaw, bool) or not isinstance(yaw, (int, float)) or not math.isfinite(yaw)):
                raise ConfigError(f"{w}.yaw: expected a finite number (rad)")
            out.append(ScriptEvent(float(t), kind, target=tuple(xyz), yaw=None if yaw is None else float(yaw)))
        else:
            out.append(ScriptEvent(float(t), kind))
    return sorted(out, key=lambda ev: ev.t)


@dataclass
class ScriptResult:
    kind: str
    t_planned: float
    t_fired: float                     # reference time seen when it was sent
    answer: str
    ok: bool
    log: list = field(default_factory=list)


class ScriptRunner:
    def __init__(self, gcs_url: str, events: list[ScriptEvent], max_s: float, target_system: int = 1,
                 target_component: int = 191):
        self.events = list(events)
        self.results: list[ScriptResult] = []
        self.url = gcs_url
        self.ts, self.tc = target_system, target_component
        self.t_ref = -math.inf
        self.max_s = float(max_s)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.error = ""

    def start(self):
        self._thread.start()

    def stop(self, timeout: float = 10.0):
        self._stop.set()
        self._thread.join(timeout)

    # received messages pass through here (telemetry keeps the reference time current)
    def _recv(self, timeout: float) -> list:
        self._hello()
        out = []
        if wait_readable([self.link], timeout):
            for m in self.link.read():
                f = decode_funnel(m)
                if f is not None and math.isfinite(f["t"]):
                    self.t_ref = f["t"]
                out.append(m)
        return out

    def _hello(self):
        now = time.monotonic()
        if now >= self._next_hello:
            self.link.send(heartbeat(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE))
            self._next_hello = now + 0.5

    def _wait(self, pred, timeout: float):
        end = time.monotonic() + timeout
        while time.monotonic() < end and not self._stop.is_set():
            for m in self._recv(0.05):
                if m.get_srcSystem() == self.ts and m.get_srcComponent() == self.tc and pred(m):
                    return m
        return None

    def _run(self):
        try:
            self.link = Link(self.url, "script", 255, 190)
        except Exception as e:               # noqa: BLE001 - reported in the summary
            self.error = f"{type(e).__name__}: {e}"
            return
        self._next_hello = 0.0
        end = time.monotonic() + self.max_s
        try:
            for ev in self.events:
                while self.t_ref < ev.t and time.monotonic() < end and not self._stop.is_set():
                    self._recv(0.05)
                if self.t_ref < ev.t:
                    break
                self.results.append(self._fire(ev))
        except Exception as e:               # noqa: BLE001
            self.error = f"{type(e).__name__}: {e}"
        finally:
            self.link.close()

    def _fire(self, ev: ScriptEvent) -> ScriptResult:
        t = self.t_ref
        if ev.kind == "upload":
            cl = MissionClient(self.link, self.ts, self.tc, recv=self._recv)
            o = cl.upload([MissionItem(**{**it.__dict__}) for it in ev.items], timeout=10.0)
            return ScriptResult("upload " + ev.source, ev.t, t, o.result_name, o.result == M.MAV_MISSION_ACCEPTED,
                                o.log)
        if ev.kind == "goto":
            x, y, z = ev.target
            self.link.send(position_target(x, y, z, ev.yaw, self.ts, self.tc))
            echo = self._wait(lambda m: m.get_type() == "POSITION_TARGET_LOCAL_NED" and abs(m.x - x) < 1e-3
                              and abs(m.y - y) < 1e-3, 5.0)
            return ScriptResult(f"goto {x:g} {y:g} {z:g}" + ("" if ev.yaw is None else f" yaw {ev.yaw:g}"), ev.t, t,
                                "POSITION_TARGET_LOCAL_NED echo" if echo else "no echo", echo is not None)
        self.link.send(M.MAVLink_command_long_message(self.ts, self.tc, M.MAV_CMD_NAV_LOITER_UNLIM, 0,
                                                      0, 0, 0, 0, 0, 0, 0))
        ack = self._wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_NAV_LOITER_UNLIM, 5.0)
        return ScriptResult("hold", ev.t, t, "no ACK" if ack is None else f"COMMAND_ACK {ack.result}",
                            ack is not None and ack.result == M.MAV_RESULT_ACCEPTED)
