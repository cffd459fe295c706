"""The arming / fail-safe state machine (odometry sanity checks: `wire.odometry`). Pure logic: no I/O, no clocks.

State machine (one `SafetyMachine.observe(now, fault)` per tick; `now` is the loop clock):

* ``armed`` is the operator's intent (COMMAND_LONG ARM_DISARM, or one auto-arm at start for SITL).
* ``tripped`` latches the first fault seen while armed (stale/missing/insane odometry, law exception,
  non-finite law output). While tripped the output is neutral.
* the latch clears only when odometry has been healthy for ``recovery_s`` without interruption *and*
  the daemon is still armed (``failsafe_disarms`` makes a fault also disarm, so a new arm is needed).
* mode: DISARMED (not armed), FAILSAFE (armed, tripped), ACTIVE (armed, not tripped): only ACTIVE runs
  the law and sends its commands; every other tick sends neutral.

`observe` and `arm`/`disarm` return `Event`s; the loop turns them into STATUSTEXT and log lines.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

from wire.telemetry import Fault


class Mode(IntEnum):
    DISARMED = 0
    ACTIVE = 1
    FAILSAFE = 2


class TimeBaseTracker:
    """Recognises a new time base of the odometry source among time-rejected messages.

    A message rejected for its time_usec (older than the last accepted one, or an implausible forward
    jump) is a *candidate*; CONFIRM candidates in a row (no accepted message between) that are
    self-consistent (same reset_counter, time_usec strictly increasing by at most `max_step_usec` each)
    confirm a new time base: `rejected` returns True for the last of them. A single wild time_usec is
    therefore rejected and forgotten, while a source that really restarted its clock is followed after
    `confirm` messages (the loop then trips the fail-safe and resets the law). A message with a changed
    reset_counter is a candidate in the same way (daemon.odometry_input), so one datagram with a new
    reset_counter, or a reset_counter flapping between two values, is rejected, not a new time base."""
    CONFIRM = 5                          # default of safety.time_base_confirm

    def __init__(self, max_step_usec: int, confirm: int = CONFIRM):
        self.max_step_usec = int(max_step_usec)
        self.confirm = int(confirm)
        self._cand: tuple | None = None     # (time_usec, reset_counter, count)

    def rejected(self, time_usec: int, reset_counter: int) -> bool:
        c = self._cand
        if c is not None and reset_counter == c[1] and 0 < time_usec - c[0] <= self.max_step_usec:
            n = c[2] + 1
        else:
            n = 1
        if n >= self.confirm:
            self._cand = None
            return True
        self._cand = (time_usec, reset_counter, n)
        return False

    def clear(self) -> None:
        self._cand = None


@dataclass(frozen=True)
class FaultReport:
    """A fault seen by a tick: its telemetry code and the operator text (STATUSTEXT, events)."""
    code: Fault
    text: str

    def __str__(self) -> str:
        return self.text


ODOMETRY_MISSING = FaultReport(Fault.ODOM_MISSING, "odometry missing")
NOT_YET_HEALTHY = FaultReport(Fault.NOT_HEALTHY, "odometry not yet healthy")


@dataclass(frozen=True)
class Event:
    kind: str        # armed | disarmed | failsafe | recovered | arm_rejected
    text: str        # operator-readable (STATUSTEXT)
    severity: int    # MAV_SEVERITY
    reset: bool = False   # the law must be reset before its next step


SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 4, 5, 6


class SafetyMachine:
    def __init__(self, recovery_s: float = 1.0, arm_healthy_s: float = 1.0, auto_arm: bool = False,
                 failsafe_disarms: bool = False):
        self.recovery_s = float(recovery_s)
        self.arm_healthy_s = float(arm_healthy_s)
        self.failsafe_disarms = bool(failsafe_disarms)
        self._auto_arm_pending = bool(auto_arm)
        self.armed = False
        self.tripped: FaultReport | None = None
        self.fault: FaultReport | None = ODOMETRY_MISSING
        self.healthy_since: float | None = None
        self.failsafe_count = 0
        self.now = -math.inf

    @classmethod
    def from_config(cls, safety, arming) -> "SafetyMachine":
        return cls(safety.recovery_s, arming.arm_healthy_s, arming.auto_arm, arming.failsafe_disarms)

    @property
    def mode(self) -> Mode:
        if not self.armed:
            return Mode.DISARMED
        return Mode.FAILSAFE if self.tripped is not None else Mode.ACTIVE

    @property
    def output_enabled(self) -> bool:
        return self.armed and self.tripped is None

    def healthy_for(self, now: float) -> float:
        return -math.inf if self.healthy_since is None else now - self.healthy_since

    @property
    def fault_code(self) -> Fault:
        """The telemetry `fault`: in fail-safe the fault that tripped it, else the fault now."""
        f = self.tripped if self.tripped is not None else self.fault
        return Fault.NONE if f is None else f.code

    def observe(self, now: float, fault: FaultReport | None) -> list[Event]:
        """One tick: `fault` is None when odometry is fresh and sane (and the law behaved)."""
        self.now = now
        self.fault = fault
        if fault is None:
            if self.healthy_since is None:
                self.healthy_since = now
        else:
            self.healthy_since = None
        ev: list[Event] = []
        if self.armed:
            if fault is not None and self.tripped is None:
                self.failsafe_count += 1
                self.tripped = fault
                ev.append(Event("failsafe", f"FAILSAFE {fault.text}; neutral", SEV_CRITICAL))
                if self.failsafe_disarms:
                    self.armed = False
                    self.tripped = None
                    ev.append(Event("disarmed", "disarmed by fail-safe; arm to resume", SEV_WARNING))
            elif (self.tripped is not None and fault is None
                  and self.healthy_for(now) >= self.recovery_s - 1e-9):
                self.tripped = None
                ev.append(Event("recovered", f"recovered: healthy {self.recovery_s:g} s, control on",
                                SEV_NOTICE, reset=True))
        elif self._auto_arm_pending and fault is None and self.healthy_for(now) >= self.arm_healthy_s - 1e-9:
            self._auto_arm_pending = False
            self.armed = True
            ev.append(Event("armed", "armed (auto)", SEV_INFO, reset=True))
        return ev

    def arm(self, now: float, force: bool = False) -> tuple[bool, list[Event]]:
        """Operator arm request. Returns (accepted, events)."""
        if self.armed:
            return True, []
        self._auto_arm_pending = False
        healthy = self.fault is None and self.healthy_for(now) >= self.arm_healthy_s - 1e-9
        if not healthy and not force:
            why = self.fault.text if self.fault is not None else f"odometry healthy < {self.arm_healthy_s:g} s"
            return False, [Event("arm_rejected", f"arm rejected: {why}", SEV_WARNING)]
        self.armed = True
        self.tripped = None if healthy else (self.fault or NOT_YET_HEALTHY)
        text = "armed" if healthy else f"armed (forced), neutral until healthy: {self.tripped.text}"
        return True, [Event("armed", text, SEV_INFO, reset=True)]

    def disarm(self) -> tuple[bool, list[Event]]:
        self._auto_arm_pending = False
        if not self.armed:
            return True, []
        self.armed = False
        self.tripped = None
        return True, [Event("disarmed", "disarmed", SEV_INFO)]
