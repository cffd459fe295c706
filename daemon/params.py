"""rtd's MAVLink parameter service: the controller gains, boundaries, safety limits and loop rate as parameters.

Protocol (MAVLink parameter protocol on rtd's own component, links.source_system / source_component):

* PARAM_REQUEST_LIST -> one PARAM_VALUE per parameter (`PARAMS` order = param_index, param_count =
  len(PARAMS)), a few per loop iteration (`PER_ITERATION`), never all in one tick.
* PARAM_REQUEST_READ -> the PARAM_VALUE of param_index (>= 0) or of param_id (index -1); unknown: no answer.
* PARAM_SET -> accepted only while disarmed and only if the whole resulting configuration validates as the
  config file would (`daemon.config.config_from_dict` on the effective table with the one value changed:
  ranges, finiteness, the law's feasibility conditions, the controller built). Validation, the controller
  build and the write of the state file run in a worker thread (off the control tick); the result is
  applied by the loop (`Daemon.reconfigure`) if rtd is still disarmed. Accepted: PARAM_VALUE with the new
  value, persisted atomically to the state file (tmp + fsync + rename) that overlays the config at the next
  start. Refused: PARAM_VALUE with the old value and a STATUSTEXT saying why. The PARAM_VALUE answering a
  set goes out at once, before its STATUSTEXT (a client that shows the text has the value).
* Requests for all components (target_component 0) are answered for LIST/READ; PARAM_SET must name rtd's
  component exactly (a broadcast set never changes rtd).
* FILE_TRANSFER_PROTOCOL (MAVLink FTP, e.g. MAVProxy's ``@PARAM/param.pck`` download): rtd has no file
  server, every request is answered with a NACK (OpenFileRO: ERR_FileNotFound, others: ERR_UnknownCommand;
  TerminateSession / ResetSessions: ACK), so a client falls back to PARAM_REQUEST_LIST at once.

Types: REAL32 for numbers (float32 on the wire: a set value is stored as the shortest decimal that is the
same float32, so 0.4 stays 0.4), INT32 for flags (0/1), sent as their float value (C-cast encoding).

`PARAMS` is the single source of the table in docs/daemon.md (`markdown_table()`, ``python -m daemon.params``).
"""
from __future__ import annotations

import copy
import json
import logging
import math
import os
import struct
import threading
from collections import deque
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Callable

from vehicle.params import ConfigError

from runtime.events import event
from wire.mavlink import M

log = logging.getLogger("rtd")
PER_ITERATION = 4                # PARAM_VALUEs sent per loop iteration at most
MAX_PENDING = 256                # queued PARAM_VALUE answers (beyond: dropped, counted)
MAX_SETS = 8                     # queued PARAM_SETs waiting for the worker (beyond: refused, counted)
STATE_VERSION = 1
SEV_WARNING, SEV_INFO = 4, 6     # MAV_SEVERITY

MSG_IDS = frozenset((M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST, M.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
                     M.MAVLINK_MSG_ID_PARAM_SET, M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL))


class ParamType(IntEnum):
    INT32 = M.MAV_PARAM_TYPE_INT32
    REAL32 = M.MAV_PARAM_TYPE_REAL32


@dataclass(frozen=True)
class ParamSpec:
    name: str            # MAVLink param_id, <= 16 characters
    key: str             # dotted configuration key it sets
    ptype: ParamType
    text: str


R, I = ParamType.REAL32, ParamType.INT32
PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("BLF_BETA1", "controller.blf.beta_1", R, "position gain beta_1 (Theorem 1: > 1/4)"),
    ParamSpec("BLF_BETA2", "controller.blf.beta_2", R, "yaw gain beta_2 (Theorem 1: > 1/4)"),
    ParamSpec("BLF_K1", "controller.blf.k1", R, "position observer gain k1 (>= 0)"),
    ParamSpec("BLF_K2", "controller.blf.k2", R, "position observer gain k2 (>= 0)"),
    ParamSpec("BLF_K3", "controller.blf.k3", R, "position observer gain k3 (>= 0)"),
    ParamSpec("BLF_K4", "controller.blf.k4", R, "position observer gain k4 (>= 0)"),
    ParamSpec("BLF_P1", "controller.blf.p1", R, "attitude observer gain p1 (>= 0)"),
    ParamSpec("BLF_P2", "controller.blf.p2", R, "attitude observer gain p2 (>= 0)"),
    ParamSpec("BLF_P3", "controller.blf.p3", R, "attitude observer gain p3 (>= 0)"),
    ParamSpec("BLF_P4", "controller.blf.p4", R, "attitude observer gain p4 (>= 0)"),
    ParamSpec("BLF_GUARD_FRAC", "controller.blf.guard_fraction", R, "barrier arguments kept this fraction of the band inside it"),
    ParamSpec("BLF_OBS_LAG", "controller.blf.observer_thruster_lag", I, "1: observer fed the thruster-lagged wrench, 0: as published"),
    ParamSpec("BND_RHO01", "boundaries.rho_01", R, "outer radius at t = 0 [m]"),
    ParamSpec("BND_RHOINF1", "boundaries.rho_inf1", R, "outer radius as t -> inf [m] (rho_inf1^2 > eps_1b)"),
    ParamSpec("BND_LAMBDA1", "boundaries.lambda_1", R, "outer radius decay rate [1/s]"),
    ParamSpec("BND_EPS1B", "boundaries.eps_1b", R, "inner radius squared eps_1b [m^2]"),
    ParamSpec("BND_RHO02", "boundaries.rho_02", R, "yaw funnel at t = 0 [rad]"),
    ParamSpec("BND_RHOINF2", "boundaries.rho_inf2", R, "yaw funnel as t -> inf [rad]"),
    ParamSpec("BND_LAMBDA2", "boundaries.lambda_2", R, "yaw funnel decay rate [1/s]"),
    ParamSpec("SAF_FRESH_TMO", "safety.freshness_timeout_s", R, "odometry older than this is stale: fail-safe [s]"),
    ParamSpec("SAF_RECOVERY_S", "safety.recovery_s", R, "healthy this long (armed) before the law runs again [s]"),
    ParamSpec("SAF_MAX_SPEED", "safety.max_speed_m_s", R, "plausibility limit on |(u, v, w)| [m/s]"),
    ParamSpec("SAF_MAX_RATE", "safety.max_rate_rad_s", R, "plausibility limit on |(p, q, r)| [rad/s]"),
    ParamSpec("SAF_MAX_POS", "safety.max_position_m", R, "plausibility limit on |(x, y, z)| [m]"),
    ParamSpec("SAF_QUAT_TOL", "safety.quaternion_tolerance", R, "accepted | |q| - 1 |"),
    ParamSpec("LOOP_RATE_HZ", "loop.rate_hz", R, "control rate [Hz] (1..2000)"),
)
del R, I
INDEX = {p.name: i for i, p in enumerate(PARAMS)}
BY_KEY = {p.key: p for p in PARAMS}
assert all(len(p.name) <= 16 for p in PARAMS)


# ---- values ------------------------------------------------------------------------------------------------

def _section_object(cfg, parts: list[str]):
    if parts[0] == "controller":
        from tracking.laws import gains_for
        return gains_for(parts[1], cfg.controller_tables.get(parts[1]), f"controller.{parts[1]}")
    if parts[0] == "boundaries" and cfg.configured_boundaries is not None:
        return cfg.configured_boundaries      # as configured: loop.rate_rule = "widen" widens it again at each load
    return getattr(cfg, parts[0])


def value_of(cfg, spec: ParamSpec):
    """The value of `spec` in configuration `cfg` (a `DaemonConfig`): what PARAM_VALUE reports."""
    v = getattr(_section_object(cfg, spec.key.split(".")), spec.key.rsplit(".", 1)[1])
    return int(v) if spec.ptype == ParamType.INT32 else float(v)


def default_of(spec: ParamSpec):
    """The built-in default of `spec` (no config file value)."""
    from daemon.config import LoopConfig, SafetyConfig
    from tracking.blf import BlfGains
    from tracking.controller import Boundaries
    parts = spec.key.split(".")
    cls = {"controller": BlfGains, "boundaries": Boundaries, "safety": SafetyConfig, "loop": LoopConfig}[parts[0]]
    v = getattr(cls(), parts[-1])
    return int(v) if spec.ptype == ParamType.INT32 else float(v)


def float32_decimal(x: float) -> float:
    """The shortest decimal that rounds to the same float32 as `x` (0.4000000059604645 -> 0.4)."""
    if not math.isfinite(x):
        return x
    f32 = struct.unpack("<f", struct.pack("<f", x))[0]
    for digits in range(1, 10):
        c = float(f"{f32:.{digits}g}")
        if struct.pack("<f", c) == struct.pack("<f", f32):
            return c
    return f32


def config_value(spec: ParamSpec, wire_value: float):
    """The configuration value a PARAM_SET of `spec` with `wire_value` means; ValueError with the reason."""
    if spec.ptype == ParamType.INT32:
        if not (math.isfinite(wire_value) and wire_value in (0.0, 1.0)):
            raise ValueError(f"must be 0 or 1, got {wire_value!r}")
        return bool(wire_value)
    if not math.isfinite(wire_value):
        raise ValueError(f"must be a finite number, got {wire_value!r}")   # config_from_dict says the same
    return float32_decimal(float(wire_value))


def _set_key(d: dict, key: str, value) -> None:
    node = d
    parts = key.split(".")
    for p in parts[:-1]:
        nxt = node.get(p)
        if not isinstance(nxt, dict):
            nxt = node[p] = {}
        node = nxt
    node[parts[-1]] = value


def _get_key(d: dict, key: str):
    node = d
    for p in key.split("."):
        if not isinstance(node, dict) or p not in node:
            return None
        node = node[p]
    return node


def with_overlay(d: dict, overlay: dict, where: str) -> tuple[dict, dict]:
    """(a copy of config table `d` with the `overlay` {dotted key: value} applied, {key: value in d or None})."""
    out = copy.deepcopy(d)
    before = {}
    for key, value in overlay.items():
        if key not in BY_KEY:
            raise ConfigError(f"{where}: {key!r} is not a parameter key (known: see docs/daemon.md, Parameters)")
        before[key] = _get_key(d, key)
        _set_key(out, key, value)
    return out, before


# ---- state file ------------------------------------------------------------------------------------------------

def read_state(path: Path) -> dict:
    """{dotted key: value} of a state file; ConfigError naming params.state_file when it is unreadable."""
    where = f"params.state_file {path}"
    try:
        doc = json.loads(Path(path).read_text())
    except OSError as e:
        raise ConfigError(f"{where}: {e.strerror or e}") from None
    except ValueError as e:
        raise ConfigError(f"{where}: not valid JSON: {e}") from None
    if not isinstance(doc, dict) or doc.get("version") != STATE_VERSION or not isinstance(doc.get("params"), dict):
        raise ConfigError(f"{where}: expected {{\"version\": {STATE_VERSION}, \"params\": {{key: value}}}}")
    for k, v in doc["params"].items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            if not (isinstance(v, bool) and k in BY_KEY and BY_KEY[k].ptype == ParamType.INT32):
                raise ConfigError(f"{where}: {k}: expected a number, got {v!r}")
    return dict(doc["params"])


def write_state(path: Path, overlay: dict) -> None:
    """Write the overlay atomically: a temporary file in the same folder, fsync, rename, fsync the folder."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    data = json.dumps({"version": STATE_VERSION, "params": dict(sorted(overlay.items()))}, indent=2) + "\n"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.write(fd, data.encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, p)
    try:
        dfd = os.open(p.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def overlay_lines(cfg) -> list[str]:
    """What `rtd --check` prints about the overlay of `cfg` (one line per key)."""
    if cfg.state_path is None:
        return ["parameters: no state file (configuration not from a file): sets are not persisted"]
    if not cfg.overlay:
        return [f"parameters: no overlay ({cfg.state_path} "
                f"{'is empty' if cfg.state_path.exists() else 'does not exist yet'})"]
    out = [f"parameters: overlay from {cfg.state_path} ({len(cfg.overlay)} key(s) override the file):"]
    for key, v in sorted(cfg.overlay.items()):
        spec = BY_KEY[key]
        before = cfg.overlay_file_values.get(key)
        src = f"file {before!r}" if before is not None else f"default {default_of(spec)!r}"
        out.append(f"  {spec.name:<16} {key} = {v!r}   ({src})")
    return out


# ---- the service -------------------------------------------------------------------------------------------------

@dataclass
class SetResult:
    """A PARAM_SET judged by the worker."""
    index: int
    link: object
    key: str
    value: object = None            # the configuration value (accepted)
    cfg: object = None              # the new DaemonConfig (accepted)
    ctrl: object = None             # its controller, built by the worker
    error: str = ""                 # why refused ("" = accepted)
    overlay_before: dict | None = None


class ParamService:
    """The parameter protocol of one rtd. The loop calls `on_message` for each message with an id in
    `MSG_IDS` and `service()` once per iteration; `apply(cfg, ctrl)` (the loop, disarmed) takes an accepted set
    into effect; `armed()` says whether rtd is armed; `statustext(severity, text)` tells the operators."""

    def __init__(self, cfg, armed: Callable[[], bool], apply: Callable, statustext: Callable,
                 source_system: int, source_component: int, threaded: bool = True):
        self.cfg = cfg
        self.armed = armed
        self.apply = apply
        self.statustext = statustext
        self.system = int(source_system)
        self.component = int(source_component)
        self.overlay = dict(cfg.overlay)
        self.values = [value_of(cfg, p) for p in PARAMS]
        self.pending: deque = deque()           # (link, index) PARAM_VALUEs to send
        self.sets: deque = deque()              # (link, index, wire value) waiting for the worker
        self.threaded = threaded
        self._busy = False
        self._done: deque = deque()             # SetResults from the worker
        self._lock = threading.Lock()
        self._worker: threading.Thread | None = None
        self.counts = {"requests": 0, "values_sent": 0, "values_dropped": 0, "sets_accepted": 0,
                       "sets_refused": 0, "ftp_nacks": 0}

    # ---- input ------------------------------------------------------------------------------------------
    def _for_us(self, m, allow_broadcast: bool) -> bool:
        """Addressed to rtd's (system, component); with `allow_broadcast` also to all (0) of either."""
        ok_sys = m.target_system == self.system or (allow_broadcast and m.target_system == 0)
        ok_comp = m.target_component == self.component or (allow_broadcast and m.target_component == 0)
        return ok_sys and ok_comp

    def on_message(self, lk, m) -> None:
        mid = m.get_msgId()
        if mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            if self._for_us(m, True):
                self.counts["requests"] += 1
                self.pending = deque(e for e in self.pending if e[0] is not lk)   # a new list restarts
                for i in range(len(PARAMS)):
                    self._queue(lk, i)
        elif mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if self._for_us(m, True):
                self.counts["requests"] += 1
                i = m.param_index if m.param_index >= 0 else INDEX.get(_name(m.param_id), -1)
                if 0 <= i < len(PARAMS):
                    self._queue(lk, i)
        elif mid == M.MAVLINK_MSG_ID_PARAM_SET:
            if self._for_us(m, False):
                self._on_set(lk, m)
        elif mid == M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL:
            if m.target_system == self.system and m.target_component == self.component:
                self._ftp_nack(lk, m)

    def _queue(self, lk, i: int) -> None:
        if len(self.pending) >= MAX_PENDING:
            self.counts["values_dropped"] += 1
            return
        self.pending.append((lk, i))

    def _on_set(self, lk, m) -> None:
        name = _name(m.param_id)
        i = INDEX.get(name)
        if i is None:
            self._refuse(lk, None, name, "no such parameter")
            return
        if self.armed():
            self._refuse(lk, i, name, "rtd is armed: parameters change only while disarmed")
            return
        if len(self.sets) >= MAX_SETS:
            self._refuse(lk, i, name, "too many parameter sets pending")
            return
        self.sets.append((lk, i, float(m.param_value)))
        self._start_next()

    def _refuse(self, lk, i: int | None, name: str, why: str) -> None:
        self.counts["sets_refused"] += 1
        event(log, "param_refused", logging.WARNING, name=name, reason=why)
        if i is not None:
            self._echo(lk, i)
        self.statustext(SEV_WARNING, f"rtd: {name} not set: {why}")

    def _echo(self, lk, i: int) -> None:
        """The answer to a PARAM_SET: its PARAM_VALUE at once (before the STATUSTEXT), one per set."""
        lk.send(self.value_message(i))
        self.counts["values_sent"] += 1

    # ---- the worker ---------------------------------------------------------------------------------------
    def _start_next(self) -> None:
        if self._busy or not self.sets:
            return
        lk, i, wire_value = self.sets.popleft()
        self._busy = True
        job = (lk, i, wire_value, self.cfg, dict(self.overlay))
        if self.threaded:
            self._worker = threading.Thread(target=self._work, args=job, name="rtd-params", daemon=True)
            self._worker.start()
        else:
            self._work(*job)

    def _work(self, lk, i, wire_value, cfg, overlay) -> None:
        spec = PARAMS[i]
        res = SetResult(i, lk, spec.key, overlay_before=overlay)
        try:
            value = config_value(spec, wire_value)
            raw = copy.deepcopy(cfg.raw)
            _set_key(raw, spec.key, value)
            from daemon.config import config_from_dict
            new = config_from_dict(raw, cfg.source, cfg.base_dir)
            new.state_path = cfg.state_path
            new.overlay = dict(overlay, **{spec.key: value})
            new.overlay_file_values = dict(cfg.overlay_file_values)
            res.ctrl = new.make_controller()
            if cfg.state_path is not None:
                write_state(cfg.state_path, new.overlay)
            res.value, res.cfg = value, new
        except (ConfigError, ValueError) as e:
            res.error = str(e)
        except OSError as e:
            res.error = f"cannot write the state file {cfg.state_path}: {e.strerror or e}"
        except Exception as e:               # never let a worker die silently
            res.error = f"internal error: {type(e).__name__}: {e}"
        with self._lock:
            self._done.append(res)

    def _finish(self, res: SetResult) -> None:
        self._busy = False
        spec = PARAMS[res.index]
        if not res.error and self.armed():
            # armed while the set was being judged: refuse it, and put the old overlay back on disk
            res.error = "rtd was armed while the value was being checked"
            if self.cfg.state_path is not None:
                try:
                    write_state(self.cfg.state_path, self.overlay)
                except OSError:
                    pass
        if res.error:
            self._refuse(res.link, res.index, spec.name, res.error)
        else:
            old = self.values[res.index]
            self.cfg, self.overlay = res.cfg, dict(res.cfg.overlay)
            self.values = [value_of(res.cfg, p) for p in PARAMS]
            self.apply(res.cfg, res.ctrl)
            self.counts["sets_accepted"] += 1
            event(log, "param_set", name=spec.name, key=spec.key, old=old, new=self.values[res.index],
                  state_file=str(self.cfg.state_path or ""))
            self._echo(res.link, res.index)
            self.statustext(SEV_INFO, f"rtd: {spec.name} = {self.values[res.index]:g}")
        self._start_next()

    # ---- output --------------------------------------------------------------------------------------------
    def value_message(self, i: int):
        spec = PARAMS[i]
        return M.MAVLink_param_value_message(spec.name.encode(), float(self.values[i]), int(spec.ptype),
                                             len(PARAMS), i)

    def service(self) -> None:
        """Finish judged sets and send at most PER_ITERATION queued PARAM_VALUEs (one loop iteration)."""
        if self._done:
            with self._lock:
                done, self._done = list(self._done), deque()
            for res in done:
                self._finish(res)
        for _ in range(min(PER_ITERATION, len(self.pending))):
            lk, i = self.pending.popleft()
            lk.send(self.value_message(i))
            self.counts["values_sent"] += 1

    def _ftp_nack(self, lk, m) -> None:
        p = bytes(m.payload)
        seq, session, opcode = struct.unpack_from("<HBB", p, 0)
        if opcode in (FTP_TERMINATE_SESSION, FTP_RESET_SESSIONS):
            reply, data = FTP_ACK, b""
        else:
            reply = FTP_NACK
            data = bytes([FTP_ERR_FILE_NOT_FOUND if opcode == FTP_OPEN_FILE_RO else FTP_ERR_UNKNOWN_COMMAND])
            self.counts["ftp_nacks"] += 1
        hdr = struct.pack("<HBBBBBBI", (seq + 1) % 65536, session, reply, len(data), opcode, 0, 0, 0)
        payload = list(hdr + data) + [0] * (251 - len(hdr) - len(data))
        lk.send(M.MAVLink_file_transfer_protocol_message(0, m.get_srcSystem(), m.get_srcComponent(), payload))

    def counters(self) -> dict:
        return dict(self.counts, overlay_keys=len(self.overlay))

    def close(self, timeout: float = 5.0) -> None:
        if self._worker is not None:
            self._worker.join(timeout)


# MAVLink FTP (https://mavlink.io/en/services/ftp.html): opcodes and error codes rtd answers with
FTP_TERMINATE_SESSION, FTP_RESET_SESSIONS, FTP_OPEN_FILE_RO = 1, 2, 4
FTP_ACK, FTP_NACK = 128, 129
FTP_ERR_FILE_NOT_FOUND, FTP_ERR_UNKNOWN_COMMAND = 10, 7


def _name(param_id) -> str:
    if isinstance(param_id, (bytes, bytearray)):
        param_id = param_id.decode("ascii", "replace")
    return str(param_id).split("\x00", 1)[0].strip()


def markdown_table() -> str:
    rows = ["| index | name | type | configuration key | default | meaning |", "|---:|---|---|---|---:|---|"]
    for i, p in enumerate(PARAMS):
        text = p.text.replace("|", "\\|")
        rows.append(f"| {i} | `{p.name}` | {p.ptype.name} | `{p.key}` | {default_of(p)!r} | {text} |")
    return "\n".join(rows)


if __name__ == "__main__":       # python -m daemon.params > table.md
    import sys
    sys.stdout.write(markdown_table() + "\n")
