"""Opens what a `Daemon` runs on from its configuration: the MAVLink links and the thruster outputs.

Errors are `ConfigError`s naming the key (``links.vehicle: cannot open: ...``); whatever was opened before
the error is closed again. `Daemon.from_config(cfg)` uses these; tests pass their own links and outputs.
"""
from __future__ import annotations

from vehicle.params import ConfigError

from daemon.config import DaemonConfig
from daemon.link_set import LinkSet
from daemon.ardupilot import AutopilotSession
from daemon.outputs import RcOverrideOutput, build_outputs, pwm_curve_for
from wire.mavlink import Link, LinkError


def open_link(cfg: DaemonConfig, key: str) -> Link:
    L = cfg.links
    dialect = "ardupilotmega" if key == "vehicle" and cfg.ardupilot else "common"
    try:
        return Link(getattr(L, key), key, L.source_system, L.source_component, L.client_timeout_s, L.baud,
                    dialect=dialect)
    except LinkError as e:
        raise ConfigError(f"links.{key}: cannot open: {e}") from None


def open_links(cfg: DaemonConfig) -> LinkSet:
    vlink = open_link(cfg, "vehicle")
    glink = None
    if cfg.links.gcs:
        try:
            glink = open_link(cfg, "gcs")
        except ConfigError:
            vlink.close()
            raise
    return LinkSet(vlink, glink, cfg.telemetry.on_vehicle_link)


def open_outputs(cfg: DaemonConfig, vehicle_link: Link) -> list:
    """The outputs of ``output`` (mavlink: HIL_ACTUATOR_CONTROLS on `vehicle_link`; rc_override:
    RC_CHANNELS_OVERRIDE on `vehicle_link`, with its autopilot session; can: DroneCAN)."""
    return build_outputs(cfg.outputs, vehicle_link, cfg.lockstep, cfg.can_settings, cfg.vehicle.thrusters.count,
                         rc_override=lambda: make_rc_output(cfg, vehicle_link))


def make_rc_output(cfg: DaemonConfig, vehicle_link: Link, session=None) -> RcOverrideOutput:
    """The RC-override output of `cfg` on `vehicle_link` (a new AutopilotSession unless given)."""
    session = session or AutopilotSession.from_config(cfg, vehicle_link)
    th = cfg.vehicle.thrusters
    curve, name = pwm_curve_for(cfg.vehicle)
    out = RcOverrideOutput(vehicle_link, session, cfg.rc_override.channels, cfg.rc_override.system_id,
                           cfg.links.source_component, th.max_forward_n, th.max_reverse_n, curve)
    out.curve_name = name
    return out
