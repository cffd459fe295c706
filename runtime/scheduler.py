"""Fixed-rate deadline scheduling shared by rtd's wall clock and the SITL's realtime pacing."""
from __future__ import annotations

import math


class DeadlineScheduler:
    """Fixed-rate deadlines on an absolute grid t0 + k * period (no accumulation, so no drift).

    `deadline` is the time the current tick is due; `advance(now)` moves to the next tick after one has
    run: if `now` is already past that next deadline the tick overran: `overruns` += 1, the missed grid
    points are skipped (`skipped`), and the schedule continues on the same grid."""

    def __init__(self, period: float, start: float):
        if not period > 0:
            raise ValueError("period must be > 0")
        self.period = float(period)
        self.t0 = float(start)
        self.k = 0
        self.overruns = 0
        self.skipped = 0

    @property
    def deadline(self) -> float:
        return self.t0 + self.k * self.period

    def advance(self, now: float) -> float:
        k_next = self.k + 1
        if now > self.t0 + k_next * self.period:
            self.overruns += 1
            k_new = math.floor((now - self.t0) / self.period) + 1
            self.skipped += k_new - k_next
            k_next = k_new
        self.k = k_next
        return self.deadline
