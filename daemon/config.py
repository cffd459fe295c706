"""rtd configuration: one TOML file, validated completely at start.

Every error is a `ConfigError` whose message starts with the dotted key (``loop.rate_hz: must be > 0``);
`daemon.main` prints it and exits with status 2. See docs/daemon.md for the reference of every key and
daemon/config/sitl.toml, daemon/config/field-example.toml for complete examples.
"""
from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from vehicle.params import ConfigError, VehicleParams, load_vehicle

from tracking.tables import dataclass_from_table
from tracking.controller import Boundaries
from wire.mavlink import parse_url
from tracking.reference import reference_from_table

if TYPE_CHECKING:
    from wire.dronecan import CanSettings

OUTPUTS = ("mavlink", "can", "both")
CLOCKS = ("wall", "lockstep")
TOP_KEYS = ("vehicle", "output", "links", "loop", "safety", "arming", "telemetry", "log", "controller",
            "boundaries", "reference", "can", "params")
STATE_SUFFIX = ".params.json"                   # default params.state_file: <config stem>.params.json next to it


@dataclass(frozen=True)
class LinksConfig:
    vehicle: str = "udpout:127.0.0.1:14560"     # odometry in, thruster commands out
    gcs: str = ""                               # telemetry + arm/disarm; "" = none
    baud: int = 115200                          # serial links without ",BAUD"
    source_system: int = 1
    source_component: int = 191                 # MAV_COMP_ID_ONBOARD_COMPUTER
    odometry_system: int = 0                    # accept ODOMETRY only from this system id; 0 = any
    client_timeout_s: float = 10.0              # udpin peers silent for longer are dropped

    def validate(self):
        for key in ("vehicle", "gcs"):
            url = getattr(self, key)
            if key == "gcs" and url == "":
                continue
            try:
                parse_url(url, self.baud)
            except ValueError as e:
                raise ValueError(f"{key}: {e}") from None
        if self.gcs and self.gcs == self.vehicle:
            raise ValueError("gcs: must differ from links.vehicle")
        if not 1 <= self.source_system <= 255:
            raise ValueError("source_system: must be in 1..255")
        if not 1 <= self.source_component <= 255:
            raise ValueError("source_component: must be in 1..255")
        if not 0 <= self.odometry_system <= 255:
            raise ValueError("odometry_system: must be in 0..255")
        if not self.baud > 0:
            raise ValueError("baud: must be > 0")
        if not self.client_timeout_s >= 0:
            raise ValueError("client_timeout_s: must be >= 0")


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = 100.0
    clock: str = "wall"                         # "wall" | "lockstep"

    def validate(self):
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 2000.0):
            raise ValueError("rate_hz: must be in [1, 2000]")
        if self.clock not in CLOCKS:
            raise ValueError(f"clock: expected one of {', '.join(CLOCKS)}, got {self.clock!r}")


@dataclass(frozen=True)
class SafetyConfig:
    freshness_timeout_s: float = 0.2            # odometry older than this -> fail-safe
    recovery_s: float = 1.0                     # healthy this long (and armed) -> control resumes
    max_time_jump_s: float = 1.0                # time_usec forward jump beyond this (+ wall time elapsed) -> rejected
    max_speed_m_s: float = 3.0                  # |(u, v, w)| above -> insane
    max_rate_rad_s: float = 3.0                 # |(p, q, r)| above -> insane
    max_position_m: float = 10000.0             # |(x, y, z)| above -> insane
    quaternion_tolerance: float = 0.01          # | |q| - 1 | above -> insane
    frame_ids: tuple[int, ...] = (1, 20)        # MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD
    child_frame_ids: tuple[int, ...] = (12,)    # MAV_FRAME_BODY_FRD

    def validate(self):
        for k in ("freshness_timeout_s", "max_speed_m_s", "max_rate_rad_s", "max_position_m",
                  "quaternion_tolerance", "max_time_jump_s"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{k}: must be a finite number > 0")
        if not (math.isfinite(self.recovery_s) and self.recovery_s > 0):
            raise ValueError("recovery_s: must be > 0")
        if self.freshness_timeout_s > 5.0:
            raise ValueError("freshness_timeout_s: must be <= 5 s")
        if not self.frame_ids:
            raise ValueError("frame_ids: must not be empty")
        if not self.child_frame_ids:
            raise ValueError("child_frame_ids: must not be empty")
        for k in ("frame_ids", "child_frame_ids"):
            if any(not 0 <= f <= 255 for f in getattr(self, k)):
                raise ValueError(f"{k}: MAV_FRAME values are 0..255")


@dataclass(frozen=True)
class ArmingConfig:
    auto_arm: bool = False                      # arm once, by itself, when odometry is healthy (SITL)
    arm_healthy_s: float = 1.0                  # odometry healthy this long before an arm is accepted
    failsafe_disarms: bool = False              # a fail-safe also disarms: recovery needs a new arm

    def validate(self):
        if not (math.isfinite(self.arm_healthy_s) and self.arm_healthy_s >= 0):
            raise ValueError("arm_healthy_s: must be >= 0")


@dataclass(frozen=True)
class TelemetryConfig:
    rate_hz: float = 10.0                       # DEBUG_FLOAT_ARRAY, NAMED_VALUE_FLOAT, ACTUATOR_OUTPUT_STATUS
    heartbeat_hz: float = 1.0
    named_value_float: bool = True              # also the core values as NAMED_VALUE_FLOAT
    on_vehicle_link: bool = False               # also send telemetry on the vehicle link (autopilot routing)

    def validate(self):
        if not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 100):
            raise ValueError("rate_hz: must be in (0, 100]")
        if not (math.isfinite(self.heartbeat_hz) and 0 < self.heartbeat_hz <= 10):
            raise ValueError("heartbeat_hz: must be in (0, 10]")


@dataclass(frozen=True)
class LogConfig:
    path: str = ""                              # per-tick log (tracking.record schema, .npz); "" = off
    segment_rows: int = 0                       # > 0: write path-NNNN.npz every this many rows
    format: str = "kv"                          # event lines: "kv" (key=value) | "json"
    level: str = "info"                         # debug | info | warning | error
    tlog: bool = False                          # MAVLink telemetry log (.tlog) next to `path` (daemon.tlog)
    tlog_max_mb: float = 0.0                    # > 0: rotate to <stem>-NNNN.tlog at this size
    tlog_max_s: float = 0.0                     # > 0: rotate to <stem>-NNNN.tlog after this long

    def validate(self):
        if self.format not in ("kv", "json"):
            raise ValueError(f"format: expected 'kv' or 'json', got {self.format!r}")
        if self.level not in ("debug", "info", "warning", "error"):
            raise ValueError(f"level: expected debug, info, warning or error, got {self.level!r}")
        if self.segment_rows < 0 or 0 < self.segment_rows < 1000:
            raise ValueError("segment_rows: must be 0 (one file at exit) or >= 1000")
        if self.path and not self.path.endswith(".npz"):
            raise ValueError("path: must end in .npz")
        if self.tlog and not self.path:
            raise ValueError("tlog: needs log.path (the .tlog is written next to the per-tick log)")
        if not (math.isfinite(self.tlog_max_mb) and self.tlog_max_mb >= 0):
            raise ValueError("tlog_max_mb: must be >= 0 (0 = one file)")
        if not (math.isfinite(self.tlog_max_s) and self.tlog_max_s >= 0):
            raise ValueError("tlog_max_s: must be >= 0 (0 = no time rotation)")


@dataclass(frozen=True)
class ParamsConfig:
    state_file: str = ""                        # accepted PARAM_SETs (daemon.params); "" = <config>.params.json


@dataclass
class DaemonConfig:
    vehicle_file: str
    vehicle: VehicleParams
    output: str
    links: LinksConfig
    loop: LoopConfig
    safety: SafetyConfig
    arming: ArmingConfig
    telemetry: TelemetryConfig
    log: LogConfig
    controller_type: str
    controller_tables: dict
    boundaries: Boundaries
    reference_table: dict
    failed_thrusters: tuple = ()                # controller.failed_thrusters: 1-based, dropped from the allocation
    can: dict = field(default_factory=dict)     # raw [can] table (as written)
    source: str = ""
    can_settings: "CanSettings | None" = None   # parsed from `can` by wire.dronecan.parse_can_table (CAN outputs)
    params: ParamsConfig = field(default_factory=ParamsConfig)
    raw: dict = field(default_factory=dict)     # the effective table (file + overlay): PARAM_SET rebuilds from it
    base_dir: Path | None = None                # relative paths of the file are relative to this
    state_path: Path | None = None              # the parameter overlay file (None: sets are not persisted)
    overlay: dict = field(default_factory=dict) # {dotted key: value} taken from state_path at load
    overlay_file_values: dict = field(default_factory=dict)   # {dotted key: value in the file, None = default}

    @property
    def period_s(self) -> float:
        return 1.0 / self.loop.rate_hz

    @property
    def lockstep(self) -> bool:
        return self.loop.clock == "lockstep"

    def reference(self):
        return reference_from_table(self.reference_table, "reference")

    def make_controller(self):
        from tracking.laws import make_controller
        try:
            ctrl = make_controller(self.controller_type, self.vehicle, self.reference(), self.boundaries,
                                   self.controller_tables, "controller", period=self.period_s,
                                   rate_key="loop.rate_hz")
        except ImportError as e:
            raise ConfigError(f"controller.type: law {self.controller_type!r} is not available ({e})") from None
        if self.failed_thrusters:
            import numpy as np
            available = np.ones(self.vehicle.thrusters.count, dtype=bool)
            available[[i - 1 for i in self.failed_thrusters]] = False
            lost = ctrl.set_thruster_available(available)     # the allocation re-solves on the rest
            if lost:
                raise ConfigError(f"controller.failed_thrusters: the remaining thrusters cannot produce "
                                  f"{', '.join(lost)}")
        return ctrl


def _table(d: dict, key: str) -> dict:
    v = d.get(key, {})
    if not isinstance(v, dict):
        raise ConfigError(f"{key}: expected a table")
    return v


def _check_finite(v, where: str) -> None:
    """Every number anywhere in the configuration must be finite (TOML allows nan and inf)."""
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"{where}: must be a finite number, got {v!r}")
    if isinstance(v, dict):
        for k, x in v.items():
            _check_finite(x, f"{where}.{k}" if where else str(k))
    elif isinstance(v, list):
        for i, x in enumerate(v):
            _check_finite(x, f"{where}[{i}]")


def config_from_dict(d: dict, source: str = "config", base_dir: Path | None = None) -> DaemonConfig:
    if not isinstance(d, dict):
        raise ConfigError("config: expected a table")
    _check_finite(d, "")
    for k in d:
        if k not in TOP_KEYS:
            raise ConfigError(f"{k}: unknown key (known: {', '.join(sorted(TOP_KEYS))})")
    vfile = d.get("vehicle", "odin")
    if not isinstance(vfile, str):
        raise ConfigError("vehicle: expected a vehicle file path or 'odin'")
    if vfile != "odin" and base_dir is not None and not Path(vfile).is_absolute():
        vfile = str((base_dir / vfile))
    try:
        vehicle = load_vehicle(vfile)
    except ConfigError as e:
        raise ConfigError(f"vehicle: {e}") from None
    output = d.get("output", "mavlink")
    if output not in OUTPUTS:
        raise ConfigError(f"output: expected one of {', '.join(OUTPUTS)}, got {output!r}")
    ctrl = _table(d, "controller")
    kind = ctrl.get("type", "blf")
    from tracking.laws import CONTROLLERS
    if kind not in CONTROLLERS:
        raise ConfigError(f"controller.type: expected one of {', '.join(CONTROLLERS)}, got {kind!r}")
    tables = {}
    failed = ctrl.get("failed_thrusters", [])
    n_thr = vehicle.thrusters.count
    if not isinstance(failed, list) or not all(
            isinstance(i, int) and not isinstance(i, bool) and 1 <= i <= n_thr for i in failed):
        raise ConfigError(f"controller.failed_thrusters: expected a list of thruster numbers 1..{n_thr}")
    for k, v in ctrl.items():
        if k in ("type", "failed_thrusters"):
            continue
        if k not in CONTROLLERS:
            raise ConfigError(f"controller.{k}: unknown key (known: type, {', '.join(CONTROLLERS)})")
        if not isinstance(v, dict):
            raise ConfigError(f"controller.{k}: expected a table of gains")
        tables[k] = v
    from tracking.laws import validate_tables
    validate_tables(tables)          # every gain table, also of the laws not selected (errors name the key)
    if "reference" not in d:
        raise ConfigError("reference: missing table (same keys as a scenario's [reference])")
    ref_table = d["reference"]
    reference_from_table(ref_table, "reference")      # validates, names the key
    links = dataclass_from_table(LinksConfig, _table(d, "links"), "links")
    loop = dataclass_from_table(LoopConfig, _table(d, "loop"), "loop")
    cfg = DaemonConfig(
        vehicle_file=vfile, vehicle=vehicle, output=output,
        links=links,
        loop=loop,
        safety=dataclass_from_table(SafetyConfig, _table(d, "safety"), "safety"),
        arming=dataclass_from_table(ArmingConfig, _table(d, "arming"), "arming"),
        telemetry=dataclass_from_table(TelemetryConfig, _table(d, "telemetry"), "telemetry"),
        log=dataclass_from_table(LogConfig, _table(d, "log"), "log"),
        controller_type=kind, controller_tables=tables, failed_thrusters=tuple(sorted(set(failed))),
        boundaries=dataclass_from_table(Boundaries, _table(d, "boundaries"), "boundaries"),
        reference_table=ref_table,
        can=_table(d, "can"),
        source=source,
        params=dataclass_from_table(ParamsConfig, _table(d, "params"), "params"),
        raw=copy.deepcopy(d),
        base_dir=base_dir,
    )
    if cfg.safety.freshness_timeout_s < cfg.period_s:
        raise ConfigError("safety.freshness_timeout_s: must be at least one control period (1/loop.rate_hz)")
    if output == "mavlink" and cfg.can:
        raise ConfigError("can: a [can] table needs output = \"can\" or \"both\"")
    if output in ("can", "both"):
        from wire.dronecan import parse_can_table    # validates every can.<key> (opens nothing)
        cfg.can_settings = parse_can_table(cfg.can, cfg.vehicle.thrusters.count)
    if cfg.vehicle.thrusters.count > 16:
        raise ConfigError("vehicle: HIL_ACTUATOR_CONTROLS carries at most 16 thruster commands")
    cfg.make_controller()     # gains validated now (errors name controller.<type>.<key>)
    return cfg


def state_path_for(d: dict, config_path: Path | None) -> Path | None:
    """Where accepted parameter sets persist: ``params.state_file`` (relative to the config file's folder),
    by default ``<config stem>.params.json`` next to the config; None for a config without a file."""
    ptab = d.get("params", {}) if isinstance(d, dict) else {}
    sf = ptab.get("state_file", "") if isinstance(ptab, dict) else ""
    if not isinstance(sf, str):
        raise ConfigError("params.state_file: expected a string")
    if sf:
        sp = Path(sf)
        return sp if sp.is_absolute() or config_path is None else config_path.parent / sp
    return None if config_path is None else config_path.with_name(config_path.stem + STATE_SUFFIX)


def load_config(path: str | Path, overlay: bool = True) -> DaemonConfig:
    """The configuration of file `path`, with the parameter overlay (`daemon.params`, ``params.state_file``)
    applied when `overlay` and the state file exists. An overlay that no longer validates with the file is a
    ConfigError naming ``params.state_file`` and the key."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"config {p}: {e.strerror or e}") from None
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config {p}: not valid TOML: {e}") from None
    sp = state_path_for(d, p)
    if not overlay or sp is None or not sp.exists():
        cfg = config_from_dict(d, str(p), p.parent)
        cfg.state_path = sp
        return cfg
    from daemon.params import read_state, with_overlay
    ov = read_state(sp)
    merged, file_values = with_overlay(d, ov, f"params.state_file {sp}")
    try:
        cfg = config_from_dict(merged, str(p), p.parent)
    except ConfigError as e:
        config_from_dict(d, str(p), p.parent)        # the file alone is wrong: report that
        raise ConfigError(f"params.state_file {sp}: the saved parameters no longer validate with {p}: {e} "
                          f"(fix or delete the state file)") from None
    cfg.state_path, cfg.overlay, cfg.overlay_file_values = sp, ov, file_values
    return cfg
