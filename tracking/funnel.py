"""Prescribed-time funnels: sqrt(eps(t)) = rho_inf + (rho_0 - rho_inf) e^{-lambda t} (paper, below (5) and (9)).

The shell radius rho(t) shrinks from rho_0 to rho_inf (the paper's printed rho_inf > rho_0 is a typo:
Table I has rho_01 = 3 > rho_inf1 = 0.5). eps = rho^2 and its first two time derivatives are exact.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Funnel:
    rho_0: float
    rho_inf: float
    lam: float

    def __post_init__(self):
        if not (self.rho_0 > 0 and self.rho_inf > 0 and self.lam >= 0):
            raise ValueError("funnel: rho_0, rho_inf must be > 0 and lambda >= 0")

    def rho(self, t: float) -> float:
        return self.rho_inf + (self.rho_0 - self.rho_inf) * math.exp(-self.lam * t)

    def eps(self, t: float) -> tuple[float, float, float]:
        """(eps, eps_dot, eps_ddot) with eps = rho^2."""
        e = math.exp(-self.lam * t)
        d = self.rho_0 - self.rho_inf
        rho = self.rho_inf + d * e
        rho_d = -self.lam * d * e
        rho_dd = self.lam * self.lam * d * e
        return rho * rho, 2.0 * rho * rho_d, 2.0 * (rho_d * rho_d + rho * rho_dd)
