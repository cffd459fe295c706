"""Opens what a `Daemon` runs on from its configuration: the MAVLink links and the thruster outputs.

Errors are `ConfigError`s naming the key (``links.vehicle: cannot open: ...``); whatever was opened before
the error is closed again. A link that cannot be opened (no such device yet, connection refused, address
not available) raises `LinkUnavailable`, a `ConfigError` that `daemon.main` retries instead of exiting 2. `Daemon.from_config(cfg)` uses these; tests pass their own links and outputs.
"""
from __future__ import annotations

from vehicle.params import ConfigError

from daemon.config import DaemonConfig
from daemon.link_set import LinkSet
from daemon.outputs import build_outputs
from wire.mavlink import Link, LinkError


class LinkUnavailable(ConfigError):
    """A configured link could not be opened now (the URL itself is valid: the device may come later)."""

    def __init__(self, key: str, reason: str):
        self.key, self.reason = key, reason
        super().__init__(f"links.{key}: cannot open: {reason}")


def open_link(cfg: DaemonConfig, key: str) -> Link:
    L = cfg.links
    try:
        return Link(getattr(L, key), key, L.source_system, L.source_component, L.client_timeout_s, L.baud)
    except LinkError as e:
        raise LinkUnavailable(key, str(e)) from None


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
    """The outputs of ``output`` (mavlink: HIL_ACTUATOR_CONTROLS on `vehicle_link`; can: DroneCAN)."""
    return build_outputs(cfg.output, vehicle_link, cfg.lockstep, cfg.can_settings, cfg.vehicle.thrusters.count)
