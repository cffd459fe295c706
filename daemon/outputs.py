"""Thruster command outputs selected by the config's ``output = "mavlink" | "can" | "both"``.

Every output has the same small interface, called from the control thread once per tick:

    send(commands, time_usec, armed) -> bool   # normalised [-1, 1], neutral = zeros
    service(now_s) -> None                      # housekeeping (non-blocking, bounded)
    close() -> None
    counters() -> dict

The MAVLink output sends HIL_ACTUATOR_CONTROLS on the vehicle link. The CAN output sends DroneCAN
RawCommand: `make_can_output(settings, n_thrusters)` calls ``wire.dronecan.make_output(settings, n_thrusters)``
(the ``CanSettings`` parsed once by daemon.config, or a raw ``[can]`` table, which it validates: ConfigError
naming ``can.<key>``) and
adapts the returned `DroneCanOutput` (`send_commands(u)`, `tick()`, `poll()`, `status_report()`,
`close()`); `CanOutput` adds link-change reporting, ESC status for telemetry and timing.
"""
from __future__ import annotations

import math
import time

import numpy as np

from vehicle.params import ConfigError

from wire.mavlink import Link, actuator_controls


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

    def link_change(self):
        return None

    def close(self) -> None:
        pass

    def counters(self) -> dict:
        return {"sent": self.sent, "failed": self.failed}


class CanOutput:
    """Adapter around the object returned by wire.dronecan.make_output (a DroneCanOutput).

    `send` is the hot path: one RawCommand transfer per tick (the device sanitises, encodes and writes the
    frames; it never raises on bus trouble). `service` polls the ESC Status frames, sends the 1 Hz
    NodeStatus and lets the device reopen a lost bus. `link_change` reports transitions of the link state
    once each; `esc_report` gives the per-thruster ESC status for telemetry. Durations of `send` and
    `service` are kept (last 4096) for the counters: the per-tick cost of the CAN output."""
    name = "can"

    def __init__(self, dev):
        self.dev = dev
        st = getattr(dev, "settings", None)
        self.status_timeout_s = float(getattr(st, "status_timeout_s", 0.5))
        self.error_hold_s = float(getattr(st, "error_hold_s", 2.0))
        self.failsafe_on_link_loss = bool(getattr(st, "failsafe_on_link_loss", False))
        self.n = int(getattr(dev, "n_thrusters", 0) or 0)
        self._clock = getattr(dev, "_clock", time.monotonic)
        self.sent = 0
        self.failed = 0
        self.service_errors = 0
        self.send_errors = 0                # exceptions raised by the device's send (also in `failed`)
        self.send_error_pending: str | None = None   # first of a run of send exceptions, for the loop to report
        self._send_failing = False
        self._send_us = np.zeros(4096)
        self._service_us = np.zeros(4096)
        self._n_service = 0
        self._reported_link = True          # a link that is down at start is reported as a change
        self._err_until = [-math.inf] * self.n
        self.esc_fault_mask = 0

    @property
    def link_ok(self) -> bool:
        return bool(self.dev.link_ok)

    @property
    def link_reason(self) -> str:
        return str(getattr(self.dev, "link_reason", ""))

    def send(self, commands, time_usec: int, armed: bool) -> bool:
        t0 = time.perf_counter()
        try:
            ok = bool(self.dev.send_commands(commands))
            self._send_failing = False
        except Exception as e:    # the bus must never take the loop down: counted, reported once per run
            ok = False
            self.send_errors += 1
            if not self._send_failing:
                self._send_failing = True
                self.send_error_pending = f"{type(e).__name__}: {e}"
        self._send_us[self.sent & 4095] = (time.perf_counter() - t0) * 1e6
        self.sent += 1
        if not ok:
            self.failed += 1
        return ok

    def service(self, now_s: float) -> None:
        t0 = time.perf_counter()
        try:
            self.dev.poll()
            self.dev.tick()
        except Exception:
            self.service_errors += 1
        self._service_us[self._n_service & 4095] = (time.perf_counter() - t0) * 1e6
        self._n_service += 1

    def link_change(self):
        """(link_ok, reason) when the link state changed since the last call, else None."""
        ok = self.link_ok
        if ok == self._reported_link:
            return None
        self._reported_link = ok
        return ok, ("" if ok else self.link_reason)

    def esc_report(self) -> list:
        """The device's status_report with errors held for error_hold_s (`error_held`); updates
        `esc_fault_mask` (bit i: thruster i not ok)."""
        now = self._clock()
        try:
            rep = self.dev.status_report(now, self.status_timeout_s)
        except Exception:
            self.service_errors += 1
            return []
        mask = 0
        for r in rep:
            i = int(r["thruster"])
            if i >= len(self._err_until):
                self._err_until.extend([-math.inf] * (i + 1 - len(self._err_until)))
            if r["flag"] == "error":
                self._err_until[i] = now + self.error_hold_s
            held = now < self._err_until[i]
            r["error_held"] = held
            if r["flag"] == "ok" and held:
                r["flag"] = "error"
            if r["flag"] != "ok":
                mask |= 1 << i
        self.esc_fault_mask = mask
        return rep

    @property
    def status_rx(self) -> int:
        return int(getattr(self.dev, "status_rx", 0))

    @property
    def junk_rx(self) -> int:
        """Received CAN frames/lines that were no valid DroneCAN (garbage, broken transfers)."""
        extra = getattr(self.dev, "counters", None)
        if not callable(extra):
            return 0
        try:
            c = extra()
        except Exception:
            return 0
        return int(c.get("garbage_rx", 0)) + int(c.get("transfer_errors", 0))

    def close(self) -> None:
        try:
            self.dev.close()
        except Exception:
            pass

    def timing(self) -> dict:
        out = {}
        for key, ring, n in (("send_us", self._send_us, self.sent), ("service_us", self._service_us,
                                                                      self._n_service)):
            h = ring[: min(n, ring.size)]
            if h.size:
                p50, p99 = np.percentile(h, (50, 99))
                out[f"{key}_p50"], out[f"{key}_p99"] = round(float(p50), 1), round(float(p99), 1)
        return out

    def counters(self) -> dict:
        c = {"sent": self.sent, "failed": self.failed, "send_errors": self.send_errors,
             "service_errors": self.service_errors,
             "link_ok": self.link_ok}
        c.update(self.timing())
        extra = getattr(self.dev, "counters", None)
        if callable(extra):
            try:
                c.update({f"dev_{k}": v for k, v in extra().items()})
            except Exception:
                pass
        return c


def make_can_output(settings, n_thrusters: int) -> CanOutput:
    try:
        from wire import dronecan as can_io
    except ImportError as e:
        raise ConfigError(f"output: 'can' needs wire.dronecan ({e})") from None
    factory = getattr(can_io, "make_output", None)
    if factory is None:
        raise ConfigError("output: 'can' is not wired yet (wire.dronecan.make_output(table, n) is missing)")
    try:
        dev = factory(settings, n_thrusters)
    except ImportError as e:
        raise ConfigError(f"output: 'can' needs python-can and dronecan installed ({e})") from None
    return CanOutput(dev)


def build_outputs(kind: str, vehicle_link: Link, lockstep: bool, can_settings, n_thrusters: int) -> list:
    outs = []
    if kind in ("mavlink", "both"):
        outs.append(MavlinkOutput(vehicle_link, lockstep))
    if kind in ("can", "both"):
        outs.append(make_can_output(can_settings, n_thrusters))
    return outs


def sanitize(commands, n: int) -> np.ndarray:
    """Finite, clipped to [-1, 1]; anything else becomes neutral."""
    c = np.asarray(commands, dtype=float)
    if c.shape != (n,) or not np.all(np.isfinite(c)):
        return np.zeros(n)
    return np.clip(c, -1.0, 1.0)


def is_neutral(commands) -> bool:
    return all(v == 0.0 and not math.isnan(v) for v in commands)
