"""rtd's odometry input: sanity (`wire.odometry.check_odometry`), time base, backlog correction, freshness.

`OdometryInput.on_message(m, rx, backlog)` judges one received ODOMETRY; `fault(now)` is the odometry part
of a tick's fault (None when fresh and sane); `state()` the accepted (eta, nu) as arrays, `state_f()` as
tuples of floats (the tick's path). No I/O besides events.

Rules besides the per-message checks (docs/daemon.md, *Faults and exits*):

* insane window: `safety.insane_trip_count` insane ODOMETRY received within `safety.insane_window_s`
  trip the fail-safe at the next tick even when a sane one arrived after them (default 1 in 1 s: every
  insane message is a fault, never hidden by a good one 1 ms later).
* new time base: a changed reset_counter is a candidate like a time jump (`TimeBaseTracker`): it becomes
  the new time base only after `safety.time_base_confirm` self-consistent messages in a row; until then,
  and for a reset_counter that flaps, the messages are rejected (`time`) and counted.

Clocks: in lockstep the receipt time is the freshness base as received; on the wall clock it is
backlog-corrected (`_backlog_corrected`), so messages that waited in a queue on our side are never fresh.

Sources (``odometry.source``): "odometry" takes ODOMETRY (#331) as it arrives (PX4, DVL/INS bridges, the
SITL). "ardupilot" (`ArduPilotOdometry`) joins ATTITUDE_QUATERNION (#31) and LOCAL_POSITION_NED (#32) by
time_boot_ms (`wire.ardupilot.OdometryJoin`) into an ODOMETRY with the velocity in the body frame, which
then takes exactly the ODOMETRY path (same checks, freshness, time base). While attitude arrives but no
LOCAL_POSITION_NED ever did, the odometry fault says the autopilot has no EKF origin yet.

Streams (``odometry.streams``): "joined" is the above; "split" (`SplitOdometryInput`) takes attitude and
rates from ATTITUDE_QUATERNION and position and body velocity from ODOMETRY with q[0] = NaN, each an
`OdometryInput` of its own with its part of the checks (`wire.odometry.check_attitude_part`,
`check_position_part`). With the estimator on, `PositionOutage` (the position-variance rule) judges the
position on the estimate's 3 sqrt(P_00), grown since the last position sample: above the final shell's
margin the guarantee is not assured (a warning; the law flies on the dead-reckoned estimate), above
`estimator.max_position_uncertainty_m` (default: the final outer radius) the position is lost (a fault:
the fail-safe) (docs/daemon.md, *Position outage*).
"""
from __future__ import annotations

import logging
import math
from collections import deque

from daemon.safety import FaultReport, TimeBaseTracker
from runtime.events import event
from wire import ardupilot as ap
from wire.mavlink import NAN21, M
from tracking.estimator import PositionCovariance
from wire.odometry import (INSANE, REJ_TIME, REJECT_REASONS, AttitudeSample, OdometryLimits, check_attitude_part,
                           check_odometry, check_position_part, odometry_state, odometry_state_f, reason_key,
                           split_state_f)
from wire.telemetry import Fault

log = logging.getLogger("rtd")
OFFSET_LEAK = 1e-3               # wall clock: the source-clock offset baseline may rise 1 ms per s (1000 ppm)
OFFSET_REBASE_S = 1.0            # a constant extra delay that lasts this long is a clock offset change, not a backlog
TIME_BASE_CHANGED = FaultReport(Fault.ODOM_INSANE, "odometry time base changed")
MISSING = FaultReport(Fault.ODOM_MISSING, "odometry missing")
INSANE_TICK = FaultReport(Fault.ODOM_INSANE, "odometry rejected: insane")
NO_EKF_ORIGIN = FaultReport(Fault.ODOM_MISSING, "odometry missing: the autopilot has no EKF origin yet "
                                               "(no LOCAL_POSITION_NED)")
NO_ATTITUDE = FaultReport(Fault.ODOM_MISSING, "odometry missing: no ATTITUDE_QUATERNION from the autopilot")


class SourceState:
    """States of the ArduPilot odometry source (also the text of their STATUSTEXT)."""
    WAITING = "waiting for ATTITUDE_QUATERNION + LOCAL_POSITION_NED"
    NO_ORIGIN = "autopilot has no EKF origin yet: no LOCAL_POSITION_NED, no odometry"
    STREAMING = "odometry from ATTITUDE_QUATERNION + LOCAL_POSITION_NED"


class ArduPilotOdometry:
    """ATTITUDE_QUATERNION + LOCAL_POSITION_NED of the autopilot -> ODOMETRY messages (see module text).

    `on_message(m)` returns the ODOMETRY of a completed pair (source system/component of the autopilot,
    so links.odometry_system applies) or None; `state` is a `SourceState`; `state_change()` gives the
    new state once after each change (the loop announces it)."""
    MSG_IDS = (M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)

    def __init__(self, tolerance_ms: int = 5):
        self.join = ap.OdometryJoin(tolerance_ms)
        self.attitude_rx = 0
        self.position_rx = 0
        self.state = SourceState.WAITING
        self._reported = SourceState.WAITING

    def missing_fault(self) -> FaultReport:
        if self.attitude_rx and not self.position_rx:
            return NO_EKF_ORIGIN
        return NO_ATTITUDE if not self.attitude_rx else MISSING

    def on_message(self, m):
        if m.get_msgId() == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            self.attitude_rx += 1
            j = self.join.add_attitude(ap.attitude_of(m))
        else:
            self.position_rx += 1
            j = self.join.add_position(ap.position_of(m))
        if self.position_rx:
            self.state = SourceState.STREAMING
        elif self.attitude_rx:
            self.state = SourceState.NO_ORIGIN
        if j is None:
            return None
        f = ap.odometry_fields(j)
        o = M.MAVLink_odometry_message(f["time_usec"], f["frame_id"], f["child_frame_id"], f["x"], f["y"], f["z"],
                                       f["q"], f["vx"], f["vy"], f["vz"], f["rollspeed"], f["pitchspeed"],
                                       f["yawspeed"], NAN21, NAN21, 0, M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 0)
        o._header.srcSystem, o._header.srcComponent = m.get_srcSystem(), m.get_srcComponent()
        return o

    def state_change(self) -> str | None:
        if self.state == self._reported:
            return None
        self._reported = self.state
        return self.state

    def counters(self) -> dict:
        return {"attitude_rx": self.attitude_rx, "position_rx": self.position_rx, "pairs": self.join.pairs,
                "unpaired": self.join.unpaired}


class PositionOutage:
    """The position-variance rule (docs/daemon.md, *Position outage*): the estimator's translational
    covariance, carried by its own recursion (`tracking.estimator.PositionCovariance`, fed the source times of
    the accepted position samples), grows while none arrives. Two levels of 3 sqrt(P_00) after `age` s
    without a sample: above `warn_m` (the final shell's margin) the guarantee is not assured, a warning
    (`position_uncertain`, a STATUSTEXT in `notices`) while the law flies on the dead-reckoned estimate;
    above `limit_m` `fault(age)` is the position-lost fault (the fail-safe). The next sample clears both
    (`position_restored`, `position_certain`). `latency_s` (the declared odometry.latency_s) is added to
    every age: the sample was measured that much before it arrived, and the law's estimate is carried to
    that much after the sample's time (lockstep: now = the tick's time + latency)."""

    def __init__(self, spec, limit_m: float, warn_m: float | None = None, latency_s: float = 0.0):
        self.spec = spec
        self.limit = float(limit_m)
        self.warn = self.limit if warn_m is None else min(float(warn_m), self.limit)
        self.latency = float(latency_s)
        self.cov = PositionCovariance(spec)
        self.lost = False
        self.uncertain = False
        self.losses = 0                       # transitions to lost
        self.uncertain_episodes = 0           # transitions above the warning level
        self.uncertain_s = 0.0                # the longest episode above it (s without position at its end)
        self.sigma3 = math.inf                # 3 sqrt(P_00) at the last judgement
        self.sigma3_max = 0.0                 # the largest judged while not lost (how close it came)
        self.notices: list[tuple[bool, str]] = []   # (warning?, text) for STATUSTEXT, drained by the loop

    def restart(self) -> None:
        """A new time base: the sample times start again."""
        self.cov = PositionCovariance(self.spec)

    def sample(self, t_src_s: float) -> None:
        self.cov.sample(t_src_s)

    @classmethod
    def from_config(cls, cfg) -> "PositionOutage":
        return cls(cfg.estimator, cfg.position_limit_m, cfg.position_warn_m, cfg.odometry.latency_s)

    def fault(self, age: float) -> FaultReport | None:
        """Judge 3 sqrt(P_00) `age` s after the last sample's arrival (plus `latency`: since its measurement)."""
        c = self.cov
        age = max(0.0, age) + self.latency
        s3 = c.sigma3(c.t + age) if c.t is not None else math.inf
        self.sigma3 = s3
        if s3 > self.warn and c.t is not None:
            if not self.uncertain:
                self.uncertain = True
                self.uncertain_episodes += 1
                event(log, "position_uncertain", logging.WARNING, uncertainty_m=round(s3, 4),
                      margin_m=round(self.warn, 4), age_s=round(age, 3))
                self.notices.append((True, f"rtd: position uncertain {s3:.3f} m > shell margin {self.warn:.3f} m "
                                           f"({age:.2f} s without position): guarantee not assured, dead reckoning"))
            self.uncertain_s = max(self.uncertain_s, age)
        elif self.uncertain:
            self.uncertain = False
            event(log, "position_certain", uncertainty_m=round(s3, 4), margin_m=round(self.warn, 4))
            self.notices.append((False, f"rtd: position back within the shell margin ({s3:.3f} m)"))
        if s3 > self.limit:
            if not self.lost:
                self.lost = True
                self.losses += 1
                event(log, "position_lost", logging.WARNING, uncertainty_m=round(s3, 4), limit_m=round(self.limit, 4),
                      age_s=round(age, 3))
            return FaultReport(Fault.ODOM_STALE, f"position lost: uncertainty {s3:.4f} m > limit {self.limit:.4f} m "
                                                 f"({age:.2f} s without position)")
        if self.lost:
            self.lost = False
            event(log, "position_restored", uncertainty_m=round(s3, 4), limit_m=round(self.limit, 4))
        elif s3 > self.sigma3_max:
            self.sigma3_max = s3
        return None

    def counters(self) -> dict:
        return {"position_lost": self.losses, "position_sigma3_max_m": round(self.sigma3_max, 6),
                "position_limit_m": round(self.limit, 6), "position_uncertain": self.uncertain_episodes,
                "position_uncertain_max_s": round(self.uncertain_s, 3), "position_warn_m": round(self.warn, 6)}


class Ema:
    """Exponential moving average (NaN until the first sample)."""

    def __init__(self, alpha: float = 0.05):
        self.alpha = alpha
        self.value = math.nan

    def add(self, x: float):
        self.value = x if math.isnan(self.value) else self.value + self.alpha * (x - self.value)


class OdometryInput:
    def __init__(self, limits: OdometryLimits, timeout_s: float, max_jump_usec: int, lockstep: bool,
                 insane_trip_count: int = 1, insane_window_s: float = 1.0,
                 time_base_confirm: int = TimeBaseTracker.CONFIRM, check=check_odometry):
        self.check = check                      # the per-message sanity check (wire.odometry)
        self.limits = limits
        self.timeout = float(timeout_s)
        self.max_jump_usec = int(max_jump_usec)
        self.lockstep = bool(lockstep)
        self.last = None                        # last accepted ODOMETRY message
        self.last_rx = -math.inf                # its receipt time, backlog-corrected
        self._last_rx_wall = -math.inf          # ... as received
        self._off_min: float | None = None      # wall clock: min over messages of (rx - time_usec), leaky
        self._excess_since: float | None = None
        self.last_time_usec: int | None = None
        self.last_reset: int | None = None
        self.insane: str | None = None          # reason of the last message if it was insane
        self.rx = 0                             # accepted
        self.rejected = {r: 0 for r in REJECT_REASONS}
        self.backlog_corrections = 0            # accepted ODOMETRY judged older than its receipt
        self.offset_rebases = 0
        self.time_base_changes = 0
        self.last_age = math.inf
        self.rate = Ema()
        self._timebase = TimeBaseTracker(self.max_jump_usec, time_base_confirm)
        self.insane_trip_count = int(insane_trip_count)
        self.insane_window_s = float(insane_window_s)
        self._insane_rx: deque = deque()        # receipt times of the insane ODOMETRY in the window
        self._insane_trip: str | None = None    # the window rule fired: reason, until the next fault()
        self.insane_trips = 0                   # ticks faulted by the window rule although the last was sane
        self.reset_counter_rejected = 0         # messages with a changed, not (yet) confirmed reset_counter
        self.last_rejected: str | None = None   # rejection key of the last message (None: accepted)
        self._time_base_fault = False
        self._reset_request = False
        self._state = None
        self._state_f = None
        self._last_read = math.inf              # last read of the vehicle link (for the backlog evidence)
        self.source: ArduPilotOdometry | None = None   # odometry.source = "ardupilot"
        self.outage: PositionOutage | None = None       # [estimator] on: the position-variance rule
        self.judge_age = True                   # stale after `timeout` (split: not the position stream)
        self.label = "odometry"                 # of the fault texts (split: "attitude", "position")
        self.missing = MISSING
        self.pace: OdometryInput | None = None  # lockstep, split: the tick's stream (the time a gap may jump)

    @classmethod
    def from_config(cls, cfg) -> "OdometryInput":
        s = cfg.safety
        if cfg.split:
            return SplitOdometryInput(cfg)
        o = cls(OdometryLimits.from_config(s, cfg.links.odometry_system), s.freshness_timeout_s,
                 int(s.max_time_jump_s * 1e6), cfg.lockstep, s.insane_trip_count, s.insane_window_s,
                 s.time_base_confirm)
        if cfg.odometry.source == "ardupilot":
            o.source = ArduPilotOdometry(cfg.odometry.join_tolerance_ms)
        if cfg.outage_rule:
            o.outage = PositionOutage.from_config(cfg)
        return o

    def reconfigure(self, cfg) -> None:
        """Take a new configuration's limits, timeout and position limit (the daemon's `reconfigure`)."""
        self.limits = OdometryLimits.from_config(cfg.safety, cfg.links.odometry_system)
        self.timeout = cfg.safety.freshness_timeout_s
        if not cfg.outage_rule:
            self.outage = None
        elif self.outage is None or self.outage.spec != cfg.estimator:
            self.outage = PositionOutage.from_config(cfg)
        else:
            self.outage.limit = cfg.position_limit_m
            self.outage.warn = min(cfg.position_warn_m, cfg.position_limit_m)
            self.outage.latency = cfg.odometry.latency_s

    @property
    def msg_ids(self) -> tuple:
        """The message ids of the vehicle link this input reads."""
        return ArduPilotOdometry.MSG_IDS if self.source is not None else (M.MAVLINK_MSG_ID_ODOMETRY,)

    @property
    def tick_msg_id(self) -> int:
        """The message that completes a sample (counted for the backlog evidence)."""
        return M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION if self.source is not None else M.MAVLINK_MSG_ID_ODOMETRY

    # ---- input ----------------------------------------------------------------------------------------
    def read_backlog(self, rx: float, n_odometry: int) -> bool:
        """A read of the vehicle link at `rx` that returned `n_odometry` ODOMETRY: is there evidence of a
        queue on our side (several ODOMETRY in one read, or a gap in our reading beyond the timeout)?"""
        backlog = rx - self._last_read > self.timeout or n_odometry > 1
        self._last_read = rx
        return backlog

    def on_message(self, m, rx: float, backlog: bool = False) -> tuple[bool, bool]:
        """Judge one ODOMETRY received at `rx` (`backlog`: evidence of a queue on our side).
        Returns (accepted, insane); a message that is neither (duplicate, out of order) is ignored."""
        jump = self.max_jump_usec             # wall clock: plus the wall time since the last accepted one
        if not self.lockstep and self._last_rx_wall > -math.inf:
            jump += int(max(0.0, rx - self._last_rx_wall) * 1e6)
        elif self.pace is not None and self.pace.last_time_usec is not None and self.last_time_usec is not None:
            jump += max(0, self.pace.last_time_usec - self.last_time_usec)   # lockstep: the ticks' time since
        reason = self.check(m, self.last_time_usec, self.last_reset, self.limits, jump)
        self.last_rejected = None
        new_base = False
        if reason is None and self.last_reset is not None and m.reset_counter != self.last_reset:
            # a changed reset_counter: a candidate for a new time base, confirmed like a time jump
            if self._timebase.rejected(m.time_usec, m.reset_counter):
                new_base = True
            else:
                self.rejected[REJ_TIME] = self.rejected.get(REJ_TIME, 0) + 1
                self.reset_counter_rejected += 1
                self.last_rejected = REJ_TIME
                return False, False
        elif reason is not None:
            key = reason_key(reason)
            if key == REJ_TIME and self._timebase.rejected(m.time_usec, m.reset_counter):
                new_base = True               # `time_base_confirm` self-consistent messages on another time base
            else:
                self.rejected[key] = self.rejected.get(key, 0) + 1
                self.last_rejected = key
                if key in INSANE:
                    if self.insane is None:
                        event(log, "odometry_rejected", logging.WARNING, reason=reason, time_usec=m.time_usec)
                    self.insane = reason
                    self._insane_window(reason, rx)
                    return False, True
                return False, False
        self._timebase.clear()
        if new_base:
            self.time_base_changes += 1
            self._time_base_fault = True      # one tick of fault: fail-safe, recovery resets law + observer
            self._reset_request = True
            event(log, "time_base_changed", logging.WARNING, time_usec=m.time_usec, previous=self.last_time_usec,
                  reset_counter=m.reset_counter)
        if self._last_rx_wall > -math.inf:
            dt = rx - self._last_rx_wall
            if dt > 0:
                self.rate.add(1.0 / dt)
        self.insane = None
        self.last = m
        self._state = self._state_f = None
        self.last_rx = rx if self.lockstep else self._backlog_corrected(m.time_usec * 1e-6, rx, new_base, backlog)
        self._last_rx_wall = rx
        self.last_time_usec = m.time_usec
        self.last_reset = m.reset_counter
        self.rx += 1
        if self.outage is not None:
            if new_base:
                self.outage.restart()
            self.outage.sample(m.time_usec * 1e-6)
        return True, False

    def _insane_window(self, reason: str, rx: float) -> None:
        """Count an insane ODOMETRY received at `rx`: `insane_trip_count` within `insane_window_s` latch a
        fault for the next tick (cleared by that tick, not by a sane message that follows)."""
        w = self._insane_rx
        w.append(rx)
        while w and rx - w[0] > self.insane_window_s:
            w.popleft()
        if len(w) >= self.insane_trip_count:
            w.clear()
            self._insane_trip = reason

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

    # ---- for the tick -----------------------------------------------------------------------------------
    def take_reset_request(self) -> bool:
        """True once after a time base change: the law must be reset before its next step."""
        r, self._reset_request = self._reset_request, False
        return r

    def fault(self, now: float, outage_age: float | None = None) -> FaultReport | None:
        """The odometry fault at `now` (a time base change is a fault for one tick). With the position
        rule (`outage`), its age is `outage_age` (default: the age on our clock, as the freshness)."""
        if self._time_base_fault:
            self._time_base_fault = False
            return TIME_BASE_CHANGED if self.label == "odometry" else \
                FaultReport(Fault.ODOM_INSANE, f"{self.label} time base changed")
        trip, self._insane_trip = self._insane_trip, None
        if self.insane is not None:
            return FaultReport(Fault.ODOM_INSANE, f"{self.label} rejected: {reason_key(self.insane)}")
        if trip is not None:                  # insane ones in the window, a sane one after them
            self.insane_trips += 1
            return FaultReport(Fault.ODOM_INSANE, f"{self.label} rejected: {reason_key(trip)} "
                                                  f"({self.insane_trip_count} in {self.insane_window_s:g} s)")
        if self.last is None:
            return self.source.missing_fault() if self.source is not None else self.missing
        age = now - self.last_rx
        self.last_age = age
        if self.judge_age and age > self.timeout:
            return FaultReport(Fault.ODOM_STALE, f"{self.label} stale {age:.3f} s")
        if self.outage is not None:
            return self.outage.fault(age if outage_age is None else outage_age)
        return None

    def stale(self, now: float) -> bool:
        """Something was received once and nothing since for longer than the timeout (lockstep watchdog)."""
        return self.last is not None and now - self.last_rx > self.timeout

    def age(self, now: float) -> float:
        return (now - self.last_rx) if self.last is not None else math.inf

    def state(self):
        """(eta, nu) of the last accepted message as arrays (cached until the next one)."""
        if self._state is None:
            self._state = odometry_state(self.last)
        return self._state

    def state_f(self) -> tuple[tuple, tuple]:
        """(eta, nu) of the last accepted message as tuples of floats (the tick's path: no arrays; cached)."""
        if self._state_f is None:
            self._state_f = odometry_state_f(self.last)
        return self._state_f

    def counters(self) -> dict:
        c = {"odom_rx": self.rx, "rejected": dict(self.rejected), "time_base_changes": self.time_base_changes,
             "backlog_corrections": self.backlog_corrections, "offset_rebases": self.offset_rebases,
             "insane_trips": self.insane_trips, "reset_counter_rejected": self.reset_counter_rejected}
        if self.source is not None:
            c["ardupilot"] = self.source.counters()
        if self.outage is not None:
            c.update(self.outage.counters())
        return c


NO_ATTITUDE_STREAM = FaultReport(Fault.ODOM_MISSING, "odometry missing: no ATTITUDE_QUATERNION (attitude stream)")
NO_POSITION_STREAM = FaultReport(Fault.ODOM_MISSING, "odometry missing: no position ODOMETRY (position stream)")


class SplitOdometryInput:
    """`odometry.streams = "split"` (docs/daemon.md, *Split streams*): the attitude stream (ATTITUDE_QUATERNION,
    seen as `wire.odometry.AttitudeSample`) and the position stream (ODOMETRY with q[0] = NaN), each judged
    by an `OdometryInput` of its own: its part of the ODOMETRY checks (`check_attitude_part`,
    `check_position_part`), its own time base, insane window and backlog-corrected receipt time. The
    attitude stream is the tick's (lockstep: a tick per accepted ATTITUDE_QUATERNION) and is stale after
    `safety.freshness_timeout_s`; the position stream is lost by the position-variance rule
    (`PositionOutage`), its age the source-time gap to the attitude in lockstep, the wall time since its
    receipt otherwise. The same interface as `OdometryInput` for the loop, telemetry and missions."""
    source = None
    MSG_IDS = (M.MAVLINK_MSG_ID_ODOMETRY, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)

    def __init__(self, cfg):
        s = cfg.safety
        lim = OdometryLimits.from_config(s, cfg.links.odometry_system)

        def stream(check, label, missing):
            o = OdometryInput(lim, s.freshness_timeout_s, int(s.max_time_jump_s * 1e6), cfg.lockstep,
                              s.insane_trip_count, s.insane_window_s, s.time_base_confirm, check=check)
            o.label, o.missing = label, missing
            return o

        self.att = stream(check_attitude_part, "attitude", NO_ATTITUDE_STREAM)
        self.pos = stream(check_position_part, "position", NO_POSITION_STREAM)
        self.pos.judge_age = False
        self.pos.pace = self.att
        self.pos.outage = PositionOutage.from_config(cfg)
        self.lockstep = cfg.lockstep
        self.msg_ids = self.MSG_IDS
        self.tick_msg_id = M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
        self.last_is_tick = False               # the last message judged was the tick's stream's
        self._state = self._state_f = None
        self._seen = (-1, -1)                   # (att.rx, pos.rx) of the cached state

    def reconfigure(self, cfg) -> None:
        for o in (self.att, self.pos):
            o.limits = OdometryLimits.from_config(cfg.safety, cfg.links.odometry_system)
            o.timeout = cfg.safety.freshness_timeout_s
        self.pos.outage.limit = cfg.position_limit_m
        self.pos.outage.warn = min(cfg.position_warn_m, cfg.position_limit_m)
        self.pos.outage.latency = cfg.odometry.latency_s

    # ---- the interface of OdometryInput ----------------------------------------------------------------
    @property
    def limits(self) -> OdometryLimits:
        return self.att.limits

    @property
    def timeout(self) -> float:
        return self.att.timeout

    @property
    def last(self):
        """The attitude sample once both streams have given one (None before)."""
        return self.att.last if self.pos.last is not None else None

    @property
    def last_time_usec(self) -> int | None:
        """The attitude stream's (the ticks' time)."""
        return self.att.last_time_usec

    @property
    def last_rx(self) -> float:
        return self.att.last_rx

    @property
    def rx(self) -> int:
        return self.att.rx + self.pos.rx

    @property
    def rate(self) -> Ema:
        return self.att.rate

    @property
    def last_rejected(self) -> str | None:
        return self.att.last_rejected if self.last_is_tick else self.pos.last_rejected

    @property
    def rejected(self) -> dict:
        return {k: self.att.rejected.get(k, 0) + self.pos.rejected.get(k, 0) for k in REJECT_REASONS}

    @property
    def outage(self) -> PositionOutage:
        return self.pos.outage

    def read_backlog(self, rx: float, n_attitude: int) -> bool:
        return self.att.read_backlog(rx, n_attitude)

    def on_message(self, m, rx: float, backlog: bool = False) -> tuple[bool, bool]:
        """Judge an ATTITUDE_QUATERNION (attitude stream) or an ODOMETRY (position stream)."""
        if m.get_msgId() == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            self.last_is_tick = True
            return self.att.on_message(AttitudeSample(m), rx, backlog)
        self.last_is_tick = False
        return self.pos.on_message(m, rx, backlog)

    def take_reset_request(self) -> bool:
        a, p = self.att.take_reset_request(), self.pos.take_reset_request()
        return a or p

    def position_age(self, now: float) -> float:
        """Since the last position sample: the source-time gap to the attitude sample (lockstep: the tick's
        time), else the wall time since its (backlog-corrected) receipt."""
        if self.lockstep:
            if self.att.last_time_usec is None or self.pos.last_time_usec is None:
                return 0.0
            return max(0.0, (self.att.last_time_usec - self.pos.last_time_usec) * 1e-6)
        return max(0.0, now - self.pos.last_rx)

    def fault(self, now: float) -> FaultReport | None:
        """The attitude stream's fault (freshness by the timeout), else the position stream's (the
        position-variance rule)."""
        f = self.att.fault(now)
        if f is not None:
            self.pos.fault(now, self.position_age(now))     # its one-tick latches are consumed too
            return f
        return self.pos.fault(now, self.position_age(now))

    def stale(self, now: float) -> bool:
        return self.att.stale(now)

    def age(self, now: float) -> float:
        """Of the older part (telemetry `odom_age_s`)."""
        return max(self.att.age(now), self.pos.age(now))

    def _cache(self):
        seen = (self.att.rx, self.pos.rx)
        if seen != self._seen:
            self._seen, self._state, self._state_f = seen, None, None

    def state_f(self) -> tuple[tuple, tuple]:
        """(eta, nu): position and velocity of the position stream, attitude and rates of the attitude's."""
        self._cache()
        if self._state_f is None:
            self._state_f = split_state_f(self.pos.last, self.att.last)
        return self._state_f

    def state(self):
        self._cache()
        if self._state is None:
            import numpy as np
            eta, nu = self.state_f()
            self._state = np.array(eta), np.array(nu)
        return self._state

    def counters(self) -> dict:
        c = {"odom_rx": self.rx, "rejected": self.rejected,
             "time_base_changes": self.att.time_base_changes + self.pos.time_base_changes,
             "backlog_corrections": self.att.backlog_corrections + self.pos.backlog_corrections,
             "offset_rebases": self.att.offset_rebases + self.pos.offset_rebases,
             "insane_trips": self.att.insane_trips + self.pos.insane_trips,
             "reset_counter_rejected": self.pos.reset_counter_rejected,
             "streams": {"attitude_rx": self.att.rx, "position_rx": self.pos.rx,
                         "attitude_rejected": dict(self.att.rejected), "position_rejected": dict(self.pos.rejected)}}
        c.update(self.pos.outage.counters())
        return c
