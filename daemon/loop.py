"""The rtd control loop: links in, one tick per control period (or per odometry in lockstep), commands out.

Clocks
  wall      deadlines t0 + k/rate_hz on time.perf_counter (`DeadlineScheduler`): a late tick counts an
            overrun and the schedule skips to the next grid point, so it never drifts. Each tick takes
            the latest accepted ODOMETRY. Reference time = time since the arm that started the mission.
  lockstep  a tick on every accepted (or insane) ODOMETRY, reference time = its time_usec. If no
            odometry arrives for freshness_timeout_s (wall), watchdog ticks send neutral every period.

Each tick: freshness + sanity -> `SafetyMachine.observe` -> (ACTIVE) law step -> commands to every output
(neutral unless ACTIVE) -> per-tick log row -> statistics. Telemetry and HEARTBEAT go out on wall time.
"""
from __future__ import annotations

import gc
import logging
import math
import os
import time

import numpy as np

from vehicle.params import ConfigError

from wire import telemetry
from daemon.config import DaemonConfig
from runtime.events import dropped as events_dropped, event
from wire.mavlink import M, Link, LinkError, statustexts, wait_readable
from daemon.outputs import build_outputs
from daemon.safety import SEV_NOTICE, SEV_WARNING, SafetyMachine, TimeBaseTracker
from wire.odometry import INSANE, REJ_TIME, REJECT_REASONS, OdometryLimits, check_odometry, odometry_state, reason_key
from daemon.ticklog import TickLogger
from runtime.scheduler import DeadlineScheduler

log = logging.getLogger("rtd")
OFFSET_LEAK = 1e-3               # wall clock: the source-clock offset baseline may rise 1 ms per s (1000 ppm)
OFFSET_REBASE_S = 1.0            # a constant extra delay that lasts this long is a clock offset change, not a backlog
MAX_LOOP_ERRORS = 100            # consecutive internal errors of one part of the loop -> exit 1


class _Ema:
    def __init__(self, alpha: float = 0.05):
        self.alpha = alpha
        self.value = math.nan

    def add(self, x: float):
        self.value = x if math.isnan(self.value) else self.value + self.alpha * (x - self.value)


class Daemon:
    """One rtd instance. `run()` blocks until `stop()` (signal handler) and returns the exit status."""

    def __init__(self, cfg: DaemonConfig, clock=time.perf_counter):
        self.cfg = cfg
        self.clock = clock
        self.period = cfg.period_s
        self.lockstep = cfg.lockstep
        self.ctrl = cfg.make_controller()
        self.n_thr = cfg.vehicle.thrusters.count
        self.neutral = np.zeros(self.n_thr)
        self.safety = SafetyMachine.from_config(cfg.safety, cfg.arming)
        self.limits = OdometryLimits.from_config(cfg.safety, cfg.links.odometry_system)
        self.timeout = cfg.safety.freshness_timeout_s
        L = cfg.links
        self.links: list[Link] = []
        try:
            self.vlink = Link(L.vehicle, "vehicle", L.source_system, L.source_component, L.client_timeout_s, L.baud)
        except LinkError as e:
            raise ConfigError(f"links.vehicle: cannot open: {e}") from None
        self.links.append(self.vlink)
        self.glink = None
        if L.gcs:
            try:
                self.glink = Link(L.gcs, "gcs", L.source_system, L.source_component, L.client_timeout_s, L.baud)
            except LinkError as e:
                self.vlink.close()
                raise ConfigError(f"links.gcs: cannot open: {e}") from None
            self.links.append(self.glink)
        try:
            self.outputs = build_outputs(cfg.output, self.vlink, self.lockstep, cfg.can, self.n_thr)
        except ConfigError:
            self.close_links()
            raise
        self.can_outputs = [o for o in self.outputs if o.name == "can"]
        # link loss -> fail-safe: always when CAN is the only output (nothing would reach the ESCs), with
        # output = "both" only if can.failsafe_on_link_loss
        self._fs_links = [o for o in self.can_outputs if o.failsafe_on_link_loss or cfg.output == "can"]
        self._esc_counter = 0
        self.tel_links = [lk for lk in (self.glink,) if lk is not None]
        if cfg.telemetry.on_vehicle_link or not self.tel_links:
            self.tel_links.append(self.vlink)
        self.ticklog = None
        if cfg.log.path:
            try:
                self.ticklog = TickLogger(cfg.log.path, self.n_thr, cfg.log.segment_rows)
                if not os.access(self.ticklog.path.parent, os.W_OK):
                    raise PermissionError("directory not writable")
            except OSError as e:
                self.close_links()
                raise ConfigError(f"log.path: cannot write {cfg.log.path}: {getattr(e, 'strerror', None) or e}") from None
        self._stop = False
        self.exit_code = 0
        # odometry state
        self.last_odom = None
        self.last_rx = -math.inf                # receipt time of the last accepted ODOMETRY, backlog-corrected
        self._last_rx_wall = -math.inf          # ... as received
        self._off_min: float | None = None      # wall clock: min over messages of (rx - time_usec), leaky
        self._excess_since: float | None = None
        self._last_read = math.inf              # last read of the vehicle link (for the backlog evidence)
        self.backlog_corrections = 0            # accepted ODOMETRY judged older than its receipt
        self.offset_rebases = 0
        self.last_time_usec: int | None = None
        self.last_reset: int | None = None
        self.odom_insane: str | None = None
        self.odom_rx = 0
        self.rejected = {r: 0 for r in REJECT_REASONS}
        self.max_jump_usec = int(cfg.safety.max_time_jump_s * 1e6)
        self._timebase = TimeBaseTracker(self.max_jump_usec)
        self.time_base_changes = 0
        self._time_base_fault = False
        self._odom_rate = _Ema()
        self._state_cache = None
        # loop state
        self.sched: DeadlineScheduler | None = None
        self.ticks = 0
        self.law_ticks = 0
        self.watchdog_ticks = 0
        self.loop_errors = 0                    # internal errors in total
        self.loop_error_counts: dict[str, int] = {}   # ... by part (tick, service_links, periodic)
        self._errors_in_a_row: dict[str, int] = {}
        self._tick_sent = False
        self.tick_us = 0.0
        self.tick_us_max = 0.0
        self._tick_hist = np.zeros(4096)        # ring of recent tick durations (us)
        self._tick_prev = None
        self._rate = _Ema()
        self.last_out = None
        self.last_cmd = self.neutral
        self.last_age = math.inf
        self.time_in_bounds = 0.0
        self.violations = 0
        self._in_bounds = True
        self._reset_pending = True
        self._mission_start: float | None = None
        self._safety_now = 0.0
        self._t0_wall = clock()
        self._next_tel = self._t0_wall
        self._next_hb = self._t0_wall
        self._st_id = 0

    # ---- public -------------------------------------------------------------------------------------
    def stop(self, *_):
        self._stop = True

    def close_links(self):
        for lk in self.links:
            lk.close()

    def run(self) -> int:
        cfg = self.cfg
        event(log, "started", clock=cfg.loop.clock, rate_hz=cfg.loop.rate_hz, controller=cfg.controller_type,
              output=cfg.output, vehicle=cfg.vehicle_file, config=cfg.source)
        for lk in self.links:
            event(log, "link_open", name=lk.name, url=lk.url, local=lk.local_address)
        for o in self.can_outputs:
            st = getattr(o.dev, "settings", None)
            kw = dict(st.bus_kwargs) if st is not None else {}
            event(log, "can_open", interface=kw.get("interface", ""), channel=kw.get("channel", ""),
                  node_id=getattr(o.dev, "node_id", 0), link_ok=o.link_ok, reason=o.link_reason,
                  failsafe_on_link_loss=o in self._fs_links)
        self._heartbeat()
        # Everything built so far (modules, model, controller) lives as long as the process: move it out
        # of the cyclic collector's reach so its collections stay short and rare while we run.
        gc.collect()
        gc.freeze()
        try:
            if self.lockstep:
                self._run_lockstep()
            else:
                self._run_wall()
        finally:
            self._shutdown()
        return self.exit_code

    # ---- loops --------------------------------------------------------------------------------------
    def _iteration_guard(self, fn, *a):
        """Run a non-tick part of an iteration (link input, telemetry/heartbeat/output service).

        An exception is counted and reported (first of a run: event `loop_error` + STATUSTEXT), but sends
        no command: commands go out only from ticks, one per tick, so none is interleaved with live ones.
        Ticks guard themselves (`_tick`: an exception there is a fail-safe)."""
        where = getattr(fn, "__name__", "loop").lstrip("_")
        try:
            fn(*a)
        except Exception as e:
            self._loop_error(where, e)
        else:
            self._errors_in_a_row[where] = 0

    def _loop_error(self, where: str, e: Exception) -> int:
        """Count an internal error of `where` (consecutive per part: a success of another part does not
        reset it); report the first of a run; give up (exit 1) after MAX_LOOP_ERRORS in a row."""
        n = self._errors_in_a_row.get(where, 0) + 1
        self._errors_in_a_row[where] = n
        self.loop_errors += 1
        self.loop_error_counts[where] = self.loop_error_counts.get(where, 0) + 1
        text = f"{type(e).__name__}: {e}"
        if n == 1:
            event(log, "loop_error", logging.ERROR, where=where, error=text, count=self.loop_errors)
            if where != "tick":
                self._safe(self._statustext, SEV_WARNING, f"rtd: internal error in {where}: {text}")
        if n >= MAX_LOOP_ERRORS and not self._stop:
            event(log, "giving_up", logging.ERROR, reason=f"{MAX_LOOP_ERRORS} consecutive loop errors",
                  where=where, error=text)
            self.exit_code = 1
            self._stop = True
        return n

    @staticmethod
    def _safe(fn, *a):
        try:
            fn(*a)
        except Exception:
            pass

    def _run_wall(self):
        clock = self.clock
        self.sched = sched = DeadlineScheduler(self.period, clock())
        while not self._stop:
            # wait for the deadline, serving the links meanwhile
            while not self._stop:
                now = clock()
                rem = sched.deadline - now
                if rem <= 0:
                    break
                if wait_readable(self.links, rem):
                    self._iteration_guard(self._service_links, False)
            if self._stop:
                break
            self._iteration_guard(self._service_links, False)
            self._iteration_guard(self._tick_wall, sched.deadline)
            self._iteration_guard(self._periodic)
            sched.advance(clock())

    def _run_lockstep(self):
        clock = self.clock
        wd_next = None
        while not self._stop:
            now = clock()
            timeout = min(self.period, max(0.0, min(self._next_tel, self._next_hb) - now))
            if wait_readable(self.links, timeout):
                self._iteration_guard(self._service_links, True)
            now = clock()
            if self.last_odom is not None and now - self.last_rx > self.timeout:
                if wd_next is None or now >= wd_next:
                    self.watchdog_ticks += 1
                    self._iteration_guard(self._tick, self._safety_now, None, self.last_time_usec or 0)
                    wd_next = now + self.period
            else:
                wd_next = None
            self._iteration_guard(self._periodic)

    # ---- input --------------------------------------------------------------------------------------
    def _service_links(self, tick_on_odometry: bool):
        for lk in self.links:
            msgs = lk.read()
            if not msgs:
                continue
            rx = self.clock()
            backlog = False
            if lk is self.vlink:
                # evidence of a queue on our side: several ODOMETRY in one read, or a gap in our reading
                backlog = (rx - self._last_read > self.timeout or
                           sum(1 for m in msgs if m.get_msgId() == M.MAVLINK_MSG_ID_ODOMETRY) > 1)
                self._last_read = rx
            for m in msgs:
                mid = m.get_msgId()
                if mid == M.MAVLINK_MSG_ID_ODOMETRY and lk is self.vlink:
                    accepted, insane = self._on_odometry(m, rx, backlog)
                    if tick_on_odometry and (accepted or insane):
                        if accepted:
                            self._safety_now = m.time_usec * 1e-6
                            self._tick(self._safety_now, self._safety_now, m.time_usec)
                        else:
                            self._tick(self._safety_now, None, m.time_usec)
                elif mid == M.MAVLINK_MSG_ID_COMMAND_LONG:
                    self._on_command(lk, m)

    def _on_odometry(self, m, rx: float, backlog: bool = False) -> tuple[bool, bool]:
        jump = self.max_jump_usec             # wall clock: plus the wall time since the last accepted one
        if not self.lockstep and self._last_rx_wall > -math.inf:
            jump += int(max(0.0, rx - self._last_rx_wall) * 1e6)
        reason = check_odometry(m, self.last_time_usec, self.last_reset, self.limits, jump)
        new_base = self.last_reset is not None and reason is None and m.reset_counter != self.last_reset
        if reason is not None:
            key = reason_key(reason)
            if key == REJ_TIME and self._timebase.rejected(m.time_usec, m.reset_counter):
                new_base = True               # CONFIRM self-consistent messages on another time base
            else:
                self.rejected[key] = self.rejected.get(key, 0) + 1
                if key in INSANE:
                    if self.odom_insane is None:
                        event(log, "odometry_rejected", logging.WARNING, reason=reason, time_usec=m.time_usec)
                    self.odom_insane = reason
                    return False, True
                return False, False
        self._timebase.clear()
        if new_base:
            self.time_base_changes += 1
            self._time_base_fault = True      # one tick of fault: fail-safe, recovery resets law + observer
            self._reset_pending = True
            event(log, "time_base_changed", logging.WARNING, time_usec=m.time_usec, previous=self.last_time_usec,
                  reset_counter=m.reset_counter)
        if self._last_rx_wall > -math.inf:
            dt = rx - self._last_rx_wall
            if dt > 0:
                self._odom_rate.add(1.0 / dt)
        self.odom_insane = None
        self.last_odom = m
        self._state_cache = None
        self.last_rx = rx if self.lockstep else self._backlog_corrected(m.time_usec * 1e-6, rx, new_base, backlog)
        self._last_rx_wall = rx
        self.last_time_usec = m.time_usec
        self.last_reset = m.reset_counter
        self.odom_rx += 1
        return True, False

    def _backlog_corrected(self, src_s: float, rx: float, new_base: bool, backlog: bool) -> float:
        """Wall clock: the time the message would have been received without queueing, for freshness.

        off = rx - time_usec is the receipt delay plus the (unknown, constant) source clock offset; its
        minimum over the run (leaky: it may rise OFFSET_LEAK s per s, for a source clock slower than ours)
        is the undelayed baseline. A message with off above it that came with evidence of a queue on our
        side (`backlog`: several ODOMETRY in one read, or a gap in our reading longer than the freshness
        timeout, i.e. a stall) waited that long: its age counts from src + baseline, not from its receipt,
        so a backlog is never fresh. (A source that merely runs late, one message at a time, is judged by
        receipt as before.) An excess that stays for OFFSET_REBASE_S while messages keep coming is a
        change of the source's clock offset, not a backlog: the baseline is reset to it."""
        off = rx - src_s
        base = self._off_min
        if base is None or new_base:
            base = off
        else:
            base = min(off, base + OFFSET_LEAK * max(0.0, rx - self._last_rx_wall))
        excess = off - base
        if excess > 0.5 * self.timeout:
            if self._excess_since is None:
                self._excess_since = rx
            elif rx - self._excess_since >= OFFSET_REBASE_S:
                base, excess, self._excess_since = off, 0.0, None
                self.offset_rebases += 1
                event(log, "odometry_clock_rebased", logging.WARNING, offset_s=round(off, 6))
        else:
            self._excess_since = None
        self._off_min = base
        if backlog and excess > 0.0:
            if excess > 0.5 * self.timeout:
                self.backlog_corrections += 1
            return rx - excess
        return rx

    def _on_command(self, lk: Link, m):
        L = self.cfg.links
        if m.target_system not in (0, L.source_system) or m.target_component not in (0, L.source_component):
            return
        if m.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if m.param1 == 1.0:
                ok, ev = self.safety.arm(self._safety_now, force=(m.param2 == 21196.0))
            elif m.param1 == 0.0:
                ok, ev = self.safety.disarm()
            else:
                ok, ev = False, []
            result = M.MAV_RESULT_ACCEPTED if ok else (
                M.MAV_RESULT_TEMPORARILY_REJECTED if m.param1 == 1.0 else M.MAV_RESULT_DENIED)
            event(log, "command", link=lk.name, command="ARM_DISARM", param1=m.param1,
                  source=f"{m.get_srcSystem()}/{m.get_srcComponent()}", result=int(result))
            self._emit(ev)
        else:
            result = M.MAV_RESULT_UNSUPPORTED
        lk.send(M.MAVLink_command_ack_message(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    # ---- tick ---------------------------------------------------------------------------------------
    def _odometry_fault(self, now: float) -> str | None:
        if self._time_base_fault:
            self._time_base_fault = False
            return "odometry time base changed"
        if self.odom_insane is not None:
            return f"odometry rejected: {reason_key(self.odom_insane)}"
        if self.last_odom is None:
            return "odometry missing"
        age = now - self.last_rx
        self.last_age = age
        if age > self.timeout:
            return f"odometry stale {age:.3f} s"
        return None

    def _tick_wall(self, deadline: float):
        self._safety_now = deadline
        self._tick(deadline, deadline, self.last_time_usec or 0)

    def _tick(self, safety_now: float, t_ref: float | None, answer_usec: int):
        """One control tick. t_ref None: an insane-odometry or watchdog tick (no law).

        Any exception in the tick is a fail-safe (reason `internal error: <type>`, fault code 7): neutral is
        sent in this tick if its command has not gone out yet, otherwise from the next tick on (one command
        per tick, never a live one followed by a neutral one)."""
        self._tick_sent = False
        try:
            self._tick_body(safety_now, t_ref, answer_usec)
        except Exception as e:
            self._tick_error(safety_now, answer_usec, e)
        else:
            self._errors_in_a_row["tick"] = 0

    def _tick_error(self, safety_now: float, answer_usec: int, e: Exception):
        n = self._loop_error("tick", e)
        events = []
        try:
            events = self.safety.observe(safety_now, f"internal error: {type(e).__name__}: {e}")
            self._prepare(events)
        except Exception:
            pass
        if not self._tick_sent:
            self._safe(self._send, self.neutral, answer_usec, False)
        self.ticks += 1
        if events:
            self._safe(self._announce, events)
        elif n == 1:
            self._safe(self._statustext, SEV_WARNING, f"rtd: internal error in tick: {type(e).__name__}: {e}")

    def _tick_body(self, safety_now: float, t_ref: float | None, answer_usec: int):
        c0 = self.clock()
        sm = self.safety
        fault = self._odometry_fault(c0) if t_ref is not None else (
            self._odometry_fault(c0) or "odometry rejected: insane")
        if fault is None and self._fs_links:
            fault = self._link_fault()
        events = sm.observe(safety_now, fault)
        self._prepare(events)
        cmd = self.neutral
        out = None
        if sm.output_enabled:
            if self._reset_pending:
                self.ctrl.reset()
                self._reset_pending = False
            if self._mission_start is None:
                self._mission_start = t_ref
            t = t_ref if self.lockstep else t_ref - self._mission_start
            try:
                if self._state_cache is None:
                    self._state_cache = odometry_state(self.last_odom)
                eta, nu = self._state_cache
                out = self.ctrl.step(t, eta, nu)
                c = out.command
                mx = float(np.abs(c).max())        # NaN propagates: one reduction checks and bounds
                if out.nonfinite or not mx <= 1e300:
                    raise FloatingPointError("non-finite law output")
                cmd = c if mx <= 1.0 else np.clip(c, -1.0, 1.0)
            except Exception as e:
                out = None
                cmd = self.neutral
                event(log, "law_exception", logging.ERROR, error=f"{type(e).__name__}: {e}")
                more = sm.observe(safety_now, f"law exception: {type(e).__name__}")
                self._prepare(more)
                events = events + more
        live = out is not None
        c1 = self.clock()          # tick time: up to the send (a send can yield the CPU to the woken peer)
        self._send(cmd, answer_usec, live)         # commands first, then words
        if events:
            self._announce(events)
        # bookkeeping (after the commands left)
        self.ticks += 1
        if live:
            self.law_ticks += 1
            self.last_out = out
            if self.ticklog is not None:
                self.ticklog.append(out, *self._state_cache)
            inside = not (out.boundary_breach or out.yaw_breach)
            if inside:
                self.time_in_bounds += self.period
            elif self._in_bounds:
                self.violations += 1
            self._in_bounds = inside
        self.tick_us = (c1 - c0) * 1e6
        self._tick_hist[(self.ticks - 1) & 4095] = self.tick_us
        self.tick_us_max = max(self.tick_us_max, self.tick_us)
        if self._tick_prev is not None and c0 > self._tick_prev:
            self._rate.add(1.0 / (c0 - self._tick_prev))
        self._tick_prev = c0

    def _link_fault(self) -> str | None:
        for o in self._fs_links:
            if not o.link_ok:
                return "CAN link lost"
        return None

    def _send(self, cmd, answer_usec: int, live: bool):
        self.last_cmd = cmd
        self._tick_sent = True
        for o in self.outputs:
            o.send(cmd, answer_usec, live)

    # ---- events, telemetry, heartbeat -----------------------------------------------------------------
    def _emit(self, events):
        self._prepare(events)
        self._announce(events)

    def _prepare(self, events):
        for ev in events:
            if ev.reset:
                self._reset_pending = True
                if ev.kind == "armed":
                    self._mission_start = None

    def _announce(self, events):
        for ev in events:
            level = logging.WARNING if ev.severity <= 4 else logging.INFO
            event(log, ev.kind, level, text=ev.text, mode=self.safety.mode.name.lower(),
                  failsafes=self.safety.failsafe_count)
            self._statustext(ev.severity, "rtd: " + ev.text)

    def _statustext(self, severity: int, text: str):
        self._st_id = self._st_id % 65535 + 1
        for m in statustexts(severity, text, self._st_id):
            for lk in self.links:
                lk.send(m)

    def _heartbeat(self):
        sm = self.safety
        hb = telemetry.heartbeat_for(int(sm.mode), sm.armed, sm.fault is not None)
        for lk in self.links:
            lk.send(hb)

    def _periodic(self):
        self._maintain_links()
        now = self.clock()
        if now >= self._next_hb:
            self._heartbeat()
            self._next_hb = max(self._next_hb + 1.0 / self.cfg.telemetry.heartbeat_hz, now)
        if now >= self._next_tel:
            self._send_telemetry(now)
            self._next_tel = max(self._next_tel + 1.0 / self.cfg.telemetry.rate_hz, now)
        for o in self.outputs:
            o.service(now)
        if self.can_outputs:
            self._check_links()

    def _maintain_links(self):
        """Reopen lost stream links (each at most every ~1 s) and report every change once."""
        for lk in self.links:
            lk.maintain()
            ch = lk.link_change()
            if ch is None:
                continue
            up, reason = ch
            if up:
                event(log, "link_restored", name=lk.name, url=lk.url, reopens=lk.reopens)
                self._statustext(SEV_NOTICE, f"rtd: link {lk.name} restored")
            else:
                event(log, "link_lost", logging.WARNING, name=lk.name, url=lk.url, reason=reason,
                      mode=self.safety.mode.name.lower())
                self._statustext(SEV_WARNING, f"rtd: link {lk.name} lost: {reason}")

    def _check_links(self):
        """STATUSTEXT + event once per change of a CAN output's link state."""
        for o in self.can_outputs:
            err = getattr(o, "send_error_pending", None)
            if err is not None:
                o.send_error_pending = None
                event(log, "can_send_error", logging.ERROR, error=err, count=o.send_errors)
                self._statustext(SEV_WARNING, f"rtd: CAN send error: {err}")
            ch = o.link_change()
            if ch is None:
                continue
            ok, reason = ch
            if ok:
                event(log, "can_link_restored", mode=self.safety.mode.name.lower())
                self._statustext(SEV_NOTICE, "rtd: CAN link restored")
            else:
                event(log, "can_link_lost", logging.WARNING, reason=reason, mode=self.safety.mode.name.lower(),
                      failsafe=o in self._fs_links)
                self._statustext(SEV_WARNING, f"rtd: CAN link lost: {reason}")

    def telemetry_values(self, now: float) -> list:
        F = telemetry.INDEX
        v = [math.nan] * len(telemetry.FIELDS)
        sm = self.safety
        out = self.last_out
        if out is not None:
            v[F["t"]] = out.t
            v[F["dist"]], v[F["r_inner"]], v[F["r_outer"]] = out.distance, out.r_inner, out.r_outer
            v[F["yaw_err"]], v[F["yaw_bound"]] = out.yaw_error, out.yaw_bound
            v[F["margin_outer"]], v[F["margin_inner"]] = out.margin_outer, out.margin_inner
            v[F["yaw_margin"]] = out.yaw_margin
            for i, k in enumerate(("d1_x", "d1_y", "d1_z")):
                v[F[k]] = out.d1_hat[i]
            for i, k in enumerate(("d2_p", "d2_q", "d2_r")):
                v[F[k]] = out.d2_hat[i]
            for i, k in enumerate(("e_x", "e_y", "e_z")):
                v[F[k]] = out.z_a1[i]
            for i, k in enumerate(("tau_x", "tau_y", "tau_z", "tau_k", "tau_m", "tau_n")):
                v[F[k]] = out.wrench[i]
            v[F["saturated"]], v[F["guard"]] = float(out.saturated), float(out.guard_active)
        v[F["mode"]] = int(sm.mode)
        v[F["armed"]] = float(sm.armed)
        v[F["rate_hz"]] = self._rate.value
        v[F["tick_us"]] = self.tick_us
        v[F["tick_us_max"]] = self.tick_us_max
        v[F["overruns"]] = self.sched.overruns if self.sched is not None else 0
        v[F["odom_age_s"]] = (now - self.last_rx) if self.last_odom is not None else math.inf
        v[F["odom_rate_hz"]] = self._odom_rate.value
        v[F["odom_rx"]] = self.odom_rx
        v[F["rej_total"]] = sum(self.rejected.values())
        for r in REJECT_REASONS:
            v[F["rej_" + r]] = self.rejected[r]
        v[F["bad_frames"]] = sum(lk.rx_error_total for lk in self.links)
        v[F["time_in_bounds_s"]] = self.time_in_bounds
        v[F["violations"]] = self.violations
        v[F["failsafes"]] = sm.failsafe_count
        v[F["ticks"]] = self.ticks
        v[F["law_ticks"]] = self.law_ticks
        v[F["cmd_tx_errors"]] = sum(o.failed for o in self.outputs)
        v[F["gcs_clients"]] = len(self.glink.clients) if self.glink is not None else 0
        v[F["fault"]] = telemetry.fault_code(sm.tripped if sm.tripped is not None else sm.fault)
        if self.can_outputs:
            v[F["can_link"]] = float(all(o.link_ok for o in self.can_outputs))
            mask, shift = 0, 0
            for o in self.can_outputs:
                mask |= o.esc_fault_mask << shift
                shift += o.n
            v[F["esc_fault_mask"]] = mask
            v[F["esc_status_rx"]] = sum(o.status_rx for o in self.can_outputs)
        return v

    def _send_telemetry(self, now: float):
        up = now - self._t0_wall
        esc = []
        for o in self.can_outputs:          # ESC status first: it also updates the fault mask
            self._esc_counter += 1
            esc.extend(telemetry.esc_messages(o.esc_report(), int(up * 1e6), self._esc_counter))
        msgs = telemetry.build(self.telemetry_values(now), int(up * 1e6), int(up * 1e3) & 0xFFFFFFFF,
                               self.last_cmd, self.cfg.telemetry.named_value_float)
        msgs.extend(esc)
        self.tick_us_max = 0.0
        for lk in self.tel_links:
            if lk.has_peer:
                for m in msgs:
                    lk.send(m)

    # ---- shutdown -----------------------------------------------------------------------------------
    def tick_percentiles(self) -> tuple[float, float]:
        h = self._tick_hist[: min(self.ticks, 4096)]
        if not h.size:
            return math.nan, math.nan
        p50, p99 = np.percentile(h, (50, 99))
        return round(float(p50), 1), round(float(p99), 1)

    def counters(self) -> dict:
        p50, p99 = self.tick_percentiles()
        return {
            "tick_us_p50": p50, "tick_us_p99": p99,
            "ticks": self.ticks, "law_ticks": self.law_ticks, "watchdog_ticks": self.watchdog_ticks,
            "odom_rx": self.odom_rx, "rejected": dict(self.rejected), "time_base_changes": self.time_base_changes,
            "backlog_corrections": self.backlog_corrections, "offset_rebases": self.offset_rebases,
            "bad_frames": {lk.name: dict(lk.rx_errors) for lk in self.links},
            "links": {lk.name: {"up": lk.up, "losses": lk.losses, "reopens": lk.reopens} for lk in self.links},
            "overruns": self.sched.overruns if self.sched else 0,
            "skipped": self.sched.skipped if self.sched else 0,
            "failsafes": self.safety.failsafe_count, "violations": self.violations,
            "loop_errors": self.loop_errors, "loop_errors_by": dict(self.loop_error_counts),
            "log_dropped": events_dropped(),
            "time_in_bounds_s": round(self.time_in_bounds, 6),
            "outputs": {o.name: o.counters() for o in self.outputs},
        }

    def _shutdown(self):
        for _ in range(3):
            self._send(self.neutral, self.last_time_usec or 0, False)
        self._statustext(SEV_NOTICE, "rtd: stopping, neutral thrust sent")
        import resource
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        event(log, "stopped", neutral_sent=True, maxrss_mb=round(rss, 1), **_flat(self.counters()))
        if self.ticklog is not None:
            self.ticklog.close()
        for o in self.outputs:
            o.close()
        self.close_links()


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out
