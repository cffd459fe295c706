"""rtd configuration: one TOML file, validated completely at start.

Every error is a `ConfigError` whose message starts with the dotted key (``loop.rate_hz: must be > 0``);
`daemon.main` prints it and exits with status 2. See docs/daemon.md for the reference of every key and
daemon/config/sitl.toml, daemon/config/field-example.toml for complete examples.
"""
from __future__ import annotations

import copy
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from vehicle.params import BUILTIN_VEHICLES, ConfigError, VehicleParams, load_vehicle

from tracking.tables import dataclass_from_table
from tracking.controller import Boundaries
from tracking.estimator import EstimatorSpec
from wire.mavlink import parse_url
from tracking.feasibility import VehicleLimits, feasible_reference, vehicle_limits
from tracking.reference import reference_from_table
from daemon.mission import MissionConfig

if TYPE_CHECKING:
    from wire.dronecan import CanSettings

OUTPUT_KINDS = ("mavlink", "rc_override", "can")      # in the order they are built and named
OUTPUTS = ("mavlink", "can", "both", "rc_override", "rc_override+can")   # the usual spellings of `output`
CLOCKS = ("wall", "lockstep")
#: loop.codec: the hot messages by wire.fastlink on unsigned links ("lean"), or pymavlink for all ("pymavlink")
CODECS = ("lean", "pymavlink")
#: loop.law_impl: the BLF law as plain floats (tracking/blf_float.py) or the numpy reference (tracking/blf.py)
LAW_IMPLS = ("float", "reference")
SOURCES = ("odometry", "ardupilot")
#: odometry.streams: one ODOMETRY per sample ("joined") or attitude and position as streams of their own ("split")
STREAMS = ("joined", "split")
BREACH_POLICIES = ("neutral", "hold", "disarm")
TOP_KEYS = ("vehicle", "output", "links", "loop", "safety", "arming", "telemetry", "log", "controller",
            "boundaries", "reference", "can", "params", "odometry", "rc_override",
            "mission", "signing", "estimator")
STATE_SUFFIX = ".params.json"                   # default params.state_file: <config stem>.params.json next to it


def parse_output(value) -> tuple[str, ...]:
    """`output` -> the output kinds, in OUTPUT_KINDS order: "mavlink", "can", "both" (= mavlink + can),
    "rc_override", "A+B" or a list of kinds. ValueError names what is wrong."""
    if isinstance(value, str):
        parts = ["mavlink", "can"] if value == "both" else value.split("+")
    elif isinstance(value, list) and value and all(isinstance(v, str) for v in value):
        parts = list(value)
    else:
        raise ValueError(f"expected one of {', '.join(OUTPUTS)} or a list of {', '.join(OUTPUT_KINDS)}, "
                         f"got {value!r}")
    parts = [p.strip() for p in parts]
    for p in parts:
        if p not in OUTPUT_KINDS:
            raise ValueError(f"unknown output {p!r} (known: {', '.join(OUTPUT_KINDS)}; \"both\" = mavlink+can)")
    if len(set(parts)) != len(parts):
        raise ValueError(f"output {value!r} names an output twice")
    return tuple(k for k in OUTPUT_KINDS if k in parts)


def output_name(kinds: tuple[str, ...]) -> str:
    """The canonical spelling of a set of output kinds ("both" for mavlink + can, else "a+b")."""
    if kinds == ("mavlink", "can"):
        return "both"
    return "+".join(kinds)
#: messages that may never be allow-listed unsigned: they command or configure rtd
NEVER_UNSIGNED = ("COMMAND_LONG", "COMMAND_INT", "PARAM_SET", "SETUP_SIGNING", "ODOMETRY")


@dataclass(frozen=True)
class LinksConfig:
    vehicle: str = "udpout:127.0.0.1:14560"     # odometry in, thruster commands out
    gcs: str = ""                               # telemetry + arm/disarm; "" = none
    baud: int = 115200                          # serial links without ",BAUD"
    source_system: int = 1
    source_component: int = 191                 # MAV_COMP_ID_ONBOARD_COMPUTER
    odometry_system: int = 0                    # accept ODOMETRY only from this system id; 0 = any
    client_timeout_s: float = 10.0              # udpin peers silent for longer are dropped
    max_gcs_clients: int = 8                    # udpin GCS link: peers served at once (oldest idle dropped)
    vehicle_peer: str = ""                      # udpin vehicle link: the only peer "HOST:PORT"; "" = first peer
    open_retry_s: float = 30.0                  # a link that cannot be opened at start: retried this long, then exit 3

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
        if not 1 <= self.max_gcs_clients <= 1000:
            raise ValueError("max_gcs_clients: must be in 1..1000")
        if self.vehicle_peer:
            host, sep, port = self.vehicle_peer.rpartition(":")
            if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
                raise ValueError(f"vehicle_peer: expected HOST:PORT, got {self.vehicle_peer!r}")
            if parse_url(self.vehicle, self.baud).kind != "udpin":
                raise ValueError("vehicle_peer: only for a udpin: vehicle link")
        if not (math.isfinite(self.open_retry_s) and 0 <= self.open_retry_s <= 86400):
            raise ValueError("open_retry_s: must be in [0, 86400] s")


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = 100.0
    clock: str = "wall"                         # "wall" | "lockstep"
    codec: str = "lean"                         # CODECS; "pymavlink": the codec before issue 13 (benchmarks)
    law_impl: str = "float"                     # LAW_IMPLS (blf); "reference": the numpy law (benchmarks)
    rate_rule: str = "refuse"                   # RATE_RULES: rate_hz below the BLF minimum: refuse | widen the band

    def validate(self):
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 2000.0):
            raise ValueError("rate_hz: must be in [1, 2000]")
        from tracking.laws import RATE_RULES
        if self.rate_rule not in RATE_RULES:
            raise ValueError(f"rate_rule: expected one of {', '.join(RATE_RULES)}, got {self.rate_rule!r}")
        if self.clock not in CLOCKS:
            raise ValueError(f"clock: expected one of {', '.join(CLOCKS)}, got {self.clock!r}")
        if self.codec not in CODECS:
            raise ValueError(f"codec: expected one of {', '.join(CODECS)}, got {self.codec!r}")
        if self.law_impl not in LAW_IMPLS:
            raise ValueError(f"law_impl: expected one of {', '.join(LAW_IMPLS)}, got {self.law_impl!r}")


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
    breach_policy: str = "neutral"              # guarantee lost: "neutral" | "hold" | "disarm"
    breach_grace_s: float = 0.5                 # outside the outer bound / yaw funnel this long -> policy
    breach_recovery_outside_s: float = 5.0      # ... or this long in all, summed over fail-safe recoveries
    breach_original_s: float = 60.0             # outside the original funnels this long while a restarted one holds
    divergence_window_s: float = 2.0            # divergence guard window
    divergence_growth_m: float = 1.0            # distance growth over the window (with saturation) -> policy
    divergence_saturation: float = 0.9          # fraction of the window's ticks saturated
    insane_trip_count: int = 1                  # this many insane ODOMETRY within insane_window_s trip the
    insane_window_s: float = 1.0                #   fail-safe, even when a sane one follows before the tick
    time_base_confirm: int = 5                  # self-consistent messages that confirm a new time base

    def validate(self):
        if self.breach_policy not in BREACH_POLICIES:
            raise ValueError(f"breach_policy: expected one of {', '.join(BREACH_POLICIES)}, got {self.breach_policy!r}")
        if not (math.isfinite(self.breach_grace_s) and 0 <= self.breach_grace_s <= 10):
            raise ValueError("breach_grace_s: must be in [0, 10] s")
        if not (math.isfinite(self.breach_recovery_outside_s) and 0 < self.breach_recovery_outside_s <= 600):
            raise ValueError("breach_recovery_outside_s: must be in (0, 600] s")
        if not (math.isfinite(self.breach_original_s) and 0 < self.breach_original_s <= 600):
            raise ValueError("breach_original_s: must be in (0, 600] s")
        if not (math.isfinite(self.divergence_window_s) and 0.1 <= self.divergence_window_s <= 60):
            raise ValueError("divergence_window_s: must be in [0.1, 60] s")
        if not (math.isfinite(self.divergence_growth_m) and self.divergence_growth_m > 0):
            raise ValueError("divergence_growth_m: must be > 0")
        if not (math.isfinite(self.divergence_saturation) and 0 < self.divergence_saturation <= 1):
            raise ValueError("divergence_saturation: must be in (0, 1]")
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
        if not 1 <= self.insane_trip_count <= 1000:
            raise ValueError("insane_trip_count: must be in 1..1000")
        if not (math.isfinite(self.insane_window_s) and 0 < self.insane_window_s <= 60.0):
            raise ValueError("insane_window_s: must be in (0, 60] s")
        if not 2 <= self.time_base_confirm <= 100:
            raise ValueError("time_base_confirm: must be in 2..100")


@dataclass(frozen=True)
class ArmingConfig:
    auto_arm: bool = False                      # arm once, by itself, when odometry is healthy (SITL)
    arm_healthy_s: float = 1.0                  # odometry healthy this long before an arm is accepted
    failsafe_disarms: bool = False              # a fail-safe also disarms: recovery needs a new arm
    check_funnel: bool = True                   # refuse an arm while the error is outside the funnels

    def validate(self):
        if not (math.isfinite(self.arm_healthy_s) and self.arm_healthy_s >= 0):
            raise ValueError("arm_healthy_s: must be >= 0")


@dataclass(frozen=True)
class OdometryConfig:
    source: str = "odometry"                    # "odometry" (ODOMETRY #331) | "ardupilot" (#31 + #32 joined)
    join_tolerance_ms: int = 5                  # ardupilot: pair samples whose time_boot_ms differ by <= this
    stream_rate_hz: float = 0.0                 # ardupilot: rate requested for #31/#32; 0 = loop.rate_hz (<= 200)
    restream_after_s: float = 0.5               # ardupilot: a stream silent this long is requested again
    streams: str = "joined"                     # "joined" (one ODOMETRY) | "split" (ATTITUDE_QUATERNION + ODOMETRY)
    rate_hz: float = 0.0                        # the rate position samples come at (declared); 0 = unknown (loop.rate_hz)
    attitude_rate_hz: float = 0.0               # declared rate of the attitude samples; 0 = with the position

    latency_s: float = 0.0                      # the odometry's latency (measurement to delivery); 0 = unknown, no check

    def validate(self):
        if not (math.isfinite(self.latency_s) and 0 <= self.latency_s <= 10):
            raise ValueError("latency_s: must be in [0, 10] s")
        if not (math.isfinite(self.attitude_rate_hz) and 0 <= self.attitude_rate_hz <= 2000):
            raise ValueError("attitude_rate_hz: must be in [0, 2000] Hz (0 = not declared)")
        if self.source not in SOURCES:
            raise ValueError(f"source: expected one of {', '.join(SOURCES)}, got {self.source!r}")
        if self.streams not in STREAMS:
            raise ValueError(f"streams: expected one of {', '.join(STREAMS)}, got {self.streams!r}")
        if not (math.isfinite(self.rate_hz) and 0 <= self.rate_hz <= 1000):
            raise ValueError("rate_hz: must be in [0, 1000] Hz (0 = unknown: loop.rate_hz)")
        if not 0 <= self.join_tolerance_ms <= 100:
            raise ValueError("join_tolerance_ms: must be in [0, 100]")
        if not (math.isfinite(self.stream_rate_hz) and 0 <= self.stream_rate_hz <= 200):
            raise ValueError("stream_rate_hz: must be in [0, 200] (0 = loop.rate_hz; ArduPilot caps at 200)")
        if not (math.isfinite(self.restream_after_s) and 0.05 <= self.restream_after_s <= 10):
            raise ValueError("restream_after_s: must be in [0.05, 10] s")


@dataclass(frozen=True)
class RtdEstimatorSpec(EstimatorSpec):
    """rtd's [estimator]: the estimator's figures (tracking.estimator.EstimatorSpec, shared with the scenarios)
    plus the position-outage limit, which only rtd enforces (docs/daemon.md, *Position outage*)."""
    max_position_uncertainty_m: float = 0.0     # 3 sqrt(P_00) above -> position lost; 0 = the final outer radius

    def validate(self):
        super().validate()
        v = self.max_position_uncertainty_m
        if not (math.isfinite(v) and v >= 0):
            raise ValueError("max_position_uncertainty_m: must be >= 0 m (0 = the final outer radius rho_inf1)")


@dataclass(frozen=True)
class RcOverrideConfig:
    channels: tuple[int, ...] = ()              # RC channel (1..16) of each thruster, e.g. [9, ..., 16]
    servo_outputs: tuple[int, ...] = ()         # autopilot output (SERVOn) of each thruster; () = 1..count
    system_id: int = 255                        # the GCS system id the autopilot accepts (MAV_GCS_SYSID)
    verify_params: bool = True                  # read SERVOn_FUNCTION / MAV_GCS_SYSID before an arm
    heartbeat_timeout_s: float = 3.0            # autopilot HEARTBEAT older than this: not heard (fail-safe)
    backup_file: str = "rtd-autopilot-params.json"   # rtd --setup-autopilot records the old values here

    def validate(self):
        if any(not 1 <= c <= 16 for c in self.channels):
            raise ValueError("channels: RC channels are 1..16 (ArduPilot's passthrough RCIN1..RCIN16)")
        if len(set(self.channels)) != len(self.channels):
            raise ValueError("channels: a channel is given twice")
        if any(not 1 <= o <= 32 for o in self.servo_outputs):
            raise ValueError("servo_outputs: autopilot outputs are SERVO1..SERVO32")
        if len(set(self.servo_outputs)) != len(self.servo_outputs):
            raise ValueError("servo_outputs: an output is given twice")
        if not 1 <= self.system_id <= 255:
            raise ValueError("system_id: must be in 1..255")
        if not (math.isfinite(self.heartbeat_timeout_s) and 0.5 <= self.heartbeat_timeout_s <= 30):
            raise ValueError("heartbeat_timeout_s: must be in [0.5, 30] s")
        if not self.backup_file:
            raise ValueError("backup_file: must not be empty")

    def outputs_for(self, n: int) -> tuple[int, ...]:
        return self.servo_outputs or tuple(range(1, n + 1))


@dataclass(frozen=True)
class TelemetryConfig:
    rate_hz: float = 10.0                       # DEBUG_FLOAT_ARRAY, NAMED_VALUE_FLOAT, ACTUATOR_OUTPUT_STATUS
    heartbeat_hz: float = 1.0
    named_value_float: bool = True              # also the core values as NAMED_VALUE_FLOAT
    on_vehicle_link: bool = False               # also send telemetry on the vehicle link (autopilot routing)
    statustext_on_vehicle_link: bool = False    # also send STATUSTEXT on the vehicle link
    statustext_rate_hz: float = 5.0             # STATUSTEXT token bucket: texts per second ...
    statustext_burst: int = 10                  # ... and at most this many at once

    def validate(self):
        if not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 100):
            raise ValueError("rate_hz: must be in (0, 100]")
        if not (math.isfinite(self.statustext_rate_hz) and 0 < self.statustext_rate_hz <= 100):
            raise ValueError("statustext_rate_hz: must be in (0, 100]")
        if not 1 <= self.statustext_burst <= 1000:
            raise ValueError("statustext_burst: must be in 1..1000")
        if not (math.isfinite(self.heartbeat_hz) and 0 < self.heartbeat_hz <= 10):
            raise ValueError("heartbeat_hz: must be in (0, 10]")


@dataclass(frozen=True)
class SigningConfig:
    key_file: str = ""                          # MAVLink 2 signing key: 64 hex chars or a passphrase; "" = off
    allow_unsigned: tuple[str, ...] = ()        # message names accepted unsigned (none by default)
    vehicle_link: bool = False                  # sign / require signatures on the vehicle link too
    state_file: str = ""                        # replay-protection state; "" = <key_file>.state.json

    def validate(self):
        from wire.signing import message_ids
        try:
            message_ids(self.allow_unsigned)
        except ValueError as e:
            raise ValueError(f"allow_unsigned: {e}") from None
        bad = [n for n in self.allow_unsigned if n.upper() in NEVER_UNSIGNED]
        if bad:
            raise ValueError(f"allow_unsigned: {', '.join(bad)} may never be accepted unsigned")
        if not self.key_file and (self.allow_unsigned or self.vehicle_link or self.state_file):
            raise ValueError("key_file: required when any other signing key is set")

    @property
    def enabled(self) -> bool:
        return bool(self.key_file)

    @property
    def state_path(self) -> str:
        return self.state_file or (self.key_file + ".state.json" if self.key_file else "")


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
    outputs: tuple = ("mavlink",)               # the output kinds of `output` (parse_output)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    rc_override: RcOverrideConfig = field(default_factory=RcOverrideConfig)
    signing: SigningConfig = field(default_factory=SigningConfig)
    signing_key: bytes | None = None            # loaded from signing.key_file
    can_settings: "CanSettings | None" = None   # parsed from `can` by wire.dronecan.parse_can_table (CAN outputs)
    params: ParamsConfig = field(default_factory=ParamsConfig)
    raw: dict = field(default_factory=dict)     # the effective table (file + overlay): PARAM_SET rebuilds from it
    base_dir: Path | None = None                # relative paths of the file are relative to this
    state_path: Path | None = None              # the parameter overlay file (None: sets are not persisted)
    overlay: dict = field(default_factory=dict) # {dotted key: value} taken from state_path at load
    overlay_file_values: dict = field(default_factory=dict)   # {dotted key: value in the file, None = default}
    mission: MissionConfig = field(default_factory=MissionConfig)   # [mission]: run-time references
    reference_limits: "VehicleLimits | None" = None   # what the vehicle can fly (tracking.feasibility)
    reference_note: str = ""                    # what the load did to [reference] (re-timed: by how much)
    rate_note: str = ""                         # what loop.rate_rule = "widen" did to [boundaries]
    configured_boundaries: "Boundaries | None" = None   # [boundaries] as configured (before "widen"): the params
    estimator: RtdEstimatorSpec = field(default_factory=RtdEstimatorSpec)  # [estimator]: the law on a state estimate

    @property
    def period_s(self) -> float:
        return 1.0 / self.loop.rate_hz

    @property
    def lockstep(self) -> bool:
        return self.loop.clock == "lockstep"

    @property
    def ardupilot(self) -> bool:
        """An ArduPilot autopilot on the vehicle link (odometry source or RC-override output)."""
        return self.odometry.source == "ardupilot" or "rc_override" in self.outputs

    @property
    def stream_rate_hz(self) -> float:
        return self.odometry.stream_rate_hz or min(self.loop.rate_hz, 200.0)

    @property
    def split(self) -> bool:
        """odometry.streams = "split": attitude (ATTITUDE_QUATERNION) and position (ODOMETRY) streams."""
        return self.odometry.streams == "split"

    @property
    def position_rate_hz(self) -> float:
        """The rate position samples come at: odometry.rate_hz, else (0, unknown) the ArduPilot stream rate
        or one per control period."""
        if self.odometry.rate_hz > 0:
            return self.odometry.rate_hz
        return self.stream_rate_hz if self.odometry.source == "ardupilot" else self.loop.rate_hz

    @property
    def position_limit_m(self) -> float:
        """estimator.max_position_uncertainty_m (position lost: the fail-safe), its 0 the final outer radius
        rho_inf1: the estimate could then be anywhere in the final shell."""
        return self.estimator.max_position_uncertainty_m or self.boundaries.rho_inf1

    @property
    def position_warn_m(self) -> float:
        """The warning level (guarantee not assured): the final shell's margin (tracking.estimator.shell_margin),
        at most the lost level."""
        from tracking.estimator import shell_margin
        return min(shell_margin(self.boundaries.rho_inf1, self.boundaries.eps_1b), self.position_limit_m)

    @property
    def outage_rule(self) -> bool:
        """The position-outage rule runs: [estimator] on (split or joined streams)."""
        return self.estimator.enabled

    def outage_allowance_s(self, level_m: float | None = None) -> float:
        """The position outage a level of 3 sqrt(P_00) (default: the lost level, position_limit_m) allows from
        the steady state at position_rate_hz (tracking.estimator.outage_allowance), counted from the last
        sample's arrival: less the declared odometry.latency_s (it was measured that much earlier)."""
        from tracking.estimator import outage_allowance
        allow = outage_allowance(self.estimator, self.position_rate_hz,
                                 self.position_limit_m if level_m is None else level_m)
        return max(0.0, allow - self.odometry.latency_s)

    def reference(self):
        return reference_from_table(self.reference_table, "reference", self.reference_limits)

    def make_controller(self):
        from tracking.laws import make_controller
        try:
            ctrl = make_controller(self.controller_type, self.vehicle, self.reference(), self.boundaries,
                                   self.controller_tables, "controller", period=self.period_s,
                                   rate_key="loop.rate_hz", impl=self.loop.law_impl,
                                   rule_key="loop.rate_rule")
        except ImportError as e:
            raise ConfigError(f"controller.type: law {self.controller_type!r} is not available ({e})") from None
        except ConfigError:                                       # already names its key (e.g. loop.rate_hz)
            raise
        except (ValueError, TypeError, ArithmeticError) as e:    # a check the tables' validation left to the law
            raise ConfigError(f"controller.{self.controller_type}: {e}") from None
        if self.failed_thrusters:
            import numpy as np
            available = np.ones(self.vehicle.thrusters.count, dtype=bool)
            available[[i - 1 for i in self.failed_thrusters]] = False
            lost = ctrl.set_thruster_available(available)     # the allocation re-solves on the rest
            if lost:
                raise ConfigError(f"controller.failed_thrusters: the remaining thrusters cannot produce "
                                  f"{', '.join(lost)}")
        if self.estimator.enabled:          # the law on the model-based estimate (tracking/estimator.py)
            from tracking.estimator import EstimatingController
            ctrl = EstimatingController(ctrl, self.estimator)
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
    RTD_SETTINGS.check(d, ConfigError)      # every key declared, every value of its type (the table below)
    for k in d:
        if k not in TOP_KEYS:
            raise ConfigError(f"{k}: unknown key (known: {', '.join(sorted(TOP_KEYS))})")
    vfile = d.get("vehicle", "odin")
    if not isinstance(vfile, str):
        raise ConfigError("vehicle: expected a vehicle file path or 'odin'")
    if vfile not in BUILTIN_VEHICLES and base_dir is not None and not Path(vfile).is_absolute():
        vfile = str((base_dir / vfile))
    try:
        vehicle = load_vehicle(vfile)
    except ConfigError as e:
        raise ConfigError(f"vehicle: {e}") from None
    try:
        kinds = parse_output(d.get("output", "mavlink"))
    except ValueError as e:
        raise ConfigError(f"output: {e}") from None
    output = output_name(kinds)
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
    import numpy as np
    available = np.ones(n_thr, dtype=bool)
    available[[i - 1 for i in failed]] = False
    limits = vehicle_limits(vehicle, available=available)     # what the vehicle can fly, failed thrusters dropped
    reference_from_table(ref_table, "reference", limits)      # validates, names the key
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
        outputs=kinds,
        odometry=dataclass_from_table(OdometryConfig, _table(d, "odometry"), "odometry"),
        rc_override=dataclass_from_table(RcOverrideConfig, _table(d, "rc_override"), "rc_override"),
        mission=dataclass_from_table(MissionConfig, _table(d, "mission"), "mission"),
        reference_limits=limits,
        estimator=dataclass_from_table(RtdEstimatorSpec, _table(d, "estimator"), "estimator"),
    )
    cfg.signing = _signing(d, base_dir)
    if cfg.signing.enabled:
        from wire.signing import SigningKeyError, load_key
        try:
            cfg.signing_key = load_key(cfg.signing.key_file)
        except SigningKeyError as e:
            raise ConfigError(f"signing.key_file: cannot read the key: {e}") from None
        state = Path(cfg.signing.state_path)
        if not (state.parent.is_dir() and os.access(state.parent, os.W_OK)):
            raise ConfigError(f"signing.state_file: directory of {state} is not writable")
    for k in ("rho_01", "rho_inf1", "rho_02", "rho_inf2"):     # Boundaries.validate lets a negative rho_inf1 by
        if not getattr(cfg.boundaries, k) > 0:
            raise ConfigError(f"boundaries.{k}: must be > 0")
    if cfg.safety.freshness_timeout_s < cfg.period_s:
        raise ConfigError("safety.freshness_timeout_s: must be at least one control period (1/loop.rate_hz)")
    if "can" not in kinds and cfg.can:
        raise ConfigError("can: a [can] table needs output = \"can\" or \"both\"")
    n = cfg.vehicle.thrusters.count
    if "rc_override" in kinds:
        rc = cfg.rc_override
        if len(rc.channels) != n:
            raise ConfigError(f"rc_override.channels: need one RC channel per thruster ({n}), got {len(rc.channels)}")
        if len(rc.outputs_for(n)) != n:
            raise ConfigError(f"rc_override.servo_outputs: need one autopilot output per thruster ({n}), "
                              f"got {len(rc.servo_outputs)}")
        if cfg.lockstep:
            raise ConfigError("loop.clock: the rc_override output needs \"wall\" (the autopilot runs in real time)")
        from daemon.outputs import pwm_curve_for      # the thruster curve must be usable (ConfigError: vehicle)
        pwm_curve_for(cfg.vehicle)
    elif "rc_override" in d:
        raise ConfigError("rc_override: an [rc_override] table needs output = \"rc_override\" (or with +can)")
    if cfg.odometry.source == "ardupilot" and cfg.odometry.join_tolerance_ms > 500.0 / cfg.stream_rate_hz:
        raise ConfigError(f"odometry.join_tolerance_ms: must be at most half the stream period "
                          f"({500.0 / cfg.stream_rate_hz:g} ms at {cfg.stream_rate_hz:g} Hz), or samples pair wrongly")
    if cfg.odometry.source == "ardupilot" and cfg.lockstep:
        raise ConfigError("odometry.source: \"ardupilot\" needs loop.clock = \"wall\" (the autopilot streams in real time)")
    if cfg.split and not cfg.estimator.enabled:
        raise ConfigError("odometry.streams: \"split\" needs estimator.enabled = true (the estimator puts the "
                          "attitude and position samples, each at its own time, into one state)")
    if cfg.split and not cfg.odometry.rate_hz > 0:
        raise ConfigError("odometry.rate_hz: required with odometry.streams = \"split\": the position stream's rate "
                          "(its outage allowance is judged at it; one per control period would be too kind)")
    if cfg.split and cfg.odometry.source == "ardupilot":
        raise ConfigError("odometry.streams: \"split\" reads ATTITUDE_QUATERNION + ODOMETRY; with odometry.source "
                          "= \"ardupilot\" (LOCAL_POSITION_NED) it is not supported: use \"joined\"")
    if "mavlink" in kinds and "rc_override" in kinds:
        raise ConfigError("output: mavlink (HIL_ACTUATOR_CONTROLS) and rc_override both on the vehicle link: pick one")
    if "can" in kinds:
        from wire.dronecan import parse_can_table    # validates every can.<key> (opens nothing)
        cfg.can_settings = parse_can_table(cfg.can, cfg.vehicle.thrusters.count)
    if cfg.vehicle.thrusters.count > 16:
        raise ConfigError("vehicle: HIL_ACTUATOR_CONTROLS carries at most 16 thruster commands")
    from tracking.laws import check_odometry_rate, check_rate, gains_for, rate_rule_boundaries
    # loop.rate_rule: a loop too slow for the BLF gains and band is refused (make_controller, naming the
    # minimum rate and the band that would pass) or, "widen", runs on that band (docs/control-law.md, Rates)
    if kind == "blf":
        cfg.configured_boundaries = cfg.boundaries
        cfg.boundaries, cfg.rate_note = rate_rule_boundaries(
            cfg.boundaries, gains_for("blf", tables.get("blf"), "controller.blf"), cfg.loop.rate_hz,
            cfg.loop.rate_rule, "loop.rate_hz", "loop.rate_rule")
    if cfg.estimator.enabled:     # the law on the estimator's prediction between the declared samples
        # split: the attitude is the ATTITUDE_QUATERNION stream, not the position samples: 0 = unknown, the
        # control rate (in lockstep it ticks every control period), as odometry.rate_hz = 0 is for one stream
        att_hz = cfg.odometry.attitude_rate_hz or (cfg.loop.rate_hz if cfg.split else 0.0)
        check_odometry_rate(cfg.boundaries, cfg.vehicle, cfg.odometry.rate_hz, att_hz,
                            "odometry.rate_hz", "odometry.attitude_rate_hz")
    elif kind == "blf" and 0 < cfg.odometry.rate_hz < cfg.loop.rate_hz:
        # no estimator: the law runs each tick on the last sample as received, so its feedback is sampled at
        # the odometry's rate, whatever loop.rate_hz is: the same sampled-data check at that rate
        check_rate(cfg.boundaries, gains_for("blf", tables.get("blf"), "controller.blf"), 1.0 / cfg.odometry.rate_hz,
                   "odometry.rate_hz (without [estimator] the law's feedback comes at this rate; "
                   "estimator.enabled = true predicts between samples)", "")
    # the position-outage rule on the (possibly widened) band, after the rate it is judged at was checked
    if cfg.outage_rule:
        # judged at the warning level: an estimate whose 3 sigma leaves the shell's margin between two regular
        # samples never assures the guarantee
        warn, rate = cfg.position_warn_m, cfg.position_rate_hz
        allow = cfg.outage_allowance_s(warn)
        if allow < 2.0 / rate:
            what = ("the final shell's margin" if warn < cfg.position_limit_m
                    else "estimator.max_position_uncertainty_m")
            raise ConfigError(
                f"estimator: its figures let the estimate's 3 sqrt(P_00) pass {warn:.3g} m ({what}) {allow:.3g} s "
                f"after a position sample at {rate:g} Hz (odometry.rate_hz) arrives"
                + (f" (odometry.latency_s = {cfg.odometry.latency_s:g} s after its measurement)"
                   if cfg.odometry.latency_s > 0 else "") + f", less than two sample intervals "
                f"({2.0 / rate:.3g} s): lower estimator.acceleration_noise_m_s2 / estimator.disturbance_rate_m_s3, "
                f"raise odometry.rate_hz, or (when it is below the margin) raise "
                f"estimator.max_position_uncertainty_m")
    cfg.make_controller()     # gains validated now (errors name controller.<type>.<key>)
    if cfg.odometry.latency_s > 0 and cfg.controller_type == "blf":   # docs/control-law.md "Latency"
        from tracking.laws import gains_for
        from tracking.latency import check_latency
        check_latency(cfg.odometry.latency_s, cfg.boundaries, gains_for("blf", cfg.controller_tables.get("blf"),
                      "controller.blf"), cfg.vehicle.thrusters.time_constant_s, cfg.estimator,
                      cfg.estimator.enabled, "odometry.latency_s", cfg.period_s)
    # [reference] judged against the limits: refused by default (reference.feasibility, docs/daemon.md)
    judged = feasible_reference(ref_table, limits, "reference", default="refuse")
    cfg.reference_table, cfg.reference_note = judged.table, judged.note("reference")
    return cfg


def _signing(d: dict, base_dir: Path | None) -> SigningConfig:
    sc = dataclass_from_table(SigningConfig, _table(d, "signing"), "signing")
    if base_dir is not None:
        rel = {k: str(base_dir / v) for k in ("key_file", "state_file")
               if (v := getattr(sc, k)) and not Path(v).is_absolute()}
        if rel:
            import dataclasses
            sc = dataclasses.replace(sc, **rel)
    return sc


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


MAX_CONFIG_BYTES = 1 << 20      # a configuration is a few kB; anything beyond 1 MiB is not one
MAX_DEPTH = 16                  # tables / arrays nested deeper than this are no rtd configuration


def _depth(v, limit: int, name: str) -> None:
    """ConfigError when `v` nests tables/arrays deeper than `limit` (iterative: no recursion limit)."""
    stack = [(v, 0, "")]
    while stack:
        x, d, w = stack.pop()
        if d > limit:
            raise ConfigError(f"config {name}: {w} nested deeper than {limit} levels")
        items = x.items() if isinstance(x, dict) else enumerate(x)
        for k, y in items:
            if isinstance(y, (dict, list)):
                stack.append((y, d + 1, f"{w}.{k}".lstrip(".") if isinstance(x, dict) else f"{w}[{k}]"))


def parse_config_bytes(raw: bytes, name: str) -> dict:
    """The TOML document in `raw` (from file `name`) as a dict. ConfigError (one line, naming the file)
    for anything that is not a UTF-8 TOML document of sane size and nesting: UTF-16 (a BOM or NUL
    bytes), other non-UTF-8 bytes, more than MAX_CONFIG_BYTES, nesting beyond MAX_DEPTH, invalid TOML."""
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"config {name}: {len(raw)} bytes, more than {MAX_CONFIG_BYTES} (not a configuration)")
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")) or b"\x00" in raw:
        raise ConfigError(f"config {name}: looks like UTF-16 or binary (BOM or NUL bytes); save it as UTF-8 text")
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]                                     # a UTF-8 BOM: harmless, drop it
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise ConfigError(f"config {name}: not UTF-8 (byte 0x{raw[e.start]:02x} on line {line}); "
                          "TOML files are UTF-8") from None
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config {name}: not valid TOML: {e}") from None
    except RecursionError:
        raise ConfigError(f"config {name}: nested deeper than {MAX_DEPTH} levels") from None
    _depth(d, MAX_DEPTH, name)
    return d


def load_config(path: str | Path, overlay: bool = True) -> DaemonConfig:
    """The validated configuration in file `path`, with the parameter overlay (`daemon.params`,
    ``params.state_file``) applied when `overlay` and the state file exists. Every error is a one-line
    ConfigError (rtd: exit 2); an overlay that no longer validates with the file names
    ``params.state_file`` and the key."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as e:
        raise ConfigError(f"config {p}: {e.strerror or e}") from None
    except ValueError as e:                               # e.g. a NUL byte in the path
        raise ConfigError(f"config {p}: {e}") from None
    d = parse_config_bytes(raw, str(p))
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


# ---- the settings table: every key of rtd.toml, the reference in docs/daemon.md ---------------------------
# One line per key: (dotted key, type, default, allowed, meaning). config_from_dict checks every key and the
# type of every value against it first (RTD_SETTINGS.check); ranges and cross-key rules stay in the sections'
# validate() and below, and tests/unit/test_settings_tables.py holds them to the `allowed` column.
from runtime.settings import REQUIRED, Computed, S, SettingsTable, rows_under  # noqa: E402
from tracking.settings import BOUNDARY_ROWS, ESTIMATOR_ROWS, GAIN_TABLES, REFERENCE_ROWS  # noqa: E402

RTD_SETTINGS = SettingsTable("rtd", [
    S("vehicle", "string", "odin", "a built-in name or a file", "vehicle parameter file (nominal model); relative paths are relative to the config file"),
    S("output", "string | string[]", "mavlink", "`\"mavlink\"`, `\"can\"`, `\"both\"`, `\"rc_override\"`, `\"rc_override+can\"`, or a list of kinds", "where thruster commands go (see *Outputs*): `\"both\"` = mavlink + can, or a list such as `[\"rc_override\", \"can\"]`; mavlink and rc_override together are refused (both would drive the vehicle link)"),
    S("links", "table", {}, "", "the MAVLink links and our identity"),
    S("links.vehicle", "string", "udpout:127.0.0.1:14560", "a link URL", "ODOMETRY in, commands out: `udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcp:HOST:PORT`, `/dev/ttyX[,BAUD]`"),
    S("links.gcs", "string", "", "a link URL, not links.vehicle", "ground-station link (telemetry, STATUSTEXT, arm/disarm); `\"\"` = none (telemetry then goes on the vehicle link)"),
    S("links.baud", "integer", 115200, "> 0", "serial baud when the URL has no `,BAUD`"),
    S("links.source_system", "integer", 1, "1..255", "our MAVLink system id"),
    S("links.source_component", "integer", 191, "1..255", "our MAVLink component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER)"),
    S("links.odometry_system", "integer", 0, "0..255", "accept ODOMETRY only from this system id (0 = any)"),
    S("links.client_timeout_s", "number", 10.0, ">= 0", "a `udpin` peer that sent no valid frame for this long is no longer served (0 = never expire)"),
    S("links.max_gcs_clients", "integer", 8, "1..1000", "a `udpin` GCS link serves at most this many peers; a new one replaces the peer silent for longest (`clients_dropped`)"),
    S("links.vehicle_peer", "string", "", "`\"HOST:PORT\"`, udpin vehicle link only", "the one peer a `udpin` vehicle link accepts; `\"\"` = locked to the first peer that sends a valid frame (released after `client_timeout_s` of its silence). Others: dropped unparsed, counted (`peer_rejected`)"),
    S("links.open_retry_s", "number", 30.0, "[0, 86400] s", "a link that cannot be opened at start (no such device yet, connection refused, address not available) is retried every second this long, then rtd exits 3 (see *Faults and exits*)"),
    S("signing", "table", {}, "", "MAVLink 2 signing (see *Security*)"),
    S("signing.key_file", "string", "", "", "MAVLink 2 signing key: a file of 64 hex characters or a passphrase; relative to the config file; `\"\"` = no signing (rtd warns at start and in `--check`); required when any other signing key is set"),
    S("signing.allow_unsigned", "string[]", [], "MAVLink message names", "message names accepted unsigned (e.g. `[\"HEARTBEAT\", \"RADIO_STATUS\"]`); never COMMAND_LONG, COMMAND_INT, PARAM_SET, SETUP_SIGNING, ODOMETRY. An unsigned sender is never a served client"),
    S("signing.vehicle_link", "boolean", False, "", "also sign and require signatures on the vehicle link (the GCS link is always signed with a key)"),
    S("signing.state_file", "string", "", "a file in a writable directory", "replay-protection state (stream timestamps, our timestamp), saved atomically <= 1/s and before acting on a command; `\"\"` = `<key_file>.state.json`"),
    S("loop", "table", {}, "", "the control loop"),
    S("loop.rate_hz", "number", 100.0, "[1, 2000], >= the BLF law's minimum", "control rate, Hz (at least the BLF law's minimum rate for its gains and boundaries: docs/control-law.md, *Rates*; the refusal names that minimum and the final band that would pass at this rate)"),
    S("loop.rate_rule", "string", "refuse", ("refuse", "widen"), "`loop.rate_hz` below the BLF law's minimum for the final band: `refuse` it (exit 2, naming the minimum rate and the band that would pass); `widen` the final band (`boundaries.rho_inf1`, `rho_inf2`) to the narrowest with `h |lambda_f| <= 1` (no alternation of the held command), said by `rtd --check` and the `band_widened` event: the funnels rtd keeps (and rtctl shows) are then the widened ones. Refuse by default: the configured band is the guarantee asked for"),
    S("loop.clock", "string", "wall", CLOCKS, "`\"wall\"` or `\"lockstep\"` (see *Clocks*)"),
    S("loop.codec", "string", "lean", CODECS, "`\"lean\"`: ODOMETRY in and the commands out by `wire/fastlink.py` on unsigned links (see *Hot path*); `\"pymavlink\"`: pymavlink for every frame (the code path before issue 13, for `rt-sitl bench`'s before figures). The bytes on the wire are the same either way"),
    S("loop.law_impl", "string", "float", LAW_IMPLS, "the BLF law as plain floats (`tracking/blf_float.py`) or `\"reference\"`, the numpy formulation (`tracking/blf.py`; equal to 1e-9, slower: the bench's before)"),
    S("safety", "table", {}, "", "odometry checks, fail-safe and the guarantee monitor"),
    S("safety.freshness_timeout_s", "number", 0.2, "(0, 5] s, >= 1/loop.rate_hz", "odometry older than this (wall time since receipt, backlog-corrected: see *Input and freshness*) is stale: fail-safe"),
    S("safety.max_time_jump_s", "number", 1.0, "> 0", "an ODOMETRY `time_usec` further ahead than this of the last accepted one is rejected (`time`); with `loop.clock = \"wall\"` the wall time since that one was received is added (a source that was silent for 5 s may jump 5 s)"),
    S("safety.recovery_s", "number", 1.0, "> 0", "odometry healthy this long without interruption (and armed) before the law runs again"),
    S("safety.max_speed_m_s", "number", 3.0, "> 0", "plausibility limit on \\|(u,v,w)\\|, m/s"),
    S("safety.max_rate_rad_s", "number", 3.0, "> 0", "plausibility limit on \\|(p,q,r)\\|, rad/s"),
    S("safety.max_position_m", "number", 10000.0, "> 0", "plausibility limit on \\|(x,y,z)\\|, m"),
    S("safety.quaternion_tolerance", "number", 0.01, "> 0", "accepted \\| \\|q\\| - 1 \\|"),
    S("safety.frame_ids", "integer[]", [1, 20], "not empty, 0..255 each", "accepted ODOMETRY frame_id (LOCAL_NED, LOCAL_FRD)"),
    S("safety.child_frame_ids", "integer[]", [12], "not empty, 0..255 each", "accepted child_frame_id (BODY_FRD)"),
    S("safety.breach_policy", "string", "neutral", BREACH_POLICIES, "the guarantee is lost (distance beyond the outer radius or yaw beyond its funnel for `breach_grace_s`, or the divergence guard): `\"neutral\"` fail-safe until disarm + arm, `\"hold\"` keep controlling (announced), `\"disarm\"` (see *When the guarantee is lost*)"),
    S("safety.breach_grace_s", "number", 0.5, "[0, 10] s", "how long outside a funnel before the policy applies"),
    S("safety.breach_recovery_outside_s", "number", 5.0, "(0, 600] s", "time outside the funnels since the vehicle was last inside, summed over fail-safe recoveries in one arm episode, that also applies the policy: a vehicle that keeps tripping and recovering outside is stopped, not restarted forever"),
    S("safety.breach_original_s", "number", 60.0, "(0, 600] s", "with `boundaries.restart`: outside the *original* funnels this long without interruption while a restarted funnel holds the error applies the policy (telemetry `recovery` = 3): a recovery that does not return is a lost guarantee. 60 s is above the derived bound (R2) for ODIN's pushes up to 1.5 m/s even at the default `restart_lambda` (~45 s)"),
    S("safety.divergence_window_s", "number", 2.0, "[0.1, 60] s", "divergence guard window"),
    S("safety.divergence_growth_m", "number", 1.0, "> 0", "distance growth over the window that, with that saturation, fires the guard (0.3 m also fired on the paper scenario with ODIN's own model while it caught up after a 1 s fail-safe: too tight as a default)"),
    S("safety.divergence_saturation", "number", 0.9, "(0, 1]", "fraction of the window's ticks with the allocation saturated"),
    S("safety.insane_trip_count", "integer", 1, "1..1000", "this many insane ODOMETRY received within `insane_window_s` trip the fail-safe at the next tick, even when a sane one arrived after them (see *Faults and exits*)"),
    S("safety.insane_window_s", "number", 1.0, "(0, 60] s", "the window of `insane_trip_count`"),
    S("safety.time_base_confirm", "integer", 5, "2..100", "self-consistent messages in a row that confirm a new time base (a changed `reset_counter`, or a time jump)"),
    S("arming", "table", {}, "", "arming"),
    S("arming.auto_arm", "boolean", False, "", "arm once, by itself, on healthy odometry (SITL); never re-arms after a disarm"),
    S("arming.arm_healthy_s", "number", 1.0, ">= 0", "odometry healthy this long before an arm is accepted, s"),
    S("arming.failsafe_disarms", "boolean", False, "", "a fail-safe also disarms, so an operator must arm again"),
    S("arming.check_funnel", "boolean", True, "", "refuse an arm (also a forced one, also auto-arm) while the error at the start of the mission is outside the shell (beyond the outer radius, or inside the inner sphere: the law's feasibility condition) or the yaw funnel; the refusal says by how much"),
    S("odometry", "table", {}, "", "where the vehicle state comes from"),
    S("odometry.source", "string", "odometry", SOURCES, "`\"odometry\"`: ODOMETRY (#331) as sent (PX4, bridges, the SITL); `\"ardupilot\"`: ATTITUDE_QUATERNION (#31) + LOCAL_POSITION_NED (#32) requested from the autopilot and joined (needs `loop.clock = \"wall\"`; see *ArduPilot*)"),
    S("odometry.join_tolerance_ms", "integer", 5, "0..100, at most half the stream period", "ardupilot: a #31 and a #32 sample pair when their `time_boot_ms` differ by at most this"),
    S("odometry.stream_rate_hz", "number", 0.0, "[0, 200]", "ardupilot: rate asked with MAV_CMD_SET_MESSAGE_INTERVAL; 0 = `loop.rate_hz` capped at 200 (ArduPilot's cap)"),
    S("odometry.streams", "string", "joined", STREAMS, "`\"joined\"`: one ODOMETRY (#331) per sample (or the ArduPilot pair); `\"split\"`: attitude and rates from ATTITUDE_QUATERNION (#31, the tick's stream), position and body velocity from ODOMETRY with `q[0]` = NaN, each judged and fresh on its own (needs `estimator.enabled`, `odometry.source = \"odometry\"`; see *Split streams*)"),
    S("odometry.rate_hz", "number", 0.0, "[0, 1000] Hz; with `[estimator]`: at least the minimum for the band", "the declared rate position samples come at (a DVL: 5-10 Hz) (split: the position stream's; joined: the one stream's), for the position-outage allowance (see *Position outage*); 0 = unknown: `odometry.stream_rate_hz` with the ardupilot source, else `loop.rate_hz`; required (> 0) with `streams = \"split\"`; with `[estimator] enabled` a rate below the minimum for the final band's margin is refused, without it a rate below `loop.rate_hz` is the law's feedback rate and must pass the control-rate check (docs/control-law.md, *Rates*)"),
    S("odometry.attitude_rate_hz", "number", 0.0, "[0, 2000], with `[estimator]`: at least the minimum for rho_inf2", "declared rate of the attitude samples (an AHRS), Hz, checked against the yaw margin with `[estimator] enabled`; 0 = they come with the position samples (`odometry.rate_hz`); with `streams = \"split\"` 0 = unknown: the attitude stream at `loop.rate_hz`"),
    S("odometry.latency_s", "number", 0.0, "[0, 10] s", "the odometry's latency (measurement to delivery), s; 0 = unknown: no check. Above the limit the gains, boundaries and `estimator.model_uncertainty` (or `estimator.effectiveness_residual` with the online effectiveness estimate) tolerate, rtd refuses to start naming the limit (docs/control-law.md \"Latency\"); at most `estimator.history_s` with `[estimator]`, and 0.1 s (the validated range) with its prediction. With `[estimator]` each sample is placed this much before its arrival (lockstep: the law's now is the sample's time plus this) and the position-outage rule counts it in the age (see *Position outage*)"),
    S("odometry.restream_after_s", "number", 0.5, "[0.05, 10] s", "ardupilot: a stream silent this long is requested again (at most once a second)"),
    S("rc_override", "table", {}, "", "the RC-override output (only with `output` containing `rc_override`; needs `loop.clock = \"wall\"`)"),
    S("rc_override.channels", "integer[]", REQUIRED, "1..16 each, distinct, one per thruster", "RC channel of each thruster, e.g. `[9, 10, 11, 12, 13, 14, 15, 16]`"),
    S("rc_override.servo_outputs", "integer[]", Computed("`[1, ..., n]`"), "1..32 each, distinct, one per thruster", "the autopilot output (`SERVOn`) each thruster is wired to; its `SERVOn_FUNCTION` must be `50 + channel` (RCIN passthrough)"),
    S("rc_override.system_id", "integer", 255, "1..255", "the system id the overrides are sent from: must equal the autopilot's `MAV_GCS_SYSID` (older: `SYSID_MYGCS`)"),
    S("rc_override.verify_params", "boolean", True, "", "read `SERVOn_FUNCTION` and `MAV_GCS_SYSID` over the parameter protocol and refuse an arm until they are right"),
    S("rc_override.heartbeat_timeout_s", "number", 3.0, "[0.5, 30] s", "the autopilot's HEARTBEAT older than this: not heard (fail-safe `fault` 11)"),
    S("rc_override.backup_file", "string", "rtd-autopilot-params.json", "not empty", "where `rtd --setup-autopilot` records the old values (relative: next to the config file)"),
    S("telemetry", "table", {}, "", "telemetry to the ground station"),
    S("telemetry.rate_hz", "number", 10.0, "(0, 100]", "DEBUG_FLOAT_ARRAY + NAMED_VALUE_FLOAT + ACTUATOR_OUTPUT_STATUS rate (wall time)"),
    S("telemetry.heartbeat_hz", "number", 1.0, "(0, 10]", "HEARTBEAT rate on every link"),
    S("telemetry.named_value_float", "boolean", True, "", "also send the named fields as NAMED_VALUE_FLOAT (one small message per named field and period: the NAMED_VALUE_FLOAT column of the telemetry tables)"),
    S("telemetry.on_vehicle_link", "boolean", False, "", "also send telemetry on the vehicle link (for an autopilot that routes it)"),
    S("telemetry.statustext_on_vehicle_link", "boolean", False, "", "also send STATUSTEXT on the vehicle link (without a GCS link the vehicle link carries them anyway)"),
    S("telemetry.statustext_rate_hz", "number", 5.0, "(0, 100]", "STATUSTEXT token bucket: texts per second; a text without a token is dropped, counted (`statustext.dropped`), the event log keeps it"),
    S("telemetry.statustext_burst", "integer", 10, "1..1000", "STATUSTEXT token bucket: at most this many at once"),
    S("log", "table", {}, "", "logs"),
    S("log.path", "string", "", "`\"\"` or a path ending in `.npz`", "per-tick log (`daemon.record` schema, `.npz`); `\"\"` = off"),
    S("log.segment_rows", "integer", 0, "0 or >= 1000", "`0`: one file written at exit; `N`: `<stem>-NNNN.npz` every N rows, written by a thread"),
    S("log.format", "string", "kv", ("kv", "json"), "event lines as `key=value` or JSON"),
    S("log.level", "string", "info", ("debug", "info", "warning", "error"), "the least severe event level written"),
    S("log.tlog", "boolean", False, "needs log.path", "MAVLink telemetry log `<stem of log.path>.tlog` next to the per-tick log (see *Telemetry log*)"),
    S("log.tlog_max_mb", "number", 0.0, ">= 0", "`0`: one file; `> 0`: segments `<stem>-NNNN.tlog`, a new one at this size, MB"),
    S("log.tlog_max_s", "number", 0.0, ">= 0", "`0`: no time rotation; `> 0`: a new `.tlog` segment after this long, s"),
    S("params", "table", {}, "", "the parameter protocol"),
    S("params.state_file", "string", "", "", "where accepted PARAM_SETs persist (see *Parameters*); `\"\"` = `<config stem>.params.json` next to the config file; relative paths are relative to the config file"),
    S("controller", "table", {}, "", "the control law and its gains"),
    S("controller.type", "string", "blf", ("blf", "a", "b"), "the law: the BLF law, or comparison A / B (docs/comparisons.md)"),
    S("controller.failed_thrusters", "integer[]", [], "thruster numbers 1..n", "thrusters (1-based) known dead at start: dropped from the allocation, which re-solves on the rest (refused when those cannot produce every controlled axis)"),
    *[r for law, text, rows in GAIN_TABLES
      for r in [S(f"controller.{law}", "table", {}, "", text), *rows_under(f"controller.{law}", rows)]],
    S("boundaries", "table", {}, "", "the prescribed boundaries (Table I defaults; docs/control-law.md)"),
    *rows_under("boundaries", BOUNDARY_ROWS),
    S("estimator", "table", {}, "", "the odometry estimate the law runs on (docs/control-law.md, \"Noisy and slow odometry\"); off by default"),
    *rows_under("estimator", ESTIMATOR_ROWS),
    S("estimator.max_position_uncertainty_m", "number", 0.0, ">= 0", "rtd only: with the estimator on, the position is lost (fail-safe, `fault` 2) when the 3-sigma uncertainty `3 sqrt(P_00)` of the estimate, grown since the last position sample, exceeds this, m; cleared by the next sample. `0` = the final outer radius `rho_inf1` (0.5 m with Table I). Above the final shell's margin `rho_inf1 - sqrt((rho_inf1^2 + eps_1b)/2)` (0.088 m with Table I) and below this the guarantee is not assured: a warning, the law flies on the dead-reckoned estimate. Refused when the figures let 3 sigma pass the margin within two position-sample intervals (see *Position outage*)"),
    S("reference", "table", REQUIRED, "", "the reference, the same table as a scenario's `[reference]`"),
    *rows_under("reference", REFERENCE_ROWS),
    S("can", "table", {}, "only with output `\"can\"` / `\"both\"`", "the CAN output (see *Outputs*, docs/can.md)"),
    S("can.interface", "string", "socketcan", "a python-can interface", "python-can interface: `\"socketcan\"` (native CAN, gs_usb; `channel = \"can0\"`, `\"vcan0\"`), `\"slcan\"` (serial-line adapters, the SITL's emulation), any other of python-can's"),
    S("can.channel", "string", REQUIRED, "not empty", "`\"can0\"` / `\"vcan0\"` (socketcan), `\"/dev/ttyACM0\"` or `\"socket://127.0.0.1:PORT\"` (slcan)"),
    S("can.bitrate", "integer", Computed("python-can's"), "10000..8000000", "bus bitrate, e.g. `1000000` (socketcan: set with `ip link`, not here)"),
    S("can.sleep_after_open", "number", Computed("python-can's (2 s)"), ">= 0, slcan only", "slcan only: wait after opening (use `0` for `socket://`), s"),
    S("can.tty_baudrate", "integer", Computed("python-can's (115200)"), "1..100000000, slcan only", "slcan only: serial baud"),
    S("can.bus_options", "table", {}, "any can.Bus arguments", "any further `can.Bus(...)` arguments, as they are: **not validated** (python-can ignores unknown keyword arguments, so a typo here passes silently; check the `can_open` event)", open=True),
    S("can.node_id", "integer", 10, "1..127", "rtd's DroneCAN node id: source of RawCommand and NodeStatus"),
    S("can.priority", "integer", 8, "0..31", "RawCommand transfer priority (0 highest)"),
    S("can.esc_indices", "integer[]", Computed("`[0, 1, ..., n-1]`"), "distinct, 0..19 each, one per thruster", "ESC index (RawCommand `cmd[]` slot, esc.Status `esc_index`) of each thruster"),
    S("can.status_timeout_s", "number", 0.5, "> 0", "an ESC whose last esc.Status is older is flagged stale, s"),
    S("can.silence_timeout_s", "number", Computed("`can.status_timeout_s`"), ">= 0", "no esc.Status from any ESC for this long (once one was heard on the bus now open) is a lost CAN link ([can.md](can.md), \"Link loss\"); `0`: not judged (ESCs that send no Status)"),
    S("can.error_hold_s", "number", 2.0, ">= 0", "an ESC whose `error_count` rose stays flagged this long, s"),
    S("can.failsafe_on_link_loss", "boolean", False, "", "with `output = \"both\"`: adapter/bus gone = fail-safe (neutral on MAVLink too) until it is back and odometry healthy for `recovery_s`. With `output = \"can\"` a lost link is **always** a fail-safe (nothing reaches the ESCs), whatever this flag says"),
    S("can.reopen_interval_s", "number", 1.0, "> 0", "a lost bus is reopened (in a helper thread) at most this often, s"),
    S("mission", "table", {}, "", "run-time references: missions, guided targets, hold (see [operating.md](operating.md#mission-keys))"),
    S("mission.speed_m_s", "number", 0.2, "> 0, <= max_speed_m_s", "mission cruise speed until a DO_CHANGE_SPEED, m/s"),
    S("mission.max_speed_m_s", "number", 0.5, "> 0", "DO_CHANGE_SPEED above this is refused (INVALID_PARAM2), m/s"),
    S("mission.guided_speed_m_s", "number", 0.2, "> 0, <= max_speed_m_s", "speed to a guided target, m/s"),
    S("mission.turn_radius_m", "number", 1.0, ">= 0", "arcs joining the legs of a mission, m"),
    S("mission.max_accel_m_s2", "number", 0.1, "> 0", "flyability: `speed^2 / turn_radius` above is refused (MAV_MISSION_INVALID), m/s^2"),
    S("mission.ramp_s", "number", 4.0, "> 0", "smoothstep speed ramp at the start and end of every run, s"),
    S("mission.yaw_rate_max_rad_s", "number", 0.3, "> 0", "flyability: yaw turns at rest and on arcs (`speed / turn_radius`) stay below, rad/s"),
    S("mission.blend_s", "number", 5.0, "> 0", "duration of the C^2 join from the running reference onto a new one, s"),
    S("mission.restart_margin_m", "number", 0.5, ">= 0", "restarted shell: `max(rho_1(t_s), error) + margin`, at most `rho_01`, m"),
    S("mission.restart_margin_rad", "number", 0.2, ">= 0", "restarted yaw funnel: `max(rho_2(t_s), error) + margin`, at most `rho_02`, rad"),
    S("mission.max_items", "integer", 100, "1..65535", "more items: MAV_MISSION_NO_SPACE"),
    S("mission.max_distance_m", "number", 200.0, "> 0", "\\|x\\|, \\|y\\|, \\|z\\| limit of every point (INVALID_PARAM5_X / 6_Y / 7), m"),
    S("mission.item_timeout_s", "number", 1.5, "> 0", "upload: a missing item is asked again after this, s"),
    S("mission.max_retries", "integer", 5, "0..100", "upload: so many times, then the transfer is cancelled (MISSION_ACK OPERATION_CANCELLED)"),
    S("mission.int_xy_scale", "number", 1e4, "> 0", "MISSION_ITEM_INT x, y per metre in local frames (1e4: the spec; 1e7: MAVProxy, ArduPilot)"),
    S("mission.progress_hz", "number", 1.0, "> 0", "MISSION_CURRENT and `wp_dist` / `mis_prog` rate"),
    S("mission.feasibility", "string", "retime", ("retime", "refuse", "off"), "a route beyond the vehicle's limits "
      "(tracking.feasibility, the line `rtd --check` prints): `retime` flies it slower and says so (STATUSTEXT "
      "`mission re-timed: ...`), `refuse` answers MAV_MISSION_INVALID with the same reason, `off` does not judge; "
      "re-time by default: a ground station's planner does not know the vehicle"),
], sections={"links": LinksConfig, "loop": LoopConfig, "safety": SafetyConfig, "arming": ArmingConfig,
    "telemetry": TelemetryConfig, "log": LogConfig, "params": ParamsConfig, "signing": SigningConfig,
    "odometry": OdometryConfig, "rc_override": RcOverrideConfig, "boundaries": Boundaries, "estimator": RtdEstimatorSpec,
    "mission": MissionConfig}, doc="docs/daemon.md")


if __name__ == "__main__":       # python -m daemon.config --doc: the settings table of docs/daemon.md
    import sys
    from runtime.settings import doc_main
    sys.exit(doc_main(RTD_SETTINGS, sys.argv[1:], "daemon.config"))
