"""Opens what a `Daemon` runs on from its configuration: the MAVLink links and the thruster outputs.

Errors are `ConfigError`s naming the key (``links.vehicle: cannot open: ...``); whatever was opened before
the error is closed again. A link that cannot be opened (no such device yet, connection refused, address
not available) raises `LinkUnavailable`, a `ConfigError` that `daemon.main` retries instead of exiting 2. `Daemon.from_config(cfg)` uses these; tests pass their own links and outputs.
"""
from __future__ import annotations

from vehicle.params import ConfigError

from daemon.config import DaemonConfig
from daemon.link_set import LinkSet
from daemon.ardupilot import AutopilotSession
from daemon.outputs import RcOverrideOutput, build_outputs, pwm_curve_for
from wire.mavlink import Link, LinkError, open_link as open_url
from wire.signing import SigningState, SigningStore

#: signing link ids of rtd's own frames (the spec's per-channel id)
SIGNING_LINK_IDS = {"vehicle": 2, "gcs": 1}


class LinkUnavailable(ConfigError):
    """A configured link could not be opened now (the URL itself is valid: the device may come later)."""

    def __init__(self, key: str, reason: str):
        self.key, self.reason = key, reason
        super().__init__(f"links.{key}: cannot open: {reason}")


def open_link(cfg: DaemonConfig, key: str, store: SigningStore | None = None) -> Link:
    """links.<key> with its options: the GCS link bounded to links.max_gcs_clients, a udpin vehicle link
    locked to one peer (links.vehicle_peer or the first), signing (GCS always, vehicle with
    signing.vehicle_link) when signing.key_file is set."""
    L = cfg.links
    opts: dict = {"dialect": "ardupilotmega" if key == "vehicle" and cfg.ardupilot else "common"}
    if key == "gcs":
        opts["max_clients"] = L.max_gcs_clients
    elif key == "vehicle" and L.vehicle.startswith(("udpin:", "udp:")):
        opts.update(lock_peer=True, peer=L.vehicle_peer)
    if store is not None and (key == "gcs" or cfg.signing.vehicle_link):
        opts["signing"] = store.add(key, SigningState(cfg.signing_key, SIGNING_LINK_IDS[key],
                                                      cfg.signing.allow_unsigned))
    try:
        lk = open_url(getattr(L, key), key, L.source_system, L.source_component, L.client_timeout_s, L.baud,
                      **opts)
    except LinkError as e:
        raise LinkUnavailable(key, str(e)) from None
    lk.lean_codec = cfg.loop.codec == "lean"
    return lk


def open_links(cfg: DaemonConfig) -> LinkSet:
    store = SigningStore(cfg.signing.state_path) if cfg.signing_key is not None else None
    vlink = open_link(cfg, "vehicle", store)
    glink = None
    if cfg.links.gcs:
        try:
            glink = open_link(cfg, "gcs", store)
        except ConfigError:
            vlink.close()
            raise
    T = cfg.telemetry
    ls = LinkSet(vlink, glink, T.on_vehicle_link, statustext_on_vehicle=T.statustext_on_vehicle_link,
                 statustext_rate_hz=T.statustext_rate_hz, statustext_burst=T.statustext_burst)
    ls.signing_store = store
    return ls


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
