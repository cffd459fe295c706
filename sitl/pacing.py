"""How `rt-sitl serve` paces its steps: the pacing half of the one SITL step loop (`sitl.serve.SitlServer`).

Per step k the loop asks the pacing policy three things:

* `collect_deadline()`: until when to take in commands *before* sending step k's ODOMETRY (None: do not
  wait, only what is already pending);
* `answer_wait_s`: how long to wait for the command answering that ODOMETRY;
* `no_answer(sent, status)`: whether a step without an answer counts `missing`, and its status code.

`Lockstep`  the plant waits for the daemon: up to `timeout_s` for the answer, a timeout counts `missing`
            (status `missing`), a dropped ODOMETRY is no question and so no missing answer. Commands that
            answer no ODOMETRY of the step are `late` and dropped (`keeps_newest` False).
`Realtime`  wall-clock paced on a fixed grid (`runtime.scheduler.DeadlineScheduler`): commands are taken in
            until the step's deadline, the answer is waited for at most 0.8 of a period (the rest is for the
            plant step), every step without an answer counts `missing` and holds the newest command (status
            `held` unless the ODOMETRY was dropped). A command that answers no ODOMETRY of the step is
            `late` but, being the newest, applied (`keeps_newest` True). A step that overran the grid
            (the machine was busy) does not stop the physics: `catch_up()` is the number of grid periods
            it skipped, which the loop integrates with the held command (status `held`, counted missing,
            no odometry sent for them), so simulated time keeps up with the wall clock (rtf 1) as a real
            vehicle's would.
"""
from __future__ import annotations

import enum

from runtime.scheduler import DeadlineScheduler

#: the realtime answer wait is at most this fraction of a period (the rest is for the plant step)
REALTIME_WAIT_FRACTION = 0.8


class StepStatus(enum.IntEnum):
    """Status of one SITL step in the truth record (`status` column; `meta.status_codes`)."""
    OK = 0           # ODOMETRY sent, its answer applied
    MISSING = 1      # lockstep: ODOMETRY sent, no answer within the timeout; the last command held
    DROPPED = 2      # the scenario's [sensors] dropout: no ODOMETRY sent; the last command held
    HELD = 3         # realtime: ODOMETRY sent, no answer in the period; the newest command held
    IDLE = 4         # no odometry due this step (--autopilot: none requested / no EKF origin; [sensors] rate, latency)


class Lockstep:
    name = "lockstep"
    keeps_newest = False

    def __init__(self, timeout_s: float):
        self.answer_wait_s = float(timeout_s)
        self.overruns = 0

    def start(self, now: float) -> None:
        pass

    def collect_deadline(self) -> float | None:
        return None

    def no_answer(self, sent: bool, status: StepStatus) -> tuple[bool, StepStatus]:
        return (True, StepStatus.MISSING) if sent else (False, status)

    def end_step(self, now: float) -> None:
        pass

    def catch_up(self) -> int:
        return 0


class Realtime:
    name = "realtime"
    keeps_newest = True

    def __init__(self, period_s: float, timeout_s: float):
        self.period_s = float(period_s)
        self.answer_wait_s = min(float(timeout_s), REALTIME_WAIT_FRACTION * self.period_s)
        self.sched: DeadlineScheduler | None = None
        self._behind = 0

    def start(self, now: float) -> None:
        self.sched = DeadlineScheduler(self.period_s, now)
        self._behind = 0

    def collect_deadline(self) -> float | None:
        return self.sched.deadline

    def no_answer(self, sent: bool, status: StepStatus) -> tuple[bool, StepStatus]:
        return True, (StepStatus.HELD if status == StepStatus.OK else status)

    def end_step(self, now: float) -> None:
        before = self.sched.skipped
        self.sched.advance(now)
        self._behind += self.sched.skipped - before

    def catch_up(self) -> int:
        """Grid periods skipped by overruns since the last call (the plant still has to live through them)."""
        n, self._behind = self._behind, 0
        return n

    @property
    def overruns(self) -> int:
        return self.sched.overruns if self.sched is not None else 0


MODES = ("lockstep", "realtime")


def make_pacing(mode: str, period_s: float, timeout_s: float):
    if mode == "lockstep":
        return Lockstep(timeout_s)
    if mode == "realtime":
        return Realtime(period_s, timeout_s)
    raise ValueError(f"mode: expected lockstep or realtime, got {mode!r}")
