"""Thruster command outputs selected by the config's ``output`` ("mavlink", "can", "both", "rc_override",
"rc_override+can" or a list of kinds).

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

The RC-override output (`RcOverrideOutput`) sends one RC_CHANNELS_OVERRIDE per tick to an ArduPilot
autopilot whose thruster outputs pass RC channels through (SERVOn_FUNCTION = RCINk): PWM from the
thrust of each command through the thruster curve, encoded with rc_override.system_id (the GCS sysid the
autopilot accepts overrides from). Live PWM only while rtd's law runs *and* the autopilot reports armed;
neutral (1500 us) otherwise; the override is released (ArduPilot's release values) while rtd is disarmed
and when it closes.
"""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from vehicle.params import ConfigError

from allocation.thrust_map import command_to_thrust
from daemon.safety import FaultReport, Mode
from wire import ardupilot as ap
from wire.dronecan.esc import EscState, EscStatus
from wire.mavlink import M, Link, actuator_controls, new_mav
from wire.telemetry import Fault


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
        self._clock = getattr(dev, "clock", time.monotonic)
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

    def esc_report(self) -> list[EscStatus]:
        """The device's status_report with errors held for error_hold_s (`EscStatus.error_held`, and an OK state
        shown as ERROR while held); updates `esc_fault_mask` (bit i: thruster i not OK)."""
        now = self._clock()
        try:
            rep = self.dev.status_report(now, self.status_timeout_s)
        except Exception:
            self.service_errors += 1
            return []
        mask = 0
        out = []
        for r in rep:
            i = int(r.thruster)
            if i >= len(self._err_until):
                self._err_until.extend([-math.inf] * (i + 1 - len(self._err_until)))
            if r.state is EscState.ERROR:
                self._err_until[i] = now + self.error_hold_s
            held = now < self._err_until[i]
            state = EscState.ERROR if (r.state is EscState.OK and held) else r.state
            r = dataclasses.replace(r, state=state, error_held=held)
            if r.state is not EscState.OK:
                mask |= 1 << i
            out.append(r)
        self.esc_fault_mask = mask
        return out

    @property
    def status_rx(self) -> int:
        return int(getattr(self.dev, "status_rx", 0))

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


class SignedSquarePwm:
    """Thrust (N) -> PWM (us) of a signed-square thruster: f = k out|out|, out = (pwm - neutral) / half_range,
    no thrust inside neutral +- deadband (ArduSub's SITL thrusters: k = 51.48 N, 1500 +- 400 us, deadband
    1475-1525 us). Pure.

    Local stand-in, to be replaced by the vehicle file's [thrusters.pwm] curve (allocation.thrust_map)
    once that is merged: `pwm_curve_for` prefers that one when it exists."""

    def __init__(self, k_n: float = 51.48, neutral: float = 1500.0, half_range: float = 400.0,
                 deadband: float = 25.0):
        self.k, self.neutral, self.half, self.deadband = float(k_n), float(neutral), float(half_range), float(deadband)
        self.lo, self.hi = self.neutral - self.half, self.neutral + self.half

    def __call__(self, thrust) -> np.ndarray:
        f = np.asarray(thrust, dtype=float)
        f = np.where(np.isfinite(f), f, 0.0)
        out = np.sign(f) * np.sqrt(np.minimum(np.abs(f) / self.k, 1.0))
        pwm = self.neutral + self.half * out
        pwm = np.where(np.abs(pwm - self.neutral) < self.deadband, self.neutral, pwm)   # no thrust there anyway
        return np.rint(np.clip(pwm, self.lo, self.hi)).astype(int)


def pwm_curve_for(vehicle):
    """(thrust -> PWM map, its name) of `vehicle`: its [thrusters.pwm] curve through
    allocation.thrust_map.thrust_to_pwm(thrust, curve) when the vehicle file has one (a curve that cannot
    be evaluated is a ConfigError naming vehicle, never a silent fallback), else the signed-square
    stand-in of ArduSub's SITL thruster."""
    curve = getattr(vehicle.thrusters, "pwm", None)
    if curve is None:
        return SignedSquarePwm(), "signed square 51.48 N (ArduSub SITL thruster; no [thrusters.pwm] in the vehicle file)"
    try:
        from allocation.thrust_map import thrust_to_pwm
        fn = lambda thrust: np.rint(np.asarray(thrust_to_pwm(np.asarray(thrust, dtype=float), curve))).astype(int)  # noqa: E731
        probe = fn(np.zeros(vehicle.thrusters.count))
        if probe.shape != (vehicle.thrusters.count,):
            raise ValueError(f"gives shape {probe.shape}")
    except (ImportError, TypeError, ValueError) as e:
        raise ConfigError(f"vehicle: [thrusters.pwm] cannot be used by the rc_override output ({e})") from None
    return fn, "the vehicle file's [thrusters.pwm] curve"


class RcOverrideOutput:
    """RC_CHANNELS_OVERRIDE on the vehicle link, one per tick (see the module text).

    `session` (daemon.ardupilot.AutopilotSession) gives the target and the autopilot's armed state;
    `mode` (set by the loop) the safety mode: DISARMED -> release, otherwise not live -> neutral."""
    name = "rc_override"

    def __init__(self, link: Link, session, channels, system_id: int, component: int, max_forward_n: float,
                 max_reverse_n: float, pwm_curve=None, clock=time.monotonic):
        self.link = link
        self.session = session
        self.channels = tuple(int(c) for c in channels)
        self.n = len(self.channels)
        self.mav = new_mav(int(system_id), int(component), getattr(link, "dialect", "common"))
        self.fmax, self.frev = float(max_forward_n), float(max_reverse_n)
        self.curve = pwm_curve or SignedSquarePwm()
        self.neutral_pwm = np.asarray(self.curve(np.zeros(self.n)), dtype=int)
        self.clock = clock
        self.mode = None                       # callable -> daemon.safety.Mode
        self.sent = self.failed = self.live = self.neutral_sent = self.released = self.skipped = 0
        self.last_pwm: list[int] | None = None
        self.last_kind = ""                    # "live" | "neutral" | "release"

    def pwm_for(self, commands) -> np.ndarray:
        c = np.asarray(commands, dtype=float)
        return np.asarray(self.curve(command_to_thrust(c, self.fmax, self.frev)), dtype=int)

    def _message(self, vals: list[int]):
        ts, tc = self.session.target
        return ap_rc_override(ts, tc, vals)

    def _write(self, vals: list[int]) -> bool:
        ok = self.link.write(self._message(vals).pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sent += 1
        if not ok:
            self.failed += 1
        return ok

    def send(self, commands, time_usec: int, armed: bool) -> bool:
        if self.session.target is None:        # nobody to address yet
            self.skipped += 1
            return True
        if armed and self.session.armed(self.clock()):
            pwm = self.pwm_for(commands)
            self.live += 1
            self.last_kind = "live"
        elif self.mode is not None and self.mode() == Mode.DISARMED:
            self.released += 1
            self.last_kind = "release"
            self.last_pwm = None
            return self._write(ap.override_channels(self.channels, (), release=True))
        else:
            pwm = self.neutral_pwm
            self.neutral_sent += 1
            self.last_kind = "neutral"
        self.last_pwm = [int(v) for v in pwm]
        return self._write(ap.override_channels(self.channels, self.last_pwm))

    def fault(self, now: float) -> FaultReport | None:
        """The autopilot must be heard and armed for commands to mean anything (passthrough drives the
        thrusters even while it is disarmed, so rtd gates them itself)."""
        s = self.session
        if s.target is None:
            return FaultReport(Fault.AUTOPILOT, "no autopilot HEARTBEAT")
        if not s.heard(now):
            return FaultReport(Fault.AUTOPILOT, "autopilot HEARTBEAT lost")
        if not s.armed(now):
            return FaultReport(Fault.AUTOPILOT, "autopilot disarmed")
        return None

    def service(self, now_s: float) -> None:
        pass

    def link_change(self):
        return None

    def close(self) -> None:
        if self.session.target is None:
            return
        for _ in range(3):
            self._write(ap.override_channels(self.channels, (), release=True))
        self.released += 3
        self.last_kind = "release"

    def counters(self) -> dict:
        return {"sent": self.sent, "failed": self.failed, "live": self.live, "neutral": self.neutral_sent,
                "released": self.released, "skipped_no_target": self.skipped}


def ap_rc_override(target_system: int, target_component: int, vals: list[int]):
    """RC_CHANNELS_OVERRIDE (#70) with chan1_raw .. chan18_raw = `vals`."""
    return M.MAVLink_rc_channels_override_message(target_system, target_component, *vals)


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


def build_outputs(kind, vehicle_link: Link, lockstep: bool, can_settings, n_thrusters: int,
                  rc_override=None) -> list:
    """`kind`: an output name or a tuple of kinds (daemon.config.parse_output). `rc_override`: a
    callable returning the RcOverrideOutput (needs the autopilot session), required with that kind."""
    kinds = ("mavlink", "can") if kind == "both" else ((kind,) if isinstance(kind, str) else tuple(kind))
    outs = []
    if "mavlink" in kinds:
        outs.append(MavlinkOutput(vehicle_link, lockstep))
    if "rc_override" in kinds:
        if rc_override is None:
            raise ConfigError("output: 'rc_override' needs the autopilot session")
        outs.append(rc_override())
    if "can" in kinds:
        outs.append(make_can_output(can_settings, n_thrusters))
    return outs

