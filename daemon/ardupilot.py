"""rtd's session with an ArduPilot autopilot (ArduSub) on the vehicle link: who it is, whether it is armed,
its parameters, the streams rtd needs from it. The pure judgements live in `wire.ardupilot`.

`AutopilotSession` (in the loop, non-blocking):
  * `on_message(m, now)`: HEARTBEAT of the autopilot (MAV_AUTOPILOT_ARDUPILOTMEGA, a vehicle type; the first
    one heard is the target: system id and component), PARAM_VALUE, COMMAND_ACK of its stream requests,
    and the arrival times of ATTITUDE_QUATERNION / LOCAL_POSITION_NED;
  * `service(now)`: asks for the streams with MAV_CMD_SET_MESSAGE_INTERVAL (again whenever one has been
    silent for odometry.restream_after_s, at most once a second each) and reads the parameters the RC
    override needs with PARAM_REQUEST_READ (missing ones every second, all again every PARAM_REFRESH_S);
  * `armed(now)`: the autopilot's HEARTBEAT says MAV_MODE_FLAG_SAFETY_ARMED and is fresh;
  * `arm_refusal()`: why an arm must be refused (passthrough not set up, wrong GCS sysid, not heard).

`setup_autopilot` / `restore_autopilot` (rtd --setup-autopilot / --restore-autopilot, blocking, bounded):
set SERVOn_FUNCTION of each thruster output to its RCIN passthrough and MAV_GCS_SYSID to
rc_override.system_id with PARAM_SET, recording the old values in rc_override.backup_file first; restore
them from that file.
"""
from __future__ import annotations

import json
import logging
import math
import os
import time
from pathlib import Path

from runtime.events import event
from wire import ardupilot as ap
from wire.mavlink import M, wait_readable

log = logging.getLogger("rtd")
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MSG_ATTITUDE_QUATERNION = 31
MSG_LOCAL_POSITION_NED = 32
STREAMS = (MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED)
PARAM_RETRY_S = 1.0
PARAM_REFRESH_S = 10.0
STREAM_RETRY_S = 1.0
NOT_VEHICLES = {6, 18, 26, 27}   # MAV_TYPE_GCS, ONBOARD_CONTROLLER, GIMBAL, ADSB: never the autopilot


def _param_id(m) -> str:
    pid = m.param_id
    if isinstance(pid, (bytes, bytearray)):
        pid = pid.decode("ascii", "replace")
    return pid.rstrip("\x00")


class AutopilotSession:
    def __init__(self, link, stream_rate_hz: float = 100.0, restream_after_s: float = 0.5,
                 want_streams: bool = True, channels=(), servo_outputs=(), system_id: int = 255,
                 verify_params: bool = True, heartbeat_timeout_s: float = 3.0, target_system: int = 0):
        self.link = link
        self.interval_us = int(round(1e6 / stream_rate_hz)) if stream_rate_hz > 0 else 10000
        self.restream_after_s = float(restream_after_s)
        self.want_streams = bool(want_streams)
        self.channels = tuple(channels)
        self.servo_outputs = tuple(servo_outputs)
        self.system_id = int(system_id)
        self.verify_params = bool(verify_params) and bool(self.channels)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.want_system = int(target_system)          # 0: the first ArduPilot heard
        self.target: tuple[int, int] | None = None
        self.base_mode = 0
        self.custom_mode = 0
        self.heartbeat_rx = -math.inf
        self.heartbeats = 0
        self.params: dict[str, float] = {}
        self.param_tries: dict[str, int] = {}
        self._param_next: dict[str, float] = {}
        self._last_refresh = -math.inf
        self.stream_rx = {mid: -math.inf for mid in STREAMS}
        self._stream_next = {mid: -math.inf for mid in STREAMS}
        self.stream_requests = 0
        self.stream_denied: dict[int, int] = {}
        self.param_requests = 0

    @classmethod
    def from_config(cls, cfg, link) -> "AutopilotSession":
        rc = cfg.rc_override
        use_rc = "rc_override" in cfg.outputs
        n = cfg.vehicle.thrusters.count
        return cls(link, cfg.stream_rate_hz, cfg.odometry.restream_after_s,
                   want_streams=cfg.odometry.source == "ardupilot",
                   channels=rc.channels if use_rc else (), servo_outputs=rc.outputs_for(n) if use_rc else (),
                   system_id=rc.system_id, verify_params=rc.verify_params and use_rc,
                   heartbeat_timeout_s=rc.heartbeat_timeout_s, target_system=cfg.links.odometry_system)

    # ---- what to read -------------------------------------------------------------------------------
    @property
    def wanted_params(self) -> list[str]:
        if not self.verify_params:
            return []
        names = [ap.servo_param(o) for o in self.servo_outputs]
        names.append(ap.GCS_SYSID_PARAMS[0])
        if self.param_tries.get(ap.GCS_SYSID_PARAMS[0], 0) >= 3 and ap.GCS_SYSID_PARAMS[0] not in self.params:
            names.append(ap.GCS_SYSID_PARAMS[1])        # older firmware
        return names

    # ---- input --------------------------------------------------------------------------------------
    def on_message(self, m, now: float) -> None:
        mid = m.get_msgId()
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            if m.autopilot != MAV_AUTOPILOT_ARDUPILOTMEGA or m.type in NOT_VEHICLES:
                return
            src = (m.get_srcSystem(), m.get_srcComponent())
            if self.want_system and src[0] != self.want_system:
                return
            if self.target is None:
                self.target = src
                event(log, "autopilot_found", system=src[0], component=src[1], type=int(m.type))
            elif src != self.target:
                return
            self.base_mode, self.custom_mode = int(m.base_mode), int(m.custom_mode)
            self.heartbeat_rx = now
            self.heartbeats += 1
            return
        if self.target is None or m.get_srcSystem() != self.target[0]:
            return
        if mid in self.stream_rx:
            self.stream_rx[mid] = now
        elif mid == M.MAVLINK_MSG_ID_PARAM_VALUE:
            name = _param_id(m)
            self.params[name] = float(m.param_value)
            self._param_next[name] = now + PARAM_REFRESH_S
        elif mid == M.MAVLINK_MSG_ID_COMMAND_ACK and m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            if m.result != M.MAV_RESULT_ACCEPTED:
                self.stream_denied[int(m.result)] = self.stream_denied.get(int(m.result), 0) + 1

    def heard(self, now: float) -> bool:
        return now - self.heartbeat_rx <= self.heartbeat_timeout_s

    def armed(self, now: float) -> bool:
        return self.heard(now) and bool(self.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    # ---- output -------------------------------------------------------------------------------------
    def service(self, now: float) -> None:
        if self.target is None:
            return
        ts, tc = self.target
        if self.want_streams:
            for mid in STREAMS:
                if now - self.stream_rx[mid] > self.restream_after_s and now >= self._stream_next[mid]:
                    self._stream_next[mid] = now + STREAM_RETRY_S
                    self.stream_requests += 1
                    self.link.send(M.MAVLink_command_long_message(
                        ts, tc, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(mid), float(self.interval_us),
                        0, 0, 0, 0, 0))
        if self.verify_params:
            for name in self.wanted_params:
                if now < self._param_next.get(name, -math.inf):
                    continue
                self._param_next[name] = now + PARAM_RETRY_S      # an answer moves it to now + refresh
                self.param_tries[name] = self.param_tries.get(name, 0) + 1
                self.param_requests += 1
                self.link.send(M.MAVLink_param_request_read_message(ts, tc, name.encode(), -1))

    def refresh_now(self) -> None:
        """Read every parameter again at the next `service`."""
        self._param_next.clear()

    # ---- judgements -----------------------------------------------------------------------------------
    def problems(self) -> list[str]:
        """What stops the RC-override passthrough from working, from the parameters read (empty: fine)."""
        if not self.verify_params:
            return []
        out = ap.passthrough_problems(self.servo_outputs, self.channels, self.params)
        found = ap.gcs_sysid(self.params, self.param_tries.get(ap.GCS_SYSID_PARAMS[0], 0))
        p = ap.gcs_sysid_problem(found, self.system_id)
        if p is not None:
            out.append(p)
        return out

    def arm_refusal(self, now: float) -> str | None:
        if self.target is None:
            return "no ArduPilot HEARTBEAT on the vehicle link"
        if not self.heard(now):
            return f"autopilot HEARTBEAT lost ({now - self.heartbeat_rx:.1f} s)"
        probs = self.problems()
        if not probs:
            return None
        if now - self._last_refresh >= PARAM_RETRY_S:     # fixed meanwhile (QGC, --setup-autopilot)?
            self._last_refresh = now                      # the next arm will know (at most once a second)
            self.refresh_now()
        unread = [p for p in probs if "not read" in p]
        if len(unread) == len(probs):
            return "autopilot parameters not read yet: " + "; ".join(probs)
        return "RC passthrough not set up: " + "; ".join(probs) + " (rtd --setup-autopilot sets them)"

    def counters(self) -> dict:
        return {"target": list(self.target) if self.target else None, "heartbeats": self.heartbeats,
                "stream_requests": self.stream_requests, "param_requests": self.param_requests,
                "stream_denied": dict(self.stream_denied), "params_read": len(self.params)}


# ---- rtd --setup-autopilot / --restore-autopilot ------------------------------------------------------------

class SetupError(RuntimeError):
    """The autopilot could not be set up / restored (message says why)."""


def _pump(link, session: AutopilotSession, clock, until, timeout_s: float):
    """Read `link` into `session` until `until()` or `timeout_s`; True if `until()` became true. A HEARTBEAT
    (MAV_TYPE_ONBOARD_CONTROLLER) goes out every second, so an autopilot that answers known peers only
    (UDP) learns about us."""
    t_end = clock() + timeout_s
    next_hb = -math.inf
    while clock() < t_end:
        if until():
            return True
        if clock() >= next_hb:
            next_hb = clock() + 1.0
            link.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                                  M.MAV_STATE_ACTIVE, 3))
        session.service(clock())
        if wait_readable([link], 0.05):
            for m in link.read():
                session.on_message(m, clock())
    return until()


def _set_param(link, session, name: str, value: float, clock, timeout_s: float = 3.0, tries: int = 3):
    ts, tc = session.target
    for _ in range(tries):
        session.params.pop(name, None)
        link.send(M.MAVLink_param_set_message(ts, tc, name.encode(), float(value), M.MAV_PARAM_TYPE_REAL32))
        if _pump(link, session, clock, lambda: name in session.params, timeout_s / tries):
            if int(session.params[name]) == int(value):
                return
    raise SetupError(f"PARAM_SET {name} = {value:g} not confirmed by the autopilot")


def _connect(cfg, link, clock, timeout_s: float) -> AutopilotSession:
    s = AutopilotSession.from_config(cfg, link)
    s.want_streams = False
    if not s.verify_params:
        raise SetupError("output has no rc_override: there is nothing to set up on the autopilot")
    if not _pump(link, s, clock, lambda: s.target is not None, timeout_s):
        raise SetupError(f"no ArduPilot HEARTBEAT on {link.url} within {timeout_s:g} s")

    def have_all():
        return all(n in s.params for n in s.wanted_params if n != ap.GCS_SYSID_PARAMS[0]) and \
            ap.gcs_sysid(s.params, s.param_tries.get(ap.GCS_SYSID_PARAMS[0], 0)) is not None
    if not _pump(link, s, clock, have_all, timeout_s):
        missing = [n for n in s.wanted_params if n not in s.params]
        raise SetupError(f"parameters not answered within {timeout_s:g} s: {', '.join(missing)}")
    return s


def setup_autopilot(cfg, link, backup: Path, clock=time.monotonic, timeout_s: float = 10.0) -> list[str]:
    """Set the passthrough and GCS sysid; the old values go to `backup` first (kept if it exists: the
    values recorded there are the originals). Returns the lines to print."""
    s = _connect(cfg, link, clock, timeout_s)
    changes = {}
    for o, ch in zip(s.servo_outputs, s.channels):
        name = ap.servo_param(o)
        if int(s.params[name]) != ap.rcin_function(ch):
            changes[name] = float(ap.rcin_function(ch))
    sys_name, sys_val = ap.gcs_sysid(s.params, s.param_tries.get(ap.GCS_SYSID_PARAMS[0], 0))
    if int(sys_val) != s.system_id:
        changes[sys_name] = float(s.system_id)
    if not changes:
        return ["autopilot already set up: nothing changed"]
    old = {}
    if backup.exists():
        try:
            old = json.loads(backup.read_text()).get("params", {})
        except (OSError, ValueError) as e:
            raise SetupError(f"backup file {backup} unreadable ({e}): move it away first") from None
    for name in changes:
        old.setdefault(name, s.params[name])
    tmp = backup.with_name(f".{backup.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"system": s.target[0], "component": s.target[1], "params": old},
                              indent=2, sort_keys=True) + "\n")
    os.replace(tmp, backup)
    lines = []
    for name, v in changes.items():
        _set_param(link, s, name, v, clock)
        lines.append(f"{name}: {old[name]:g} -> {v:g}")
        event(log, "autopilot_param_set", name=name, old=old[name], new=v)
    lines.append(f"old values recorded in {backup} (rtd --restore-autopilot puts them back)")
    return lines


def restore_autopilot(cfg, link, backup: Path, clock=time.monotonic, timeout_s: float = 10.0) -> list[str]:
    """Put back the values recorded in `backup`; the file is renamed to `<name>.restored` after."""
    try:
        rec = json.loads(backup.read_text())
        old = {str(k): float(v) for k, v in rec["params"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise SetupError(f"no usable backup file {backup}: {e}") from None
    s = AutopilotSession.from_config(cfg, link)
    s.want_streams = False
    s.verify_params = False
    if not _pump(link, s, clock, lambda: s.target is not None, timeout_s):
        raise SetupError(f"no ArduPilot HEARTBEAT on {link.url} within {timeout_s:g} s")
    lines = []
    for name, v in old.items():
        _set_param(link, s, name, v, clock)
        lines.append(f"{name} -> {v:g}")
        event(log, "autopilot_param_restored", name=name, value=v)
    done = backup.with_name(backup.name + ".restored")
    os.replace(backup, done)
    lines.append(f"restored; the record is now {done}")
    return lines
