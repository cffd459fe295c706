"""Thruster command outputs selected by the config's ``output = "mavlink" | "can" | "both"``.

Every output has the same small interface, called from the control thread once per tick:

    send(commands, time_usec, armed) -> bool   # normalised [-1, 1], neutral = zeros
    service(now_s) -> None                      # housekeeping (non-blocking, bounded)
    close() -> None
    counters() -> dict

The MAVLink output sends HIL_ACTUATOR_CONTROLS on the vehicle link. The CAN output is the hook for the
DroneCAN integration: `make_can_output(table, n_thrusters)` calls ``daemon.can_io.make_output(table,
n_thrusters)`` (the raw ``[can]`` table of the config; it validates it and raises ConfigError naming
``can.<key>``) and adapts the returned object (`send_commands(u)`, `tick(now)`, `poll(now)`, `close()`).
Until can_io provides `make_output`, selecting "can" or "both" is a configuration error.
"""
from __future__ import annotations

import math

import numpy as np

from vehicle.params import ConfigError

from .mavlink_io import Link, actuator_controls


class MavlinkOutput:
    name = "mavlink"

    def __init__(self, link: Link, lockstep: bool):
        self.link = link
        self.lockstep = lockstep
        self.sent = 0
        self.failed = 0

    def send(self, commands, time_usec: int, armed: bool) -> bool:
        ok = self.link.send(actuator_controls(time_usec, commands, armed, self.lockstep))
        self.sent += 1
        if not ok:
            self.failed += 1
        return ok

    def service(self, now_s: float) -> None:
        pass

    def close(self) -> None:
        pass

    def counters(self) -> dict:
        return {"sent": self.sent, "failed": self.failed}


class CanOutput:
    """Adapter around the object returned by daemon.can_io.make_output (e.g. DroneCanOutput)."""
    name = "can"

    def __init__(self, dev):
        self.dev = dev
        self.sent = 0
        self.failed = 0

    def send(self, commands, time_usec: int, armed: bool) -> bool:
        try:
            ok = bool(self.dev.send_commands(commands))
        except Exception:    # the bus must never take the loop down
            ok = False
        self.sent += 1
        if not ok:
            self.failed += 1
        return ok

    def service(self, now_s: float) -> None:
        try:
            self.dev.tick()
            self.dev.poll()
        except Exception:
            self.failed += 1

    def close(self) -> None:
        try:
            self.dev.close()
        except Exception:
            pass

    def counters(self) -> dict:
        c = {"sent": self.sent, "failed": self.failed}
        extra = getattr(self.dev, "counters", None)
        if callable(extra):
            try:
                c.update({f"dev_{k}": v for k, v in extra().items()})
            except Exception:
                pass
        return c


def make_can_output(table: dict, n_thrusters: int) -> CanOutput:
    try:
        from . import can_io
    except ImportError as e:
        raise ConfigError(f"output: 'can' needs daemon.can_io ({e})") from None
    factory = getattr(can_io, "make_output", None)
    if factory is None:
        raise ConfigError("output: 'can' is not wired yet (daemon.can_io.make_output(table, n) is missing)")
    return CanOutput(factory(table, n_thrusters))


def build_outputs(kind: str, vehicle_link: Link, lockstep: bool, can_table: dict, n_thrusters: int) -> list:
    outs = []
    if kind in ("mavlink", "both"):
        outs.append(MavlinkOutput(vehicle_link, lockstep))
    if kind in ("can", "both"):
        outs.append(make_can_output(can_table, n_thrusters))
    return outs


def sanitize(commands, n: int) -> np.ndarray:
    """Finite, clipped to [-1, 1]; anything else becomes neutral."""
    c = np.asarray(commands, dtype=float)
    if c.shape != (n,) or not np.all(np.isfinite(c)):
        return np.zeros(n)
    return np.clip(c, -1.0, 1.0)


def is_neutral(commands) -> bool:
    return all(v == 0.0 and not math.isnan(v) for v in commands)
