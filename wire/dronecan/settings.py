"""The ``[can]`` table of the daemon configuration (docs/daemon.md, docs/can.md), validated into `CanSettings`.

Imports python-can (for the list of interface names) but not dronecan, and opens nothing: ``rtd --check``
uses it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .codec import PRIORITY_HIGH, can_module, check_esc_indices

#: the daemon's poll() budget per call (one call per loop iteration, after the tick's commands went out):
#: a burst of queued esc.Status frames is spread over several periods instead of delaying the next tick
POLL_BUDGET_S = 0.003

#: python-can ``can.Bus`` arguments that may be given directly in ``[can]``
BUS_KEYS = ("interface", "channel", "bitrate", "sleep_after_open", "tty_baudrate")


@dataclass(frozen=True)
class CanSettings:
    """The validated ``[can]`` table of the daemon configuration (docs/daemon.md)."""

    bus_kwargs: dict = field(default_factory=dict)   # handed to can.Bus(**bus_kwargs)
    node_id: int = 10
    priority: int = PRIORITY_HIGH
    esc_indices: tuple = ()
    status_timeout_s: float = 0.5
    error_hold_s: float = 2.0
    failsafe_on_link_loss: bool = False
    reopen_interval_s: float = 1.0
    silence_timeout_s: float = 0.5      # all ESCs silent this long (once heard) = link lost; 0 = not judged

    @property
    def silence_timeout(self):
        """The device's ``silence_timeout_s`` argument: None when not judged."""
        return self.silence_timeout_s if self.silence_timeout_s > 0 else None


CAN_KEYS = BUS_KEYS + ("bus_options", "node_id", "priority", "esc_indices", "status_timeout_s", "error_hold_s",
                       "failsafe_on_link_loss", "reopen_interval_s", "silence_timeout_s")


def _config_error(msg: str):
    from vehicle.params import ConfigError  # noqa: PLC0415  (daemon-side only)

    return ConfigError(msg)


def _int_key(table: dict, key: str, default: int, lo: int, hi: int) -> int:
    v = table.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int):
        raise _config_error(f"can.{key}: expected an integer, got {v!r}")
    if not lo <= v <= hi:
        raise _config_error(f"can.{key}: must be in {lo}..{hi}, got {v}")
    return int(v)


def _float_key(table: dict, key: str, default: float, lo: float, strict: bool = False) -> float:
    v = table.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _config_error(f"can.{key}: expected a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v) or v < lo or (strict and v == lo):
        raise _config_error(f"can.{key}: must be a finite number {'>' if strict else '>='} {lo:g}, got {v!r}")
    return v


def parse_can_table(table: dict, n_thrusters: int) -> CanSettings:
    """Validate the raw ``[can]`` table; raises ``ConfigError`` naming ``can.<key>``.

    Imports python-can (~0.1 s, for the list of interface names) but not
    dronecan, and opens nothing: ``rtd --check`` uses it.
    """
    if not isinstance(table, dict):
        raise _config_error("can: expected a table")
    for k in table:
        if k not in CAN_KEYS:
            raise _config_error(f"can.{k}: unknown key (known: {', '.join(CAN_KEYS)})")
    interface = table.get("interface", "socketcan")
    if not isinstance(interface, str) or not interface:
        raise _config_error(f"can.interface: expected a python-can interface name, got {interface!r}")
    try:
        valid = sorted(can_module().VALID_INTERFACES)
    except ImportError as exc:
        raise _config_error(f"can.interface: python-can is not installed ({exc})") from None
    if interface not in valid:
        raise _config_error(f"can.interface: unknown python-can interface {interface!r} "
                            f"(e.g. socketcan, slcan, virtual; all: {', '.join(valid)})")
    if "channel" not in table:
        raise _config_error('can.channel: missing (e.g. "can0", "vcan0", "/dev/ttyACM0", "socket://127.0.0.1:PORT")')
    channel = table["channel"]
    if not isinstance(channel, str) or not channel.strip():
        raise _config_error(f"can.channel: expected a non-empty string, got {channel!r}")
    bus_kwargs: dict = {"interface": interface, "channel": channel}
    if "bitrate" in table:
        bus_kwargs["bitrate"] = _int_key(table, "bitrate", 1000000, 10000, 8000000)
    for key in ("sleep_after_open", "tty_baudrate"):
        if key in table:
            if interface != "slcan":
                raise _config_error(f'can.{key}: only for interface = "slcan"')
            bus_kwargs[key] = (_float_key(table, key, 0.0, 0.0) if key == "sleep_after_open"
                               else _int_key(table, key, 115200, 1, 100000000))
    opts = table.get("bus_options", {})
    if not isinstance(opts, dict):
        raise _config_error("can.bus_options: expected a table of extra can.Bus arguments")
    for k, v in opts.items():
        if k in bus_kwargs or k in BUS_KEYS:
            raise _config_error(f"can.bus_options.{k}: give it as can.{k}")
        bus_kwargs[k] = v
    node_id = _int_key(table, "node_id", 10, 1, 127)
    priority = _int_key(table, "priority", PRIORITY_HIGH, 0, 31)
    esc = table.get("esc_indices", list(range(n_thrusters)))
    if not isinstance(esc, list) or any(isinstance(e, bool) or not isinstance(e, int) for e in esc):
        raise _config_error(f"can.esc_indices: expected a list of integers, got {esc!r}")
    if len(esc) != n_thrusters:
        raise _config_error(f"can.esc_indices: need one ESC index per thruster ({n_thrusters}), got {len(esc)}")
    try:
        esc = check_esc_indices(esc)
    except ValueError as exc:
        raise _config_error(f"can.esc_indices: {exc}") from None
    fs = table.get("failsafe_on_link_loss", False)
    if not isinstance(fs, bool):
        raise _config_error(f"can.failsafe_on_link_loss: expected true or false, got {fs!r}")
    status_timeout_s = _float_key(table, "status_timeout_s", 0.5, 0.0, strict=True)
    return CanSettings(
        bus_kwargs=bus_kwargs,
        node_id=node_id,
        priority=priority,
        esc_indices=tuple(esc),
        status_timeout_s=status_timeout_s,
        error_hold_s=_float_key(table, "error_hold_s", 2.0, 0.0),
        failsafe_on_link_loss=fs,
        reopen_interval_s=_float_key(table, "reopen_interval_s", 1.0, 0.0, strict=True),
        silence_timeout_s=_float_key(table, "silence_timeout_s", status_timeout_s, 0.0),
    )

