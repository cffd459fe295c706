"""Prescribed-time funnels: sqrt(eps(t)) = rho_inf + (rho_0 - rho_inf) e^{-lambda (t - t0)} (paper, below (5)
and (9)).

The shell radius rho(t) shrinks from rho_0 to rho_inf (the paper's printed rho_inf > rho_0 is a typo:
Table I has rho_01 = 3 > rho_inf1 = 0.5). eps = rho^2 and its first two time derivatives are exact.
`t0` is the time the funnel (re)starts: 0 for the configured funnel, the switch time t_s for a funnel
restarted by a reference switch (`restarted`, docs/control-law.md#switching-references-at-run-time).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace


@dataclass(frozen=True)
class Funnel:
    rho_0: float
    rho_inf: float
    lam: float
    t0: float = 0.0

    def __post_init__(self):
        if not (self.rho_0 > 0 and self.rho_inf > 0 and self.lam >= 0):
            raise ValueError("funnel: rho_0, rho_inf must be > 0 and lambda >= 0")
        if not math.isfinite(self.t0):
            raise ValueError("funnel: t0 must be finite")

    def rho(self, t: float) -> float:
        return self.rho_inf + (self.rho_0 - self.rho_inf) * math.exp(-self.lam * (t - self.t0))

    def eps(self, t: float) -> tuple[float, float, float]:
        """(eps, eps_dot, eps_ddot) with eps = rho^2."""
        e = math.exp(-self.lam * (t - self.t0))
        d = self.rho_0 - self.rho_inf
        rho = self.rho_inf + d * e
        rho_d = -self.lam * d * e
        rho_dd = self.lam * self.lam * d * e
        return rho * rho, 2.0 * rho * rho_d, 2.0 * (rho_d * rho_d + rho * rho_dd)

    def restarted(self, t_s: float, rho_0: float) -> "Funnel":
        """The same funnel (rho_inf, lambda) started again at t_s from radius rho_0 (>= rho_inf)."""
        if not rho_0 >= self.rho_inf:
            raise ValueError("funnel: a restart radius must be >= rho_inf")
        return replace(self, rho_0=float(rho_0), t0=float(t_s))
