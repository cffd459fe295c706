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
naming ``can.<key>``) and adapts the returned `DroneCanOutput` (`send_commands(u)`, `tick()`, `poll()`,
`status_report()` -> a list of `EscStatus`, `set_node_state()`, `set_arming()`, `close()`); `CanOutput` adds
link-change reporting, ESC status for telemetry, timing, and what rtd's NodeStatus / ArmingStatus say
(`report_state`, mapping `node_state`; docs/can.md "NodeStatus and ArmingStatus").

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

from allocation.thrust_map import command_to_thrust, thrust_to_pwm
from daemon.safety import FaultReport, Mode
from wire import ardupilot as ap
from wire.dronecan.codec import (HEALTH_CRITICAL, HEALTH_ERROR, HEALTH_OK, HEALTH_WARNING, MODE_MAINTENANCE,
                                 MODE_OPERATIONAL)
from wire import fastlink
from wire.dronecan.esc import EscState, EscStatus
from wire.mavlink import M, Link, actuator_controls, new_mav
from wire.telemetry import Fault

#: faults that are a malfunction of rtd itself (NodeStatus health CRITICAL in fail-safe); others are ERROR
SOFTWARE_FAULTS = frozenset((Fault.LAW, Fault.INTERNAL))


def node_state(mode: Mode, fault: Fault, esc_warning: bool = False) -> tuple[int, int, int]:
    """(health, mode, vendor_status) of rtd's uavcan.protocol.NodeStatus for its safety state (docs/can.md).

    * ACTIVE (armed, the law's commands go out): OPERATIONAL, health OK, or WARNING while an ESC that reported is
      stale or reports errors (``esc_warning``);
    * FAILSAFE (armed, neutral sent): OPERATIONAL, health ERROR (CRITICAL for a law exception / internal error);
    * DISARMED (neutral sent by design): MAINTENANCE, health OK, or WARNING with a fault present (an arm would be
      refused, or the fail-safe disarmed);
    * vendor-specific status code: ``safety mode << 8 | fault code`` (`daemon.safety.Mode`, `wire.telemetry.Fault`:
      why the output is neutral), as in rtd's telemetry ``mode`` / ``fault``."""
    mode, fault = Mode(mode), Fault(fault)
    vendor = (int(mode) << 8) | int(fault)
    if mode is Mode.ACTIVE:
        return (HEALTH_WARNING if esc_warning else HEALTH_OK), MODE_OPERATIONAL, vendor
    if mode is Mode.FAILSAFE:
        return (HEALTH_CRITICAL if fault in SOFTWARE_FAULTS else HEALTH_ERROR), MODE_OPERATIONAL, vendor
    return (HEALTH_OK if fault is Fault.NONE else HEALTH_WARNING), MODE_MAINTENANCE, vendor


class MavlinkOutput:
    name = "mavlink"

    def __init__(self, link: Link, lockstep: bool):
        self.link = link
        self.lockstep = lockstep
        self.sent = 0
        self.failed = 0
        self.lean = 0                           # frames encoded by wire.fastlink (the rest: pymavlink)

    def send(self, commands, time_usec: int, armed: bool) -> bool:
        lk = self.link
        if getattr(lk, "lean_send", False):     # unsigned: the lean codec, byte-identical to pymavlink's frame
            ok = lk.send_frame(fastlink.pack_actuator_controls(lk.mav, time_usec, commands, armed, self.lockstep))
            self.lean += 1
        else:
            ok = lk.send(actuator_controls(time_usec, commands, armed, self.lockstep))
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
        return {"sent": self.sent, "failed": self.failed, "lean": self.lean}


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
        self.esc_warn_mask = 0              # bit i: thruster i's ESC reported, now STALE or ERROR
        self.node_state: tuple | None = None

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

    def report_state(self, mode: Mode, fault: Fault, armed: bool) -> None:
        """Tell the bus rtd's state (the loop, once per iteration before `service`): NodeStatus per `node_state`,
        ArmingStatus per ``armed``; the device sends a change at its next tick."""
        set_node_state = getattr(self.dev, "set_node_state", None)
        if set_node_state is None:          # a device without a node status of its own
            return
        st = node_state(mode, fault, self.esc_warn_mask != 0)
        try:
            if st != self.node_state:
                set_node_state(*st)
                self.node_state = st
            self.dev.set_arming(armed)
        except Exception:
            self.service_errors += 1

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
        mask = warn = 0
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
                if r.state is not EscState.MISSING:
                    warn |= 1 << i
            out.append(r)
        self.esc_fault_mask = mask
        self.esc_warn_mask = warn
        return out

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


def pwm_curve_for(vehicle):
    """(thrust -> PWM map, its name) of `vehicle`: its [thrusters.pwm] curve through
    allocation.thrust_map.thrust_to_pwm. A vehicle file without one cannot drive thrusters by PWM: a
    ConfigError naming vehicle (never a guessed curve)."""
    curve = getattr(vehicle.thrusters, "pwm", None)
    if curve is None:
        raise ConfigError(f"vehicle: {vehicle.name!r} has no [thrusters.pwm] curve; the rc_override output needs "
                          "one (PWM from thrust), e.g. the built-in 'bluerov2_heavy'")

    def to_pwm(thrust) -> np.ndarray:
        return np.rint(np.asarray(thrust_to_pwm(np.asarray(thrust, dtype=float), curve))).astype(int)

    return to_pwm, f"the vehicle file's [thrusters.pwm] curve ({curve.law})"


class RcOverrideOutput:
    """RC_CHANNELS_OVERRIDE on the vehicle link, one per tick (see the module text).

    `session` (daemon.ardupilot.AutopilotSession) gives the target and the autopilot's armed state;
    `mode` (set by the loop) the safety mode: DISARMED -> release, otherwise not live -> neutral."""
    name = "rc_override"

    def __init__(self, link: Link, session, channels, system_id: int, component: int, max_forward_n: float,
                 max_reverse_n: float, pwm_curve, clock=time.monotonic):
        self.link = link
        self.session = session
        self.channels = tuple(int(c) for c in channels)
        self.n = len(self.channels)
        self.mav = new_mav(int(system_id), int(component), dialect=getattr(link, "dialect", "common"))
        self.fmax, self.frev = float(max_forward_n), float(max_reverse_n)
        self.curve = pwm_curve                 # thrust (N) -> PWM (us), `pwm_curve_for`
        self.neutral_pwm = np.asarray(self.curve(np.zeros(self.n)), dtype=int)
        self.clock = clock
        self.mode = None                       # callable -> daemon.safety.Mode
        self.sent = self.failed = self.live = self.neutral_sent = self.released = self.skipped = 0
        self.lean = 0                          # frames encoded by wire.fastlink (the rest: pymavlink)
        self.last_pwm: list[int] | None = None
        self.last_kind = ""                    # "live" | "neutral" | "release"

    def pwm_for(self, commands) -> np.ndarray:
        c = np.asarray(commands, dtype=float)
        return np.asarray(self.curve(command_to_thrust(c, self.fmax, self.frev)), dtype=int)

    def _message(self, vals: list[int]):
        ts, tc = self.session.target
        return ap_rc_override(ts, tc, vals)

    def _frame(self, vals: list[int]) -> bytes:
        """The RC_CHANNELS_OVERRIDE frame with our mav's seq and ids: wire.fastlink (byte-identical) unless
        the link asks for pymavlink (``lean_codec`` off, or a signing link) or our mav signs."""
        mav = self.mav
        if getattr(self.link, "lean_send", False) and not mav.signing.sign_outgoing:
            ts, tc = self.session.target
            self.lean += 1
            return fastlink.encode_rc_channels_override(mav.seq, mav.srcSystem, mav.srcComponent, ts, tc, vals)
        return self._message(vals).pack(mav)

    def _write(self, vals: list[int]) -> bool:
        ok = self.link.write(self._frame(vals))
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
                "released": self.released, "skipped_no_target": self.skipped, "lean": self.lean}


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

